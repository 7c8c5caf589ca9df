"""Scenes → the exported model's input tensors, from Python: the Rust featurizer
(``prophnet._native``, the same code ``prophnet-cli predict`` runs) with numpy
arrays out. The model's featurization comes from its ONNX metadata
(``prophnet.config``), so the arrays have exactly the graph's fixed shapes.
"""

from typing import Dict, List, Union
import os

import numpy as np

from . import _native

PathLike = Union[str, "os.PathLike[str]"]


def scene_paths(path: PathLike) -> List[str]:
    """The scenario files of one scene (AV2 folder or parquet, AV1 CSV) or of a
    folder of scenes, sorted as the Rust discovery sorts them."""
    return [str(p) for p in _native.scene_paths(os.fspath(path))]


def _arrays(raw: dict) -> Dict[str, np.ndarray]:
    arrays = {}
    for name, (shape, dtype, data) in raw.items():
        arrays[name] = np.frombuffer(data, dtype="<i8" if dtype == "int64" else "<f4").reshape(shape).copy()
    return arrays


def featurize(scene: PathLike, config_json: str, multi_agent: bool = False) -> dict:
    """One scene for a model whose ``config.json`` (or ONNX ``prophnet.config``
    metadata) is ``config_json`` → ``{"inputs": {name: numpy array}, "agents":
    [{"scenario_id", "track_id", "object_type", "origin", "heading"}]}``: the focal
    agent, or with ``multi_agent`` also every scored agent observed at t0, padded to
    the model's neighbour and polyline limits — the ONNX model's inputs by name."""
    raw = _native.featurize(os.fspath(scene), config_json, multi_agent)
    return {"inputs": _arrays(raw["inputs"]), "agents": list(raw["agents"])}


def ground_truth(scene: PathLike, horizon: int, multi_agent: bool = False):
    """``(scenario_id, {"focal_track_id": id, "tracks": {track_id: (H, 2) list or
    None}})``: what a benchmark scores in the scene, in the form
    ``prophnet_metrics.score_submission`` takes."""
    return _native.ground_truth(os.fspath(scene), horizon, multi_agent)
