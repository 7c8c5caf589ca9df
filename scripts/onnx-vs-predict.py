#!/usr/bin/env python3
"""The ONNX path (``examples/onnx_forecast.py``) against ``prophnet-cli predict`` on
one folder of scenes, same model: both submissions scored by the same
``prophnet_metrics`` code (issue #31).

    python3 scripts/onnx-vs-predict.py DATA MODEL.onnx [--checkpoint DIR] [--multi-agent] [--horizon H]

MODEL.onnx must be the export of the model ``predict`` uses (default: the shipped AV2
model; ``--checkpoint DIR`` is passed to predict). Prints one Markdown row: agents
with a future, minFDE_6 of each path, |Δ|, the largest trajectory-point difference,
and each path's wall time. PROPHNET_CLI overrides the binary.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(command):
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"error: {command} failed:\n{done.stderr}")


def scored(path, data, horizon, multi_agent):
    import prophnet
    import prophnet_metrics

    submission = prophnet_metrics.read_submission(str(path), horizon)
    truth = dict(prophnet.ground_truth(scene, horizon, multi_agent) for scene in prophnet.scene_paths(data))
    accumulator = prophnet_metrics.MetricsAccumulator([1, 6])
    for scenario_id, tracks in submission.items():
        for track_id, (trajectories, probabilities) in tracks.items():
            future = truth[scenario_id]["tracks"].get(track_id)
            if future is not None:
                accumulator.update(trajectories, probabilities, future)
    return submission, accumulator.compute()


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data")
    parser.add_argument("model")
    parser.add_argument("--checkpoint")
    parser.add_argument("--multi-agent", action="store_true")
    parser.add_argument("--horizon", type=int, default=None, help="default: the model's")
    args = parser.parse_args()
    import json

    import prophnet

    metadata = prophnet.read_metadata(args.model)
    horizon = args.horizon or json.loads(metadata["prophnet.config"])["features"]["future_steps"]
    target = os.environ.get("CARGO_TARGET_DIR", "target")
    cli = os.environ.get("PROPHNET_CLI", os.path.join(target, "release", "prophnet-cli"))
    flags = ["--multi-agent"] if args.multi_agent else []
    with tempfile.TemporaryDirectory() as tmp:
        ours, theirs = Path(tmp) / "onnx.parquet", Path(tmp) / "predict.parquet"
        start = time.perf_counter()
        run([sys.executable, ROOT / "examples" / "onnx_forecast.py", args.data, args.model, "--out", ours, *flags])
        middle = time.perf_counter()
        checkpoint = ["--checkpoint", args.checkpoint] if args.checkpoint else []
        run([cli, "predict", args.data, "--out", theirs, "--quiet", *checkpoint, *flags])
        end = time.perf_counter()
        sub_ours, m_ours = scored(ours, args.data, horizon, args.multi_agent)
        sub_theirs, m_theirs = scored(theirs, args.data, horizon, args.multi_agent)
    if sorted(sub_ours) != sorted(sub_theirs):
        sys.exit("error: the two submissions hold different scenarios")
    worst = 0.0
    for scenario_id, tracks in sub_theirs.items():
        for track_id, (trajectories, _) in tracks.items():
            mine = sub_ours[scenario_id].get(track_id)
            if mine is None:
                sys.exit(f"error: the ONNX path has no track {scenario_id}/{track_id}")
            worst = max(worst, float(np.max(np.abs(np.asarray(mine[0]) - np.asarray(trajectories)))))
    print(f"| {args.data} | {int(m_ours['count'])} | {m_ours['minFDE_6']:.6f} | {m_theirs['minFDE_6']:.6f} | "
          f"{abs(m_ours['minFDE_6'] - m_theirs['minFDE_6']):.1e} | {worst:.1e} m | {middle - start:.1f} s | {end - middle:.1f} s |")


if __name__ == "__main__":
    main()
