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


rounds = sorted({step.rsplit("-r", 1)[1] for step in results if step.startswith("latency-f32-r")})
first = f"latency-f32-r{rounds[0]}" if rounds else "latency-f32-r1"
device = get(first, "device_description") or "?"
print(f"# Device check: {device}\n")
print(f"Rounds (run and rerun, same call): {len(rounds)}.\n")
print("| round | precision | ProphNet-rs ms | PyTorch eager ms | PyTorch / ours | CPU f32 ms (same run) | max abs diff vs CPU f32 | output scale | GPU memory peak MiB |")
print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
for r in rounds:
    for dtype in ["f32", "bf16", "f16"]:
        name = f"latency-{dtype}-r{r}"
        ours = get(name, "median_ms")
        torch = get(f"torch-latency-{dtype}-r{r}", "median_ms")
        ratio = torch / ours if ours and torch else None
        diff = get(name, "reference", "max_abs_output_difference")
        print(f"| {r} | {dtype} | {fmt(ours)} | {fmt(torch)} | {fmt(ratio)}× | {fmt(get(name, 'reference', 'median_ms'))} "
              f"| {'—' if diff is None else f'{diff:.2e}'} | {fmt(get(name, 'reference', 'output_scale'))} "
              f"| {fmt(get(name, 'gpu_memory_peak_mib'), 0)} |")
        if get(name, "failed") or ours is None:
            failures.append(f"{name} did not run")
    diff = get(f"latency-f32-r{r}", "reference", "max_abs_output_difference")
    if diff is None or diff > 1e-3:
        failures.append(f"round {r}: CUDA vs CPU f32 max |Δ| = {diff} (goal ≤ 1e-3)")
latencies = [get(f"latency-f32-r{r}", "median_ms") for r in rounds]
print(f"\nf32 latency per {get(first, 'agents')} agents ({get(first, 'preset')} preset), each round: "
      + ", ".join(fmt(x) for x in latencies) + " ms (goal ≤ 5 ms on an H100).\n")

print(f"| round | training ({get('train-32-r1', 'preset') or '?'} preset) | ProphNet-rs samples/s | PyTorch eager samples/s | ours / PyTorch | step ms | GPU memory peak MiB |")
print("|---|---|---:|---:|---:|---:|---:|")
for r in rounds:
    for batch in [32, 64]:
        name = f"train-{batch}-r{r}"
        ours = get(name, "samples_per_s")
        torch = get(f"torch-train-{batch}-r{r}", "samples_per_s")
        ratio = ours / torch if ours and torch else None
        print(f"| {r} | batch {batch} | {fmt(ours, 1)} | {fmt(torch, 1)} | {fmt(ratio)}× | {fmt(get(name, 'median_step_ms'))} "
              f"| {fmt(get(name, 'gpu_memory_peak_mib'), 0)} |")
        if ours is None:
            failures.append(f"{name} did not run")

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
