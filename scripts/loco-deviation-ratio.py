#!/usr/bin/env python3
"""Scores the deviation-ratio mode ranking on the fold models of
`scripts/real-roads-loco.sh` (issue #29; docs/benchmarks.md "Ranking the modes"):
each fold's ratio fitted on the *other* cities' real tracks against its own world.

    python3 scripts/loco-deviation-ratio.py SCENES SYNTHETIC OUT [OUT ...]

SCENES is the folder of real scenes (../shared/fixtures/av2); SYNTHETIC a folder
holding one training world per held-out city, SYNTHETIC/<city> (`prophnet-cli synth
--maps … --leave-out-city <city> …`, as the folds simulate); each OUT a fold set
(OUT/<city>/run/best, OUT/<city>/held-out). Per city it fits the ratio once
(`scripts/fit-deviation-ratio.py … --leave-out-city <city>`, SYNTHETIC/<city>.ratio.json),
writes a ranked copy of each fold model (OUT/<city>/ranking/deviation-ratio/: its
config with the ranking, links to its weights) and scores the held-out city
(OUT/<city>/compare-ratio.json: procedural, fine-tuned, ranked), ready for
`scripts/loco-pool.py OUT/*/compare-ratio.json`. PROPHNET_CLI names the binary;
PROCEDURAL the procedural model. Needs pyarrow (the fit).
"""
import argparse
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def sibling(name):
    spec = importlib.util.spec_from_file_location(name.replace("-", "_"), HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes")
    parser.add_argument("synthetic")
    parser.add_argument("folds", nargs="+", help="fold sets of scripts/real-roads-loco.sh")
    args = parser.parse_args()
    root = HERE.parent
    cli = os.environ.get("PROPHNET_CLI", str(root / "target/release/prophnet-cli"))
    procedural = os.environ.get("PROCEDURAL", str(root / "fixtures/model-procedural"))
    ranking = sibling("loco-mode-ranking")
    ratios = {}
    for out in map(Path, args.folds):
        folds = sorted(p for p in out.iterdir() if (p / "run/best/config.json").exists())
        if not folds:
            sys.exit(f"error: {out}: no fold with run/best/config.json")
        for fold in folds:
            city = fold.name
            if city not in ratios:
                world = Path(args.synthetic) / city
                fitted = Path(args.synthetic) / f"{city}.ratio.json"
                command = [sys.executable, str(HERE / "fit-deviation-ratio.py"), args.scenes, str(world),
                           "--leave-out-city", city, "--out", str(fitted)]
                done = subprocess.run(command, capture_output=True, text=True)
                if done.returncode != 0:
                    sys.exit(f"error: {' '.join(command)} failed:\n{done.stderr}")
                print(f"{city}:\n{done.stderr}", end="")
                ratios[city] = json.loads(fitted.read_text())
            model = fold / "run/best"
            copy = ranking.ranked_copy(model, 1.0, fold / "ranking/deviation-ratio")
            config = json.loads((copy / "config.json").read_text())
            config["mode_ranking"] = ratios[city]
            (copy / "config.json").write_text(json.dumps(config, indent=2) + "\n")
            held = ranking.compare(
                cli, fold / "held-out", [("procedural", procedural), ("fine-tuned", model), ("ranked", copy)]
            )
            (fold / "compare-ratio.json").write_text(json.dumps(held) + "\n")
            print(f"{fold}: scored")


if __name__ == "__main__":
    main()
