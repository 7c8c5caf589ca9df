#!/usr/bin/env python3
"""Pools the leave-one-city-out folds (issue #29; docs/benchmarks.md, "Real roads").

    python3 scripts/loco-pool.py OUT/*/compare.json [--bootstrap 2000] [--json]

Each fold's `prophnet-cli compare --json` holds every scored track's figures per model
(`per_track`: scene → track → model → figures). The folds' scenes are pooled and
resampled together (a paired bootstrap over scenes: every model is scored on the same
resample), giving each model's mean over all held-out tracks with a 95 % interval,
its minFDE_1 ÷ constant velocity's, and each model's figures ÷ the first --model's
(`procedural` in scripts/real-roads-loco.sh). Models are matched by name across folds.
Each model also gets its minFDE_1 and constant velocity's without the one track that
costs it most against constant velocity (on a few dozen tracks one track can carry a
figure); `--per-track` lists every pooled track, the costliest to the last model first
(`compare --per-track` labels them; older compare.json files have no labels).
Standard library only.
"""
import argparse
import json
import random


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folds", nargs="+", help="compare.json of each fold")
    parser.add_argument("--bootstrap", type=int, default=2000)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--per-track", action="store_true", help="list every pooled track")
    args = parser.parse_args()
    names, figure_names, scenes, labels = None, None, [], []
    for path in args.folds:
        with open(path) as f:
            report = json.load(f)
        if "per_track" not in report:
            raise SystemExit(f"{path}: no per_track figures (made by an older prophnet-cli compare)")
        fold_names = [m["name"] for m in report["models"]]
        if names is None:
            names, figure_names = fold_names, report["figure_names"]
        elif fold_names != names:
            raise SystemExit(f"{path}: models {fold_names}, the first fold had {names}")
        scenes.extend(report["per_track"])
        unlabelled = [[{"scenario_id": "?", "track_id": "?"} for _ in scene] for scene in report["per_track"]]
        labels.extend(report.get("tracks_of_scenes", unlabelled))
    if not scenes:
        raise SystemExit("no scenes")

    def means(picked):
        sums = [[0.0] * len(figure_names) for _ in names]
        count = 0
        for scene in picked:
            for track in scenes[scene]:
                count += 1
                for model, values in enumerate(track):
                    for i, value in enumerate(values):
                        sums[model][i] += value
        return [[v / max(count, 1) for v in model] for model in sums]

    point = means(range(len(scenes)))
    rng = random.Random(29)
    replicates = [means([rng.randrange(len(scenes)) for _ in scenes]) for _ in range(args.bootstrap)]

    def interval(samples, mean):
        samples = sorted(samples)
        at = lambda q: samples[round((len(samples) - 1) * q)]
        return {"mean": mean, "low": at(0.025), "high": at(0.975)}

    rows = [(label, track) for scene_labels, scene in zip(labels, scenes) for label, track in zip(scene_labels, scene)]

    def cost(row, model):
        return row[1][model][0] - row[1][0][0]

    def without_costliest(model):
        """minFDE_1 of `model` and of constant velocity (model 0) without the track that
        costs `model` most against constant velocity."""
        if len(rows) < 2:
            return None
        worst = max(range(len(rows)), key=lambda i: cost(rows[i], model))
        rest = [row for i, row in enumerate(rows) if i != worst]
        label = rows[worst][0]
        return {
            "track": f"{label['scenario_id']} {label['track_id']}",
            "minFDE_1": sum(r[1][model][0] for r in rest) / len(rest),
            "constant_velocity_minFDE_1": sum(r[1][0][0] for r in rest) / len(rest),
        }

    reference = 2 if len(names) > 2 else 0  # the first --model after the two baselines
    result = {"folds": args.folds, "scenes": len(scenes), "tracks": sum(map(len, scenes)), "models": []}
    for model, name in enumerate(names):
        entry = {"name": name, "figures": {}, "vs_" + names[reference]: {}}
        for i, figure in enumerate(figure_names):
            entry["figures"][figure] = interval([r[model][i] for r in replicates], point[model][i])
            entry["vs_" + names[reference]][figure] = interval(
                [r[model][i] / max(r[reference][i], 1e-9) for r in replicates],
                point[model][i] / max(point[reference][i], 1e-9))
        entry["minFDE_1 / CV"] = interval(
            [r[model][0] / max(r[0][0], 1e-9) for r in replicates], point[model][0] / max(point[0][0], 1e-9))
        entry["without_costliest_track"] = without_costliest(model)
        result["models"].append(entry)
    if args.json:
        print(json.dumps(result))
        return
    cell = lambda e: f"{e['mean']:.2f} [{e['low']:.2f}, {e['high']:.2f}]"
    print(f"{len(args.folds)} folds pooled: {result['tracks']} tracks in {result['scenes']} scenes; "
          f"95 % intervals from {args.bootstrap} paired bootstrap resamples of the scenes")
    print("| model | " + " | ".join(figure_names) + " | minFDE_1 / CV | minFDE_6 / " + names[reference] + " |")
    print("|---" * (len(figure_names) + 3) + "|")
    for entry in result["models"]:
        cells = [cell(entry["figures"][f]) for f in figure_names]
        cells += [cell(entry["minFDE_1 / CV"]), cell(entry["vs_" + names[reference]]["minFDE_6"])]
        print(f"| {entry['name']} | " + " | ".join(cells) + " |")
    for entry in result["models"][1:]:
        w = entry["without_costliest_track"]
        if w:
            print(f"{entry['name']}: without its costliest track ({w['track']}) minFDE_1 "
                  f"{w['minFDE_1']:.2f} vs constant velocity's {w['constant_velocity_minFDE_1']:.2f} "
                  f"({w['minFDE_1'] / max(w['constant_velocity_minFDE_1'], 1e-9):.2f}×)")
    if args.per_track:
        last = len(names) - 1
        print(f"\nper track (minFDE_1 / minFDE_6 in m), the tracks that cost {names[last]} most against constant velocity first:")
        print("| scene | track | type | v0 | " + " | ".join(names) + " |")
        print("|---" * (len(names) + 4) + "|")
        for label, track in sorted(rows, key=lambda r: -cost(r, last)):
            cells = [f"{m[0]:.2f} / {m[1]:.2f}" for m in track]
            v0 = label.get("speed_t0")
            print(f"| {label['scenario_id'][:8]} | {label['track_id']} | {label.get('object_type', '?')} | "
                  f"{'?' if v0 is None else f'{v0:.1f}'} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
