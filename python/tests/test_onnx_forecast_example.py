"""``examples/onnx_forecast.py`` (scene → prophnet.featurize → ONNX Runtime → NMS →
submission → metrics, no CLI) against ``prophnet-cli predict`` with the same model:
the same tracks, trajectories within 1e-3 m and minFDE_6 within 1e-3 m, on the real
AV2 scenes (focal, and every scored agent), on synthetic scenes, and on the real AV1
sample CSVs. Needs PROPHNET_ONNX_REFERENCE (the exported models, written by .ci/run),
PROPHNET_CLI (the binary) and PROPHNET_REAL_DATA; skipped, saying so, without them.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "onnx_forecast.py"
CLI = os.environ.get("PROPHNET_CLI")
REFERENCE = os.environ.get("PROPHNET_ONNX_REFERENCE")
REAL = os.environ.get("PROPHNET_REAL_DATA")

needs_everything = pytest.mark.skipif(
    not (CLI and REFERENCE and REAL),
    reason="SKIPPED: needs PROPHNET_CLI, PROPHNET_ONNX_REFERENCE and PROPHNET_REAL_DATA (.ci/run sets them)",
)


def run(command):
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True)
    assert done.returncode == 0, f"{command} failed:\n{done.stderr}"
    return done.stdout


def _load_comparison_script():
    # scripts/onnx-vs-predict.py holds the scoring both paths share.
    import importlib.util

    spec = importlib.util.spec_from_file_location("onnx_vs_predict", ROOT / "scripts" / "onnx-vs-predict.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


scored = _load_comparison_script().scored


def compare(tmp_path, data, model, predict_flags, horizon, multi_agent=False):
    import numpy as np

    ours, theirs = tmp_path / "onnx.parquet", tmp_path / "predict.parquet"
    flags = ["--multi-agent"] if multi_agent else []
    run([sys.executable, EXAMPLE, data, model, "--out", ours, *flags])
    run([CLI, "predict", data, "--out", theirs, "--quiet", *predict_flags, *flags])
    sub_ours, metrics_ours = scored(ours, data, horizon, multi_agent)
    sub_theirs, metrics_theirs = scored(theirs, data, horizon, multi_agent)
    assert sorted(sub_ours) == sorted(sub_theirs)
    for scenario_id, tracks in sub_theirs.items():
        assert sorted(tracks) == sorted(sub_ours[scenario_id]), scenario_id
        for track_id, (trajectories, probabilities) in tracks.items():
            mine = sub_ours[scenario_id][track_id]
            assert float(np.max(np.abs(np.asarray(mine[0]) - np.asarray(trajectories)))) < 1e-3, track_id
            assert float(np.max(np.abs(np.asarray(mine[1]) - np.asarray(probabilities)))) < 1e-4, track_id
    assert metrics_ours["count"] == metrics_theirs["count"] > 0
    assert abs(metrics_ours["minFDE_6"] - metrics_theirs["minFDE_6"]) < 1e-3
    return metrics_ours


@needs_everything
@pytest.mark.parametrize("multi_agent", [False, True], ids=["focal", "multi-agent"])
def test_real_av2_scenes_like_predict(tmp_path, multi_agent):
    model = Path(REFERENCE) / "av2-shipped" / "model.onnx"
    compare(tmp_path, Path(REAL) / "av2", model, [], 60, multi_agent)


@needs_everything
def test_synthetic_scenes_like_predict(tmp_path):
    data = tmp_path / "synth"
    run([CLI, "synth", "--out", data, "--scenes", "40", "--seed", "5"])
    model = Path(REFERENCE) / "av2-shipped" / "model.onnx"
    compare(tmp_path, data, model, [], 60)


@needs_everything
def test_real_av1_samples_like_predict(tmp_path):
    model = Path(REFERENCE) / "av1-member" / "model.onnx"
    member = ROOT / "fixtures" / "model-av1" / "members" / "a-smooth-ft"
    compare(tmp_path, Path(REAL) / "av1", model, ["--checkpoint", member], 30)
