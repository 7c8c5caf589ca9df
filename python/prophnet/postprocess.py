"""The post-processing of ProphNet's exported ONNX graph, the Python twin of
``prophnet_model::nms::select_candidates`` and ``AgentPrediction::rank`` (Rust): same
candidates, same order, same probabilities. All arithmetic is float32 in the Rust order, so borderline
endpoint distances decide the same way.
"""

from dataclasses import dataclass
from typing import List, Sequence

import numpy as np


@dataclass
class Selection:
    """The candidates one agent keeps, most probable first."""

    indices: List[int]
    """Indices into the N·M candidates (candidate c = mode c % M of head c // M)."""
    probabilities: np.ndarray
    """Their probabilities, renormalised to sum to 1 (float32)."""


def _by_probability(probabilities: np.ndarray, candidates: Sequence[int]) -> List[int]:
    # Descending probability, ties to the earlier index (Rust: total_cmp, then index).
    return sorted(candidates, key=lambda c: (-float(probabilities[c]), c))


def _renormalize(values: np.ndarray) -> np.ndarray:
    total = np.float32(0.0)
    for v in values:
        total = np.float32(total + v)
    if total > 0 and np.isfinite(total):
        return (values / total).astype(np.float32)
    return np.full(len(values), np.float32(1.0) / np.float32(max(len(values), 1)), np.float32)


def nms_select(endpoints: np.ndarray, probabilities: np.ndarray, keep: int, threshold: float) -> List[int]:
    """Greedy NMS on endpoints (C, 2): by descending probability, skip a candidate whose
    endpoint is within ``threshold`` metres of a kept one; fill up with the most
    probable suppressed ones; the result sorted by descending probability."""
    endpoints = np.asarray(endpoints, np.float32)
    probabilities = np.asarray(probabilities, np.float32)
    threshold2 = np.float32(threshold) * np.float32(threshold)
    kept: List[int] = []
    suppressed: List[int] = []
    for i in _by_probability(probabilities, range(len(probabilities))):
        if len(kept) == keep:
            break
        close = False
        for j in kept:
            dx = endpoints[i, 0] - endpoints[j, 0]
            dy = endpoints[i, 1] - endpoints[j, 1]
            if dx * dx + dy * dy <= threshold2:
                close = True
                break
        (suppressed if close else kept).append(i)
    for i in suppressed:
        if len(kept) == keep:
            break
        kept.append(i)
    return _by_probability(probabilities, kept)


def select_candidates(
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    keep: int,
    use_nms: bool,
    nms_threshold: float,
) -> Selection:
    """One agent: ``trajectories`` (C, H, 2) and ``probabilities`` (C,) as the exported
    model returns them → the ``keep`` candidates ``predict`` keeps (NMS on the
    endpoints when the model has more than one hydra head, else the most probable)."""
    trajectories = np.asarray(trajectories, np.float32)
    probabilities = np.asarray(probabilities, np.float32)
    if trajectories.ndim != 3 or trajectories.shape[0] != probabilities.shape[0]:
        raise ValueError(
            f"expected trajectories (C, H, 2) and probabilities (C,), got {trajectories.shape} and {probabilities.shape}"
        )
    if use_nms:
        indices = nms_select(trajectories[:, -1, :], probabilities, keep, nms_threshold)
    else:
        indices = _by_probability(probabilities, range(len(probabilities)))[:keep]
    return Selection(indices=indices, probabilities=_renormalize(probabilities[indices]))


def mode_ranking(config: dict):
    """The ``mode_ranking`` of a model config (dict of ``prophnet.config``): ``None``
    for the classifier's own order, else the constant-velocity prior's σ in metres."""
    ranking = config.get("mode_ranking", "classifier")
    if ranking == "classifier":
        return None
    if isinstance(ranking, dict) and "constant_velocity_prior" in ranking:
        return float(ranking["constant_velocity_prior"]["sigma"])
    raise ValueError(f"unknown mode_ranking {ranking!r}")


