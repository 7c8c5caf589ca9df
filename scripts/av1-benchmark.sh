#!/usr/bin/env bash
# The AV1 table of the README: ProphNet (the default AV1 model, or CHECKPOINT), the
# nearest-neighbour baseline and constant velocity on the validation sequences, k = 1
# and 6. Usage:
#   scripts/av1-benchmark.sh AV1_ROOT [CHECKPOINT]
# AV1_ROOT holds train/ and val/ folders of CSVs; unpack the shared data with
#   tar --zstd -xf ../shared/data/av1/train.tar.zst -C AV1_ROOT   (and val.tar.zst)
# Uses a release build of prophnet-cli (built if missing).
set -euo pipefail
root="${1:?usage: scripts/av1-benchmark.sh AV1_ROOT [CHECKPOINT]}"
checkpoint="${2:-}"
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/prophnet-target}"
cargo build --release -p prophnet-cli
cli="$CARGO_TARGET_DIR/release/prophnet-cli"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
echo "| model | minADE_1 | minFDE_1 | MR_1 | minADE_6 | minFDE_6 | MR_6 | brier-minFDE_6 | p-minFDE_6 |"
echo "|---|---:|---:|---:|---:|---:|---:|---:|---:|"
for model in prophnet nearest-neighbor constant-velocity; do
  args=(--model "$model")
  [[ "$model" == prophnet && -n "$checkpoint" ]] && args+=(--checkpoint "$checkpoint")
  [[ "$model" == nearest-neighbor ]] && args+=(--train-data "$root/train")
  "$cli" predict "$root/val" "${args[@]}" --out "$out/$model.parquet" --quiet >/dev/null 2>"$out/$model.log" \
    || { cat "$out/$model.log" >&2; exit 1; }
  "$cli" evaluate --data "$root/val" --submission "$out/$model.parquet" --json | tail -1 | python3 -c '
import json, sys
m = json.load(sys.stdin)
keys = ["minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6", "p_minFDE_6"]
print("| " + sys.argv[1] + " | " + " | ".join(f"{m[k]:.3f}" for k in keys) + " |")
' "$model"
done
