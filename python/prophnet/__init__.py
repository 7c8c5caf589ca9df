"""ProphNet-rs from Python: the post-processing of an exported ONNX model.

The network runs in any ONNX runtime (``prophnet-cli export``, docs/deploy.md); this
package turns its raw outputs into forecasts exactly as ``prophnet-cli predict`` does:
NMS over the hydra candidates' endpoints (:func:`select_candidates`) and the
agent-frame → map-frame transform (:func:`to_map_frame`). Metrics:
``import prophnet_metrics``.
"""

from .postprocess import Selection, forecast_agents, select_candidates, to_map_frame

__all__ = ["Selection", "forecast_agents", "select_candidates", "to_map_frame"]
