#!/usr/bin/env bash
# The device check of the CUDA build (docs/gpu.md), on a machine with an NVIDIA GPU,
# Python + PyTorch and no Rust toolchain, from the repository root, with .device/
# made by scripts/device-prepare.sh. Every figure comes from this one run:
#   1. CUDA vs CPU outputs of the same network on the same batch (max |Δ|, goal ≤ 1e-3),
#   2. `bench` latency at the SPEC shapes (paper preset, 64 agents) in f32, bf16, f16,
#   3. training throughput (paper preset) at batch 32 and 64,
#   4. eager PyTorch on the same GPU, same shapes (the ratio is the figure),
#   5. a short real training run on synthetic data through the NCCL path (--gpus 1)
#      and one on --device cuda, whose losses must fall,
#   6. peak GPU memory (nvidia-smi, sampled every 100 ms) per step.
# Results: $OUT (or /tmp/device-check): device-check.log, results.jsonl, summary.md,
# gpu-memory.csv, train_log-gpus1.jsonl. Exit status 1 when a check fails.
# Steps 2–4 run ROUNDS times (default 2: the run and its rerun in one call).
# DEVICE=cpu PRESET=tiny RUNS=2 TRAIN_RUNS=2 TRAIN_STEPS=60 ROUNDS=1 BIN=path: a dry run of the script itself
# on a CPU machine (no GPU figures; the NCCL run is skipped).
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-/tmp/device-check}
mkdir -p "$out"
exec > >(tee "$out/device-check.log") 2>&1
results=$out/results.jsonl
: > "$results"
work=$(mktemp -d)
trap '[[ -n ${sampler:-} ]] && kill $sampler 2>/dev/null; rm -rf "$work"' EXIT

device=${DEVICE:-cuda}
runs=${RUNS:-50}
train_runs=${TRAIN_RUNS:-10}
train_steps=${TRAIN_STEPS:-300}
rounds=${ROUNDS:-2}
if [[ -n ${BIN:-} ]]; then
    bin=$BIN
else
    bin=$work/prophnet-cli
    python3 -c "import lzma,shutil,sys; shutil.copyfileobj(lzma.open('.device/prophnet-cli.xz'), open(sys.argv[1],'wb'))" "$bin"
    chmod +x "$bin"
fi

# The CUDA 13 libraries: PyTorch's NVIDIA wheels, the toolkit, the driver. cudarc looks
# for libnccl.so (the wheel has libnccl.so.2 only): a link in $work/lib.
mkdir -p "$work/lib"
libdirs=$(python3 - <<'PY'
import glob, os, site
dirs = []
for sp in site.getsitepackages():
    for d in sorted(glob.glob(os.path.join(sp, "nvidia", "*", "lib"))):
        dirs.append(d)
print(":".join(dirs))
PY
)
nccl=$(IFS=:; for d in $libdirs; do ls "$d"/libnccl.so* 2>/dev/null; done | head -1)
[[ -n $nccl ]] && ln -sf "$nccl" "$work/lib/libnccl.so"
export LD_LIBRARY_PATH=$work/lib:$libdirs:/usr/local/cuda/lib64:/usr/local/nvidia/lib64:${LD_LIBRARY_PATH:-}

echo "== device"
: > "$out/gpu-memory.csv"
sampler=
if command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    nvidia-smi --query-gpu=timestamp,memory.used --format=csv,noheader,nounits -lms 100 > "$out/gpu-memory.csv" &
    sampler=$!
else
    echo "!! no nvidia-smi: no GPU memory figures"
fi
python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name() if torch.cuda.is_available() else 'no CUDA')" || echo "!! no PyTorch"

