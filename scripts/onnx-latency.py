#!/usr/bin/env python3
"""Latency of the exported ONNX model under ONNX Runtime (CPU) beside ours
(``prophnet-cli bench --stage model``), alternating rounds in one run (issue #31).

    python3 scripts/onnx-latency.py MODEL.onnx [--agents 1 8 64] [--threads 2] [--runs 20] [--rounds 3]

MODEL.onnx: the paper preset at the SPEC shapes, written by
``cargo run --release -p prophnet-onnx --example onnx_reference -- --preset paper --out DIR``
(an untrained model: the computation, and so the latency, is the trained one's).
Both sides run the same preset, shapes and thread count on random inputs; each round
times every row on both sides in turn. Prints a Markdown table: medians over rounds,
the ratio ORT ÷ ours (above 1: ours is faster) with every round's ratio.
PROPHNET_CLI overrides the binary (default $CARGO_TARGET_DIR/release/prophnet-cli).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np


def ort_latency(path, agents, threads, runs):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(7)
    feeds = {}
    for spec in session.get_inputs():
        shape = [agents if isinstance(d, str) else d for d in spec.shape]
        if "int64" in spec.type:
            feeds[spec.name] = np.zeros(shape, np.int64)
        elif spec.name.endswith(("mask", "valid")):
            feeds[spec.name] = np.ones(shape, np.float32)
        else:
            feeds[spec.name] = rng.normal(0, 3, shape).astype(np.float32)
    for _ in range(3):
        session.run(None, feeds)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        session.run(None, feeds)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def our_latency(cli, agents, threads, runs):
    command = [cli, "bench", "--stage", "model", "--preset", "paper", "--agents", str(agents),
               "--threads", str(threads), "--runs", str(runs), "--no-reference", "--json"]
    out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["median_ms"]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--agents", type=int, nargs="+", default=[64, 8, 1])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    target = os.environ.get("CARGO_TARGET_DIR", "target")
    cli = os.environ.get("PROPHNET_CLI", os.path.join(target, "release", "prophnet-cli"))
    if not os.access(cli, os.X_OK):
        sys.exit(f"error: {cli} not found: cargo build --release -p prophnet-cli")
    ours = {a: [] for a in args.agents}
    theirs = {a: [] for a in args.agents}
    for round_ in range(1, args.rounds + 1):
        for agents in args.agents:
            print(f"[{agents} agents, round {round_}/{args.rounds}]", file=sys.stderr)
            ours[agents].append(our_latency(cli, agents, args.threads, args.runs))
            theirs[agents].append(ort_latency(args.model, agents, args.threads, args.runs))
    print("| agents (paper preset, B 32, L 128, P 10) | ours | ONNX Runtime | ORT ÷ ours (median; every round) |")
    print("|---|---|---|---|")
    for agents in args.agents:
        ratios = sorted(t / o for t, o in zip(theirs[agents], ours[agents]))
        print(f"| {agents} | {statistics.median(ours[agents]):.1f} ms | {statistics.median(theirs[agents]):.1f} ms | "
              f"**{statistics.median(ratios):.2f}×**; " + " ".join(f"{r:.2f}" for r in ratios) + " |")
    print(f"\n{args.threads} threads, {args.runs} runs per figure, {args.rounds} alternating rounds; "
          "ratio above 1 = ProphNet-rs faster.")


if __name__ == "__main__":
    main()
