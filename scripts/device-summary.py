"""Summary of scripts/device-check.sh: reads its results.jsonl (and the training runs'
logs in the work folder) and prints a Markdown report with the checks' verdicts.
Exit status 1 when a check fails.

  python3 scripts/device-summary.py RESULTS.jsonl WORK_DIR
"""
import json, os, statistics, sys

results = {}
for line in open(sys.argv[1]):
    line = line.strip()
    if line:
        value = json.loads(line)
        results[value["step"]] = value
work = sys.argv[2]
failures = []


def get(step, *keys):
    value = results.get(step)
    for key in keys:
        if not isinstance(value, dict):
            return None
        value = value.get(key)
    return value


def fmt(x, digits=2):
    return "—" if x is None else f"{x:.{digits}f}"


device = get("latency-f32", "device_description") or "?"
print(f"# Device check: {device}\n")
print("| precision | ProphNet-rs ms | PyTorch eager ms | PyTorch / ours | CPU f32 ms (same run) | max abs diff vs CPU f32 | output scale | GPU memory peak MiB |")
print("|---|---:|---:|---:|---:|---:|---:|---:|")
for dtype in ["f32", "bf16", "f16"]:
    ours = get(f"latency-{dtype}", "median_ms")
    torch = get(f"torch-latency-{dtype}", "median_ms")
    ratio = torch / ours if ours and torch else None
    diff = get(f"latency-{dtype}", "reference", "max_abs_output_difference")
    print(f"| {dtype} | {fmt(ours)} | {fmt(torch)} | {fmt(ratio)}× | {fmt(get(f'latency-{dtype}', 'reference', 'median_ms'))} "
          f"| {'—' if diff is None else f'{diff:.2e}'} | {fmt(get(f'latency-{dtype}', 'reference', 'output_scale'))} "
          f"| {fmt(get(f'latency-{dtype}', 'gpu_memory_peak_mib'), 0)} |")
    if get(f"latency-{dtype}", "failed"):
        failures.append(f"latency in {dtype} failed to run")
diff = get("latency-f32", "reference", "max_abs_output_difference")
if diff is None or diff > 1e-3:
    failures.append(f"CUDA vs CPU f32 max |Δ| = {diff} (goal ≤ 1e-3)")
ours_ms = get("latency-f32", "median_ms")
print(f"\nf32 latency per {get('latency-f32', 'agents')} agents ({get('latency-f32', 'preset')} preset): {fmt(ours_ms)} ms (goal ≤ 5 ms on an H100).\n")

print(f"| training ({get('train-32', 'preset') or '?'} preset) | ProphNet-rs samples/s | PyTorch eager samples/s | ours / PyTorch | step ms | GPU memory peak MiB |")
print("|---|---:|---:|---:|---:|---:|")
for batch in [32, 64]:
    ours = get(f"train-{batch}", "samples_per_s")
    torch = get(f"torch-train-{batch}", "samples_per_s")
    ratio = ours / torch if ours and torch else None
    print(f"| batch {batch} | {fmt(ours, 1)} | {fmt(torch, 1)} | {fmt(ratio)}× | {fmt(get(f'train-{batch}', 'median_step_ms'))} "
          f"| {fmt(get(f'train-{batch}', 'gpu_memory_peak_mib'), 0)} |")
    if ours is None:
        failures.append(f"training throughput at batch {batch} did not run")

print("\n| short training run (small preset, batch 32) | loss, first 20 steps | loss, last 20 steps | samples/s | best val brier-minFDE_6 |")
print("|---|---:|---:|---:|---:|")
for name in [s for s in results if s.startswith("train-run-") and not s.endswith("-summary")]:
    log = os.path.join(work, name, "train_log.jsonl")
    losses = [json.loads(l)["loss"] for l in open(log)] if os.path.exists(log) else []
    first = statistics.mean(losses[:20]) if len(losses) >= 40 else None
    last = statistics.mean(losses[-20:]) if len(losses) >= 40 else None
    summary = results.get(f"{name}-summary", {})
    print(f"| {name} | {fmt(first, 3)} | {fmt(last, 3)} | {fmt(summary.get('samples_per_second'), 1)} | {fmt(summary.get('best_brier_minFDE_6'), 3)} |")
    if first is None or last is None or not last < first:
        failures.append(f"{name}: the loss did not fall ({first} → {last}, {len(losses)} steps)")

print()
if failures:
    print("FAILED:\n" + "\n".join(f"- {f}" for f in failures))
    sys.exit(1)
print("All checks passed.")
