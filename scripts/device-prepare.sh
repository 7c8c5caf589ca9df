#!/usr/bin/env bash
# Prepares the device check on this (GPU-less) machine: builds the CUDA binary
# (scripts/cuda-build.sh), and puts it, compressed, with the PyTorch peer into .device/
# (ignored by git), the folder the device tool carries. Then, on the GPU machine:
#
#   device run, carry [".device"]:  bash scripts/device-check.sh
#
# (docs/gpu.md: "The device check"). PEER: the peer script (default ../shared/peers/torch_prophnet.py).
set -euo pipefail
cd "$(dirname "$0")/.."
peer=${PEER:-../shared/peers/torch_prophnet.py}
target=${CARGO_TARGET_DIR:-$HOME/.cache/prophnet-target-cuda}
CARGO_TARGET_DIR=$target scripts/cuda-build.sh
exclude=$(git rev-parse --git-path info/exclude)
mkdir -p "$(dirname "$exclude")"
grep -qx '/.device/' "$exclude" 2>/dev/null || echo '/.device/' >> "$exclude"
mkdir -p .device
strip -o .device/prophnet-cli "$target/release/prophnet-cli"
# The carried tree is limited to 64 MiB: the binary travels xz-compressed.
rm -f .device/prophnet-cli.xz
xz -T0 -6 .device/prophnet-cli
if [[ -f $peer ]]; then
    cp "$peer" .device/torch_prophnet.py
else
    echo "warning: no PyTorch peer at $peer; the device check will skip the PyTorch comparison" >&2
fi
ls -la .device
du -sh .device
