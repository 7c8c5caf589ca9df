#!/usr/bin/env bash
# Builds the CUDA binary of prophnet-cli on a machine with no GPU and no CUDA install:
# nvcc, the CUDA headers and libcudart come from NVIDIA's PyPI wheels (docs/gpu.md).
#
#   scripts/cuda-build.sh                  # → $CARGO_TARGET_DIR/release/prophnet-cli (cuda)
#   CUDA_COMPUTE_CAP=80 scripts/cuda-build.sh   # another GPU generation (default 90: H100/H200)
#
# Environment: PROPHNET_CUDA_HOME (where the wheels are unpacked, default
# ~/.cache/prophnet-cuda), CUDA_WHEEL_VERSION (default 13.0.*: it must not be newer than
# what the target machine's driver supports — PTX from a newer nvcc is refused at load).
set -euo pipefail
cd "$(dirname "$0")/.."

cuda_home=${PROPHNET_CUDA_HOME:-$HOME/.cache/prophnet-cuda}
version=${CUDA_WHEEL_VERSION:-13.0.*}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
root=$cuda_home/root/nvidia/cu13
# nvcc and ptxas, nvvm (cicc), cudart + headers, CCCL (cub, thrust, nv/target), crt headers.
wheels=(nvidia-cuda-nvcc nvidia-nvvm nvidia-cuda-runtime nvidia-cuda-cccl nvidia-cuda-crt)

if [[ ! -x $root/bin/nvcc || ! -e $root/include/cccl/cub/cub.cuh ]]; then
    echo "== fetching the CUDA $version toolkit wheels into $cuda_home"
    mkdir -p "$cuda_home/wheels" "$cuda_home/root"
    specs=()
    for w in "${wheels[@]}"; do specs+=("$w==$version"); done
    python3 -m pip download --no-deps --only-binary=:all: \
        --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux_2_12_x86_64 \
        -d "$cuda_home/wheels" "${specs[@]}"
    for w in "$cuda_home"/wheels/*.whl; do
        python3 -m zipfile -e "$w" "$cuda_home/root"
    done
    chmod +x "$root"/bin/* "$root"/nvvm/bin/* 2>/dev/null || true
fi
# The wheels ship versioned sonames only; the linker looks for the bare name.
ln -sf libcudart.so.13 "$root/lib/libcudart.so"

export PATH=$root/bin:$PATH
export CUDA_HOME=$root CUDA_PATH=$root
export LIBRARY_PATH=$root/lib${LIBRARY_PATH:+:$LIBRARY_PATH}
nvcc --version | tail -2
echo "== cargo build --release -p prophnet-cli --features cuda (sm_$CUDA_COMPUTE_CAP)"
cargo build --release -p prophnet-cli --features cuda "$@"
