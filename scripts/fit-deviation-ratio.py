#!/usr/bin/env python3
"""Fits the deviation-ratio mode ranking (`mode_ranking` = `{"deviation_ratio": …}`,
docs/design.md "Ranking the modes"): how far road users end from where their t0
velocity would have taken them, on real AV2 tracks and on a training world's targets.

    python3 scripts/fit-deviation-ratio.py REAL SYNTHETIC [--leave-out-city C ...]
        [--synthetic-scenes 2000] [--out FILE] [--config MODEL_CONFIG --config-out FILE]

REAL is a folder of real AV2 scenes (../shared/fixtures/av2): every track observed at
t0 and 6 s later, moving at t0 (≥ 0.5 m/s; every category — focal, scored and
unscored), the cities of --leave-out-city left out. SYNTHETIC a folder of the training
world's scenes (`prophnet-cli synth` output): its focal and scored tracks, the training
targets. For each track, d = |p(t0 + 6 s) − (p(t0) + v(t0) · 6 s)| (the files'
velocity columns, as the model's t0 velocity) and x = ln(d + 0.1 m).

- Real: few tracks (dozens), so one line x = a + b·v by least squares, its residual sd
  the spread; evaluated at each band's mean synthetic speed.
- Synthetic: thousands of tracks, so per speed band ([0.5, 2), [2, 5), [5, 8), [8, 12),
  [12, 16), ≥ 16 m/s) the mean and sd of x.

Prints the `mode_ranking` value (JSON) and a table to stderr; with --config, writes
that model config with the ranking to --config-out. Needs pyarrow.
"""
import argparse
import json
import math
import sys
from pathlib import Path

import pyarrow.parquet as pq

BAND_EDGES = [0.5, 2.0, 5.0, 8.0, 12.0, 16.0]
OFFSET = 0.1
MAX_LOG_RATIO = 3.0
T0 = 49
HORIZON_STEPS = 60
SECONDS = 6.0
COLUMNS = ["track_id", "object_category", "timestep", "position_x", "position_y", "velocity_x", "velocity_y", "city"]


def deviations(folder, categories=None, leave_out=(), limit=None):
    """(speed at t0, d) of each track of each scene under `folder` that is observed at
    t0 and at the horizon, in scene order."""
    files = sorted(Path(folder).glob("*/scenario_*.parquet"))
    if limit is not None:
        files = files[:limit]
    if not files:
        sys.exit(f"error: {folder}: no scenario_*.parquet under it")
    samples = []
    for path in files:
        try:
            table = pq.read_table(path, columns=COLUMNS).to_pydict()
        except Exception as error:  # noqa: BLE001 - name the file, whatever pyarrow says
            sys.exit(f"error: {path}: {error}")
        if table["city"] and table["city"][0] in leave_out:
            continue
        at = {}
        category = {}
        for i, (track, step) in enumerate(zip(table["track_id"], table["timestep"])):
            if step in (T0, T0 + HORIZON_STEPS):
                at[(track, step)] = i
            category[track] = table["object_category"][i]
        for track in sorted(category):
            if categories is not None and category[track] not in categories:
                continue
            start, end = at.get((track, T0)), at.get((track, T0 + HORIZON_STEPS))
            if start is None or end is None:
                continue
            vx, vy = table["velocity_x"][start], table["velocity_y"][start]
            cx = table["position_x"][start] + vx * SECONDS
            cy = table["position_y"][start] + vy * SECONDS
            d = math.hypot(table["position_x"][end] - cx, table["position_y"][end] - cy)
            samples.append((math.hypot(vx, vy), d))
    return samples


def band_of(speed):
    band = None
    for i, edge in enumerate(BAND_EDGES):
        if speed >= edge:
            band = i
    return band


def mean_sd(values):
    mean = sum(values) / len(values)
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / max(len(values) - 1, 1))
    return mean, sd


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("real")
    parser.add_argument("synthetic")
    parser.add_argument("--leave-out-city", action="append", default=[])
    parser.add_argument("--synthetic-scenes", type=int, default=2000)
    parser.add_argument("--out", help="write the mode_ranking JSON here too")
    parser.add_argument("--config", help="a model config.json to add the ranking to")
    parser.add_argument("--config-out", help="where that config goes")
    args = parser.parse_args()
    if bool(args.config) != bool(args.config_out):
        sys.exit("error: --config and --config-out go together")

    real = [(v, math.log(d + OFFSET)) for v, d in deviations(args.real, leave_out=set(args.leave_out_city)) if v >= BAND_EDGES[0]]
    if len(real) < 3:
        sys.exit(f"error: {args.real}: {len(real)} moving real tracks with a full future; a line needs 3")
    mean_v, mean_x = mean_sd([v for v, _ in real])[0], mean_sd([x for _, x in real])[0]
    sxx = sum((v - mean_v) ** 2 for v, _ in real)
    slope = sum((v - mean_v) * (x - mean_x) for v, x in real) / sxx
    intercept = mean_x - slope * mean_v
    residual_sd = math.sqrt(sum((x - intercept - slope * v) ** 2 for v, x in real) / (len(real) - 2))

    by_band = [[] for _ in BAND_EDGES]
    for v, d in deviations(args.synthetic, categories={2, 3}, limit=args.synthetic_scenes):
        band = band_of(v)
        if band is not None:
            by_band[band].append((v, math.log(d + OFFSET)))
    bands = []
    print(
        f"real: {len(real)} moving tracks, ln(d + {OFFSET}) = {intercept:.3f} + {slope:.4f}·v, residual sd {residual_sd:.3f}",
        file=sys.stderr,
    )
    print("band (m/s)  synthetic n  mean speed  real median d  synthetic median d  synthetic sd", file=sys.stderr)
    for edge, samples in zip(BAND_EDGES, by_band):
        if len(samples) < 10:
            sys.exit(f"error: {args.synthetic}: {len(samples)} synthetic targets from {edge} m/s; at least 10 per band")
        speed = mean_sd([v for v, _ in samples])[0]
        mean, sd = mean_sd([x for _, x in samples])
        real_mean = intercept + slope * speed
        bands.append(
            {
                "from_speed": edge,
                "real": {"mean": real_mean, "sd": residual_sd},
                "synthetic": {"mean": mean, "sd": sd},
            }
        )
        print(
            f"{edge:>9g}  {len(samples):>11}  {speed:>10.2f}  {math.exp(real_mean) - OFFSET:>13.2f}"
            f"  {math.exp(mean) - OFFSET:>18.2f}  {sd:>12.3f}",
            file=sys.stderr,
        )
    ranking = {"deviation_ratio": {"bands": bands, "offset": OFFSET, "max_log_ratio": MAX_LOG_RATIO}}
    text = json.dumps(ranking, indent=2) + "\n"
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text)
    if args.config:
        config = json.loads(Path(args.config).read_text())
        config["mode_ranking"] = ranking
        Path(args.config_out).write_text(json.dumps(config, indent=2) + "\n")


if __name__ == "__main__":
    main()
