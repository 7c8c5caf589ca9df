#!/usr/bin/env python3
"""Forecast a folder of real scenes with an exported ProphNet, without the CLI:
scene → ``prophnet.featurize`` → ONNX Runtime → NMS → map frame → submission →
metrics. For a folder of AV2 scenes or AV1 CSVs (the dataset is detected from the
files; the model must be of that dataset).

    python3 examples/onnx_forecast.py DATA_DIR MODEL.onnx --out SUBMISSION.parquet [--multi-agent]

Writes the submission in the format ``prophnet-cli predict --out`` writes and prints
the metrics line ``predict`` prints (over the agents whose future is in the files).
Needs ``pip install ./python ./crates/prophnet-metrics-py onnx onnxruntime``.
MODEL.onnx: ``prophnet-cli export --out MODEL.onnx`` (docs/deploy.md).
"""

import argparse
import json
import sys
import time

import numpy as np


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data")
    parser.add_argument("model")
    parser.add_argument("--out", required=True, help="the submission (.parquet)")
    parser.add_argument("--multi-agent", action="store_true", help="also every scored agent, as predict --multi-agent")
    parser.add_argument("--batch", type=int, default=32, help="scenes per ONNX Runtime call")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    import onnxruntime as ort
    import prophnet
    import prophnet_metrics

    if not args.out.endswith(".parquet"):
        sys.exit(f"error: {args.out}: --out must end in .parquet")
    metadata = prophnet.read_metadata(args.model)
    if "prophnet.config" not in metadata:
        sys.exit(f"error: {args.model}: not a ProphNet export (no prophnet.config metadata)")
    config_json = metadata["prophnet.config"]
    horizon = json.loads(config_json)["features"]["future_steps"]
    options = ort.SessionOptions()
    options.intra_op_num_threads = args.threads
    session = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
    input_names = [i.name for i in session.get_inputs()]
    output_names = [o.name for o in session.get_outputs()]

    started = time.perf_counter()
    scenes = prophnet.scene_paths(args.data)
    submission, accumulator, agents_total, without_future = {}, prophnet_metrics.MetricsAccumulator([1, 6]), 0, 0
    for start in range(0, len(scenes), args.batch):
        chunk = scenes[start : start + args.batch]
        featurized = [prophnet.featurize(scene, config_json, args.multi_agent) for scene in chunk]
        inputs = {name: np.concatenate([f["inputs"][name] for f in featurized]) for name in input_names}
        outputs = dict(zip(output_names, session.run(output_names, inputs)))
        agents = [agent for f in featurized for agent in f["agents"]]
        truths = dict(prophnet.ground_truth(scene, horizon, args.multi_agent) for scene in chunk)
        for agent, forecast in zip(agents, prophnet.forecast_agents(outputs, metadata, inputs)):
            trajectories = prophnet.to_map_frame(forecast["trajectories"], agent["origin"], agent["heading"])
            probabilities = [float(p) for p in forecast["probabilities"]]
            submission.setdefault(agent["scenario_id"], {})[agent["track_id"]] = (trajectories.tolist(), probabilities)
            future = truths[agent["scenario_id"]]["tracks"].get(agent["track_id"])
            agents_total += 1
            if future is None:
                without_future += 1
            else:
                accumulator.update(trajectories, probabilities, future, f"{agent['scenario_id']}/{agent['track_id']}")
        print(f"\r{min(start + args.batch, len(scenes))}/{len(scenes)} scenes", end="", file=sys.stderr)
    print(file=sys.stderr)
    if args.multi_agent:
        for tracks in submission.values():
            prophnet.joint_worlds(tracks)
    prophnet_metrics.write_submission(submission, args.out, horizon)
    elapsed = time.perf_counter() - started
    print(f"wrote {args.out} ({agents_total} tracks)", file=sys.stderr)
    metrics = accumulator.compute()
    if metrics["count"] > 0:
        print(
            f"{int(metrics['count'])} agents with a future: minADE_6 {metrics['minADE_6']:.3f}, minFDE_6 {metrics['minFDE_6']:.3f}, "
            f"MR_6 {metrics['MR_6']:.3f}, brier-minFDE_6 {metrics['brier_minFDE_6']:.3f}, "
            f"minADE_1 {metrics['minADE_1']:.3f}, minFDE_1 {metrics['minFDE_1']:.3f}"
        )
    if without_future:
        print(f"{without_future} of {agents_total} agents have no complete future in the data (test split): forecast, not scored")
    print(f"{len(scenes)} scenes, {agents_total} agents in {elapsed:.2f}s: {len(scenes) / max(elapsed, 1e-9):.1f} scenes/s (featurize + ONNX Runtime + NMS)")
    print(json.dumps({k: v for k, v in sorted(metrics.items())}))


if __name__ == "__main__":
    try:
        main()
    except (ValueError, OSError) as error:  # bad scenes, files, models: one clear line
        sys.exit(f"error: {error}")
