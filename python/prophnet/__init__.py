"""ProphNet-rs from Python, around the exported ONNX model (``prophnet-cli export``,
docs/deploy.md): :func:`featurize` turns a real scene into the model's input tensors
(the Rust featurizer, as ``prophnet-cli predict`` runs it), any ONNX runtime runs the
network, and :func:`forecast_agents` / :func:`select_candidates` (NMS over the hydra
candidates' endpoints) and :func:`to_map_frame` turn its outputs into the forecasts
``predict`` makes. :func:`ground_truth` gives what ``prophnet_metrics`` scores.
"""

from .featurize import featurize, ground_truth, scene_paths
from .postprocess import (
    Selection,
    forecast_agents,
    joint_worlds,
    mode_ranking,
    rank_modes,
    read_metadata,
    select_candidates,
    to_map_frame,
)

__all__ = [
    "Selection",
    "featurize",
    "forecast_agents",
    "ground_truth",
    "joint_worlds",
    "mode_ranking",
    "rank_modes",
    "read_metadata",
    "scene_paths",
    "select_candidates",
    "to_map_frame",
]