failed=0
# step NAME COMMAND...: runs a step, tags its JSON line with the step's name and the
# GPU memory peak seen while it ran.
step() {
    local name=$1; shift
    echo "== $name: $*"
    local before; before=$(wc -l < "$out/gpu-memory.csv")
    local start; start=$(date +%s.%N)
    if "$@" > "$work/step.out"; then
        local peak; peak=$(tail -n +"$((before + 1))" "$out/gpu-memory.csv" | awk -F', ' 'BEGIN{m=0} {if ($2+0>m) m=$2+0} END{print m}')
        [[ -n $sampler ]] || peak=0
        local line; line=$(grep '^{' "$work/step.out" | tail -1)
        cat "$work/step.out"
        python3 - "$name" "$peak" "$start" "$line" >> "$results" <<'PY'
import json, sys, time
name, peak, start, line = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
value = json.loads(line) if line else {}
value.update(step=name, gpu_memory_peak_mib=peak, wall_s=time.time() - start)
print(json.dumps(value))
PY
    else
        cat "$work/step.out"
        echo "!! $name failed"
        echo "{\"step\": \"$name\", \"failed\": true}" >> "$results"
        failed=1
    fi
}

shapes=(--preset "${PRESET:-paper}" --agents 64 --neighbors 32 --polylines 128 --segments 10)
train_shapes=(--stage train --preset "${PRESET:-paper}" --dropout 0)
# Every timing twice (the run and its rerun, in one call: one machine start), PyTorch
# interleaved with ours so that each pair is timed close together.
for round in $(seq 1 "$rounds"); do
    r=r$round
    step "latency-f32-$r" "$bin" bench --device "$device" "${shapes[@]}" --runs "$runs" --json
    step "latency-bf16-$r" "$bin" bench --device "$device" "${shapes[@]}" --runs "$runs" --dtype bf16 --json
    step "latency-f16-$r" "$bin" bench --device "$device" "${shapes[@]}" --runs "$runs" --dtype f16 --json
    step "train-32-$r" "$bin" bench --device "$device" "${train_shapes[@]}" --batch-size 32 --runs "$train_runs" --json
    step "train-64-$r" "$bin" bench --device "$device" "${train_shapes[@]}" --batch-size 64 --runs "$train_runs" --json
    if [[ -f .device/torch_prophnet.py ]]; then
        peer=(python3 scripts/torch_peer_device.py --peer .device/torch_prophnet.py --device "$device")
        step "torch-latency-f32-$r" "${peer[@]}" --runs "$runs"
        step "torch-latency-bf16-$r" "${peer[@]}" --runs "$runs" --dtype bf16
        step "torch-train-32-$r" "${peer[@]}" --train --batch 32 --runs "$train_runs"
        step "torch-train-64-$r" "${peer[@]}" --train --batch 64 --runs "$train_runs"
    else
        echo "!! SKIPPED the PyTorch comparison: no .device/torch_prophnet.py (scripts/device-prepare.sh copies it)"
    fi
done

echo "== synthetic data (300 train + 30 val scenes)"
"$bin" synth --out "$work/synth" --scenes 300 --seed 0 --split-val 30 > /dev/null || failed=1
train_run() {
    local name=$1; shift
    step "$name" "$bin" train --data "$work/synth" --out "$work/$name" --preset small \
        --batch-size 32 --max-steps "$train_steps" --epochs 100 --lr 1e-3 "$@"
    [[ -f $work/$name/summary.json ]] && python3 - "$work/$name/summary.json" >> "$results" <<PY
import json, sys
value = json.load(open(sys.argv[1]))
value["step"] = "$name-summary"
print(json.dumps(value))
PY
}
if [[ $device == cpu ]]; then
    echo "!! SKIPPED the --gpus 1 (NCCL) training run: DEVICE=cpu"
else
    train_run train-run-gpus1 --gpus 1
fi
train_run "train-run-$device" --device "$device"
cp "$work/train-run-gpus1/train_log.jsonl" "$out/train_log-gpus1.jsonl" 2>/dev/null

[[ -n $sampler ]] && kill $sampler 2>/dev/null
python3 scripts/device-summary.py "$results" "$work" > "$out/summary.md" || failed=1
cat "$out/summary.md"
exit $failed