def rank_modes(selection: Selection, trajectories: np.ndarray, t0_velocity: Sequence[float], sigma) -> Selection:
    """Orders the kept candidates as the model's ``mode_ranking`` does (``sigma`` from
    :func:`mode_ranking`; ``None`` leaves them as they are): p'_m ∝ p_m ·
    exp(−d_m² / 2σ²), d_m the distance from the candidate's endpoint to where the t0
    velocity (agent frame, m/s; history[:, -1, 2:4]) ends over the horizon at 10 Hz."""
    if sigma is None or not selection.indices:
        return selection
    trajectories = np.asarray(trajectories, np.float32)
    seconds = np.float32(0.1) * np.float32(trajectories.shape[1])
    end = np.asarray(t0_velocity, np.float32) * seconds
    variance = np.float32(2.0) * np.float32(sigma) * np.float32(sigma)
    with np.errstate(divide="ignore"):
        log_weights = [
            np.float32(
                np.log(np.float32(p))
                - ((trajectories[c, -1, 0] - end[0]) ** 2 + (trajectories[c, -1, 1] - end[1]) ** 2) / variance
            )
            for c, p in zip(selection.indices, selection.probabilities)
        ]
    finite = [w for w in log_weights if np.isfinite(w)]
    if not finite:
        return selection
    largest = max(finite)
    weights = _renormalize(np.asarray([np.exp(np.float32(w - largest)) for w in log_weights], np.float32))
    # By the log weights (Rust: total_cmp, then index), so modes whose weights
    # underflow to 0 keep an order too.
    order = sorted(range(len(weights)), key=lambda m: (-float(log_weights[m]), m))
    return Selection(indices=[selection.indices[m] for m in order], probabilities=weights[order])


def to_map_frame(points: np.ndarray, origin: Sequence[float], heading: float) -> np.ndarray:
    """Agent-frame points (…, 2) → map frame: rotate by ``heading`` and add ``origin``
    (the target's position and heading at t0), in float64 as the Rust code does."""
    points = np.asarray(points, np.float64)
    cos, sin = np.cos(heading), np.sin(heading)
    x = origin[0] + cos * points[..., 0] - sin * points[..., 1]
    y = origin[1] + sin * points[..., 0] + cos * points[..., 1]
    return np.stack([x, y], axis=-1)


def read_metadata(model_path) -> dict:
    """The ``prophnet.*`` metadata of an exported model file (config, modes, heads,
    NMS threshold, training coverage) as a dict of strings; needs the ``onnx`` package."""
    import onnx

    model = onnx.load(str(model_path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


def forecast_agents(outputs: dict, metadata: dict, inputs: dict = None) -> List[dict]:
    """Every agent of one ONNX Runtime call: ``outputs`` maps output names to arrays
    (``trajectories`` (A, C, H, 2), ``probabilities`` (A, C)); ``metadata`` is the
    model's metadata (``prophnet.num_modes``, ``prophnet.num_hydra_heads``,
    ``prophnet.nms_threshold``, ``prophnet.config``); ``inputs`` the call's inputs
    (their ``history`` (A, T, 6) gives the t0 velocity a model with a
    ``mode_ranking`` needs). Returns per agent the kept ``indices``,
    ``probabilities`` and agent-frame ``trajectories`` (M, H, 2), in ``predict``'s order."""
    import json

    keep = int(metadata["prophnet.num_modes"])
    heads = int(metadata["prophnet.num_hydra_heads"])
    threshold = float(metadata["prophnet.nms_threshold"])
    sigma = mode_ranking(json.loads(metadata.get("prophnet.config", "{}")))
    if sigma is not None and (inputs is None or "history" not in inputs):
        raise ValueError("this model ranks its modes by a constant-velocity prior: pass the call's inputs (history)")
    forecasts = []
    for agent, (trajectories, probabilities) in enumerate(zip(outputs["trajectories"], outputs["probabilities"])):
        selection = select_candidates(trajectories, probabilities, keep, heads > 1, threshold)
        if sigma is not None:
            selection = rank_modes(selection, trajectories, inputs["history"][agent, -1, 2:4], sigma)
        forecasts.append(
            {
                "indices": selection.indices,
                "probabilities": selection.probabilities,
                "trajectories": np.asarray(trajectories, np.float32)[selection.indices],
            }
        )
    return forecasts


def joint_worlds(tracks: dict) -> dict:
    """The multi-agent submission's worlds (as ``prophnet-cli predict --multi-agent``
    writes them): world w is every agent's w-th most probable mode, with the mean of
    the agents' w-th probabilities, renormalised, shared by all of a scenario's tracks.
    ``tracks``: {track_id: (trajectories (K, H, 2), probabilities (K,))}, in place and
    returned; agents with fewer modes repeat their last one."""
    worlds = max((len(t[0]) for t in tracks.values()), default=0)
    totals = [0.0] * worlds
    for track_id in sorted(tracks):
        trajectories, probabilities = (list(x) for x in tracks[track_id])
        while len(trajectories) < worlds:
            trajectories.append(trajectories[-1] if trajectories else [])
            probabilities.append(0.0)
        tracks[track_id] = (trajectories, probabilities)
        for w, p in enumerate(probabilities):
            totals[w] += float(p)
    total = max(sum(totals), 1e-12)
    shared = [p / total for p in totals]
    for track_id in tracks:
        tracks[track_id] = (tracks[track_id][0], list(shared))
    return tracks
