#!/usr/bin/env bash
# Training throughput of ProphNet-rs against the eager-PyTorch peer, in the same run, on
# the same machine and thread count: one training step (forward, hydra + endpoint loss,
# backward, Adam) at the two shapes of issue #13, with the paper's per-step head on both
# sides (`--trajectory-basis 0`) and no dropout (the peer's layers have dropout 0.0).
# Prints a table with the ratio.
#
#   scripts/train-vs-pytorch.sh PYTHON_WITH_TORCH [THREADS] [RUNS] [ROUNDS]
#
# PROPHNET_CLI (default target/release/prophnet-cli, or $CARGO_TARGET_DIR/release/…)
# and PROPHNET_PEERS (default ../shared/peers) override the binaries' locations.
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
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# name | our flags | peer flags
rows=(
  "small-32|--preset small --trajectory-basis 0 --batch-size 32 --neighbors 8 --polylines 48|--batch 32 --dim 64 --neighbors 8 --polylines 48"
  "paper-8|--preset paper --dropout 0 --batch-size 8|--batch 8"
)
# Rounds alternate the two sides so that a slow spell of the machine hits both; each
# row reports the round with the median ratio.
for round in $(seq 1 "$rounds"); do
  for row in "${rows[@]}"; do
    IFS='|' read -r name ours theirs <<<"$row"
    echo "[$name, round $round/$rounds] ProphNet-rs …" >&2
    # shellcheck disable=SC2086
    "$cli" bench --stage train $ours --threads "$threads" --runs "$runs" --no-reference --json \
      | tail -n 1 >"$out/$name.$round.ours.json"
    echo "[$name, round $round/$rounds] eager PyTorch …" >&2
    # shellcheck disable=SC2086
    "$python" "$peer" --train $theirs --threads "$threads" --json | tail -n 1 >"$out/$name.$round.torch.json"
  done
done
"$python" - "$out" "$rounds" "${rows[@]%%|*}" <<'PY'
import json, sys
out, rounds, names = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
print("| preset, batch | ours samples/s | forward + loss | backward | Adam | peak RSS | PyTorch samples/s | ratio (median of rounds) | all rounds |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
for name in names:
    pairs = []
    for r in range(1, rounds + 1):
        ours = json.load(open(f"{out}/{name}.{r}.ours.json"))
        torch = json.load(open(f"{out}/{name}.{r}.torch.json"))
        pairs.append((ours["samples_per_s"] / torch["samples_per_s"], ours, torch))
    pairs.sort(key=lambda p: p[0])
    ratio, ours, torch = pairs[len(pairs) // 2]
    every = " ".join(f"{p[0]:.2f}" for p in sorted(pairs, key=lambda p: p[0]))
    print(f"| {name} | {ours['samples_per_s']:.1f} | {ours['forward_ms']:.0f} ms | {ours['backward_ms']:.0f} ms "
          f"| {ours['optimizer_ms']:.0f} ms | {ours['peak_rss_bytes'] / 2**20:.0f} MB "
          f"| {torch['samples_per_s']:.1f} | {ratio:.2f}× | {every} |")
PY
