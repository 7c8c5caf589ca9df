#!/usr/bin/env bash
# ProphNet-rs against the PyTorch peer (../shared/peers/torch_prophnet.py), eager and
# torch.compile (inductor), for training and inference, in one run on the same
# machine and thread count — the one comparison script (issue #30).
#
#   scripts/train-vs-pytorch.sh PYTHON_WITH_TORCH [THREADS] [RUNS] [ROUNDS]
#
# Training: one step (forward, hydra + endpoint loss, backward, Adam) at the two shapes
# of issue #13, with the paper's per-step head on both sides (`--trajectory-basis 0`)
# and no dropout (the peer's layers have dropout 0.0): samples/s, ratio ours ÷ theirs
# (above 1: we are faster). Inference: the paper preset at the SPEC shapes (B 32,
# L 128, P 10) with 64, 8 and 1 target agents: median latency, ratio ours ÷ theirs
# (below 1: we are faster). Each round runs every side of every row in turn (ours,
# eager, compiled), so a slow spell of this shared machine hits all of them; the
# table gives the median over rounds of each ratio and every round's ratio.
#
# PROPHNET_CLI (default target/release/prophnet-cli, or $CARGO_TARGET_DIR/release/…),
# PROPHNET_PEERS (default ../shared/peers) override the binaries' locations;
# NO_COMPILE=1 skips torch.compile (its first call compiles for about a minute).
set -euo pipefail
python=${1:?usage: scripts/train-vs-pytorch.sh PYTHON_WITH_TORCH [THREADS] [RUNS] [ROUNDS]}
threads=${2:-2}
runs=${3:-20}
rounds=${4:-3}
cli=${PROPHNET_CLI:-${CARGO_TARGET_DIR:-target}/release/prophnet-cli}
peer=${PROPHNET_PEERS:-../shared/peers}/torch_prophnet.py
[ -x "$cli" ] || { echo "error: $cli not found: cargo build --release -p prophnet-cli" >&2; exit 1; }
[ -f "$peer" ] || { echo "error: $peer not found (set PROPHNET_PEERS)" >&2; exit 1; }
"$python" -c "import torch" 2>/dev/null || { echo "error: $python cannot import torch (pip install torch)" >&2; exit 1; }
sides=(ours eager)
[ "${NO_COMPILE:-0}" = 1 ] || sides+=(compiled)
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# name | kind | our flags | peer flags
rows=(
  "train small-32|train|--stage train --preset small --trajectory-basis 0 --batch-size 32 --neighbors 8 --polylines 48|--train --batch 32 --dim 64 --neighbors 8 --polylines 48"
  "train paper-8|train|--stage train --preset paper --dropout 0 --batch-size 8|--train --batch 8"
  "infer 64 agents|infer|--stage model --preset paper --agents 64|--agents 64"
  "infer 8 agents|infer|--stage model --preset paper --agents 8|--agents 8"
  "infer 1 agent|infer|--stage model --preset paper --agents 1|--agents 1"
)
for round in $(seq 1 "$rounds"); do
  for i in "${!rows[@]}"; do
    IFS='|' read -r name kind ours theirs <<<"${rows[$i]}"
    for side in "${sides[@]}"; do
      echo "[$name, round $round/$rounds] $side …" >&2
      file="$out/$i.$round.$side.json"
      # shellcheck disable=SC2086
      case $side in
        ours) "$cli" bench $ours --threads "$threads" --runs "$runs" --no-reference --json | tail -n 1 >"$file" ;;
        eager) "$python" "$peer" $theirs --threads "$threads" --runs "$runs" --json | tail -n 1 >"$file" ;;
        compiled) "$python" "$peer" $theirs --compile --threads "$threads" --runs "$runs" --json 2>/dev/null | tail -n 1 >"$file" ;;
      esac
    done
  done
done
"$python" - "$out" "$rounds" "${sides[*]}" "${rows[@]}" <<'PY'
import json, statistics, sys
out, rounds, sides, rows = sys.argv[1], int(sys.argv[2]), sys.argv[3].split(), sys.argv[4:]
peers = [s for s in sides if s != "ours"]
head = "| shape | ours | " + " | ".join(peers) + " | " + " | ".join(f"ours ÷ {p} (median; every round)" for p in peers) + " |"
print(head)
print("|---" * (2 + 2 * len(peers)) + "|")
for i, row in enumerate(rows):
    name, kind = row.split("|")[:2]
    def figure(r, side):
        d = json.load(open(f"{out}/{i}.{r}.{side}.json"))
        return d["samples_per_s"] if kind == "train" else d["median_ms"]
    unit = "samples/s" if kind == "train" else "ms"
    cells, ratios = {}, {}
    for side in sides:
        cells[side] = statistics.median(figure(r, side) for r in range(1, rounds + 1))
    for p in peers:
        ratios[p] = sorted(figure(r, "ours") / figure(r, p) for r in range(1, rounds + 1))
    line = f"| {name} | {cells['ours']:.1f} {unit} | " + " | ".join(f"{cells[p]:.1f} {unit}" for p in peers)
    # Inference ratios get three decimals: issue #30's bar (0.18×) sits at the second.
    digits = 2 if kind == "train" else 3
    line += " | " + " | ".join(
        f"**{statistics.median(ratios[p]):.{digits}f}×**; " + " ".join(f"{x:.{digits}f}" for x in ratios[p]) for p in peers) + " |"
    print(line)
print()
print("Training: ratio above 1 = ProphNet-rs faster. Inference: ratio below 1 = ProphNet-rs faster.")
PY
