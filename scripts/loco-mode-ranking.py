#!/usr/bin/env python3
"""Chooses the constant-velocity prior of the mode ranking (`mode_ranking`,
docs/design.md "Ranking the modes") by nested leave-one-city-out, on the fold models of
`scripts/real-roads-loco.sh` (issue #29; docs/benchmarks.md "Ranking the modes").

    python3 scripts/loco-mode-ranking.py SCENES OUT [OUT ...] [--sigmas 1,2,4,8,16,32]

SCENES is the folder of real scenes the folds were cut from (../shared/fixtures/av2);
each OUT a fold set (OUT/<city>/run/best, OUT/<city>/held-out). For each fold model
and each σ it writes a copy of the model's config with
`{"constant_velocity_prior": {"sigma": σ}}` beside links to its weights
(OUT/<city>/ranking/sigma-σ/) and scores every copy and the model itself on every
scene of SCENES (`prophnet-cli compare --json`). σ is chosen on the scored tracks of
the *other* cities' scenes — tracks whose futures that fold model never trained on —
by their mean minFDE_1 (ties: the larger σ, the classifier's own order counting as
the largest); the fold's held-out city is then scored with that σ
(OUT/<city>/compare-ranked.json: procedural, fine-tuned, ranked), ready for
`scripts/loco-pool.py OUT/*/compare-ranked.json`. Prints each fold's choice and
inner figures. PROPHNET_CLI names the binary (default target/release/prophnet-cli);
PROCEDURAL the procedural model (default fixtures/model-procedural). Standard library
only.
"""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

CLASSIFIER = "classifier"


def compare(cli, data, models):
    command = [cli, "compare", str(data), "--json"]
    for name, folder in models:
        command += ["--model", f"{name}={folder}"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"error: {' '.join(command)} failed:\n{done.stderr}")
    return json.loads(done.stdout)


def ranked_copy(model, sigma, folder):
    """A model folder that is `model` with mode_ranking σ: its config, links to the rest."""
    folder.mkdir(parents=True, exist_ok=True)
    config = json.loads((model / "config.json").read_text())
    config["mode_ranking"] = {"constant_velocity_prior": {"sigma": sigma}}
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    for item in model.iterdir():
        if item.name != "config.json":
            link = folder / item.name
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(item.resolve())
    return folder


def inner_means(report, held_out_scenes):
    """Per model name: mean minFDE_1 over the tracks of scenes not held out."""
    names = [m["name"] for m in report["models"]]
    minfde1 = report["figure_names"].index("minFDE_1")
    sums, count = {n: 0.0 for n in names}, 0
    for scene, labels in zip(report["per_track"], report["tracks_of_scenes"]):
        for track, label in zip(scene, labels):
            if label["scenario_id"] in held_out_scenes:
                continue
            count += 1
            for name, figures in zip(names, track):
                sums[name] += figures[minfde1]
    if count == 0:
        sys.exit("error: no scored track outside the held-out city to choose σ on")
    return {n: s / count for n, s in sums.items()}, count


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes")
    parser.add_argument("folds", nargs="+", help="fold sets of scripts/real-roads-loco.sh")
    parser.add_argument("--sigmas", default="1,2,4,8,16,32")
    args = parser.parse_args()
    root = Path(__file__).resolve().parents[1]
    cli = os.environ.get("PROPHNET_CLI", str(root / "target/release/prophnet-cli"))
    procedural = os.environ.get("PROCEDURAL", str(root / "fixtures/model-procedural"))
    sigmas = [float(s) for s in args.sigmas.split(",")]
    for out in map(Path, args.folds):
        folds = sorted(p for p in out.iterdir() if (p / "run/best/config.json").exists())
        if not folds:
            sys.exit(f"error: {out}: no fold with run/best/config.json")
        for fold in folds:
            model = fold / "run/best"
            held_out = {p.name for p in (fold / "held-out").iterdir()}
            copies = [(f"sigma-{s:g}", ranked_copy(model, s, fold / f"ranking/sigma-{s:g}")) for s in sigmas]
            report = compare(cli, args.scenes, [(CLASSIFIER, model)] + copies)
            (fold / "ranking/compare-all.json").write_text(json.dumps(report) + "\n")
            means, tracks = inner_means(report, held_out)
            # Largest σ first, the classifier's order before all: min() keeps the first of ties.
            candidates = [CLASSIFIER] + [name for name, _ in reversed(copies)]
            chosen = min(candidates, key=lambda name: means[name])
            folder = model if chosen == CLASSIFIER else dict(copies)[chosen]
            print(
                f"{fold}: {chosen} on {tracks} tracks of the other cities ("
                + ", ".join(f"{n} {means[n]:.3f}" for n in candidates)
                + ")"
            )
            held = compare(
                cli,
                fold / "held-out",
                [("procedural", procedural), ("fine-tuned", model), ("ranked", folder)],
            )
            held["mode_ranking_choice"] = {"chosen": chosen, "inner_tracks": tracks, "inner_minFDE_1": means}
            (fold / "compare-ranked.json").write_text(json.dumps(held) + "\n")


if __name__ == "__main__":
    main()
