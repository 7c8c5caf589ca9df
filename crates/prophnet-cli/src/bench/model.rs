//! `bench --stage model`: latency of one forward pass + decoding at the SPEC shapes
//! (or any other), per stage, against a baseline timed in the same run (the
//! reference path on the CPU, the CPU twin on a GPU), optionally per kernel family,
//! with the FLOP count and the machine's matmul rate.

use anyhow::{bail, Result};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use prophnet_data::Batch;
use prophnet_model::checkpoint::convert_model;
use prophnet_model::cpu::{with_kernels, with_reference_path, Kernels};
use prophnet_model::device::{device_description, device_name, gpu_memory};
use prophnet_model::flops::{executed_macs_per_agent, flops_per_agent, parameter_count, Shapes};
use prophnet_model::{ModelConfig, ProphNet, StageTimes};

use super::{gpu_memory_json, matmul_gflops, median, random_samples, BenchArgs};

/// Per-stage medians (ms) and the min total of `runs` timed forward passes after
/// three warm-ups.
struct Timing {
    stages_ms: serde_json::Value,
    median_ms: f64,
    min_ms: f64,
    runs: usize,
}

fn time_model(model: &ProphNet, batch: &Batch, runs: usize) -> Result<Timing> {
    for _ in 0..3 {
        model.predict_timed(batch)?;
    }
    let mut times: Vec<StageTimes> = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        times.push(model.predict_timed(batch)?.1);
    }
    let stage = |f: fn(&StageTimes) -> f64| -> f64 {
        median(&mut times.iter().map(f).collect::<Vec<_>>()) * 1e3
    };
    Ok(Timing {
        stages_ms: serde_json::json!({"encoders": stage(|s| s.encoders), "proposals": stage(|s| s.proposals), "anchors_acsr_attention": stage(|s| s.anchors), "aip_heads": stage(|s| s.heads), "nms_decode": stage(|s| s.decode)}),
        median_ms: stage(|s| s.total),
        min_ms: times.iter().map(|s| s.total).fold(f64::INFINITY, f64::min) * 1e3,
        runs: times.len(),
    })
}

/// Largest difference between the fast and the reference path's raw outputs.
fn reference_difference(model: &ProphNet, batch: &Batch) -> Result<f32> {
    let fused = model.forward_t(batch, false)?;
    let reference = with_reference_path(|| model.forward_t(batch, false))?;
    Ok(output_difference(&fused, &reference)?.0)
}

/// Largest absolute difference of two forward passes' means, logits and anchor
/// endpoints (compared on the CPU, in f32: the outputs may live on two devices), and
/// the largest |value| of `b`'s (the difference's scale).
fn output_difference(
    a: &prophnet_model::ModelOutput,
    b: &prophnet_model::ModelOutput,
) -> Result<(f32, f32)> {
    let mut worst = 0f32;
    let mut scale = 0f32;
    for (x, y) in [
        (&a.means, &b.means),
        (&a.logits, &b.logits),
        (&a.anchor_endpoints, &b.anchor_endpoints),
    ] {
        let x = x.to_device(&Device::Cpu)?;
        let y = y.to_device(&Device::Cpu)?;
        worst = worst.max(prophnet_model::compare::max_abs_diff(&x, &y)?);
        scale = scale.max(prophnet_model::compare::max_abs(&y)?);
    }
    Ok((worst, scale))
}

/// The precision named by `--dtype`.
fn dtype_from_name(name: &str) -> Result<DType> {
    Ok(match name {
        "f32" => DType::F32,
        "bf16" => DType::BF16,
        "f16" => DType::F16,
        other => bail!("unknown --dtype `{other}` (f32, bf16, f16)"),
    })
}

const STAGES: [&str; 5] = [
    "encoders",
    "proposals",
    "anchors_acsr_attention",
    "aip_heads",
    "nms_decode",
];

/// The baseline of a run: its timing, its kind, the largest output difference to the
/// benchmarked path and (on another device) the outputs' scale.
struct Baseline {
    kind: &'static str,
    timing: Timing,
    difference: f32,
    output_scale: Option<f32>,
}

/// Everything `--stage model` measured.
struct ModelBench {
    fast: Timing,
    baseline: Option<Baseline>,
    ablation: Vec<(&'static str, Timing)>,
    /// Network FLOPs per agent, and those the fast path executes.
    flops: f64,
    executed: Option<f64>,
    matmul_rate: f64,
    params: usize,
    gpu_memory_after: serde_json::Value,
    on_cpu_in_f32: bool,
}

/// Cumulative kernel sets, each timed in the same run: the reference, then one fast
/// kernel family added at a time. The fourth row still computes the network op for
/// op as written; the fifth adds the exact algebraic fold of the encoders' input
/// projection and pre-norm; the last the training kernels (dense layers as one op on
/// the tiled GEMM, the max-pool; they also run in evaluation).
const ABLATION: [(&str, Kernels); 6] = [
    ("reference (candle ops)", Kernels::NONE),
    (
        "+ parallel GELU",
        Kernels {
            activation: true,
            ..Kernels::NONE
        },
    ),
    (
        "+ fused attention core",
        Kernels {
            activation: true,
            attention: true,
            ..Kernels::NONE
        },
    ),
    (
        "+ fused gMLP gating (op for op)",
        Kernels {
            fold_input: false,
            training: false,
            ..Kernels::ALL
        },
    ),
    (
        "+ input projection folded",
        Kernels {
            training: false,
            ..Kernels::ALL
        },
    ),
    ("+ training kernels' dense layer etc. (all)", Kernels::ALL),
];

pub(super) fn bench_model(
    args: &BenchArgs,
    cfg: &ModelConfig,
    device: &Device,
    threads: usize,
) -> Result<()> {
    let bench = measure(args, cfg, device)?;
    if args.json {
        println!("{}", bench_json(args, &bench, device, threads));
    } else {
        print_bench(args, &bench, device, threads);
    }
    Ok(())
}

/// Builds the network (on the CPU in f32 — its seeded initialisation is the same
/// everywhere — copied to the device and precision benchmarked) and times it, its
/// baseline and the ablation rows.
fn measure(args: &BenchArgs, cfg: &ModelConfig, device: &Device) -> Result<ModelBench> {
    let dtype = dtype_from_name(&args.dtype)?;
    let varmap = VarMap::new();
    let cpu_model = ProphNet::new_trainable(cfg, &varmap, &Device::Cpu)?;
    let samples = random_samples(cfg, args.agents, args.neighbors, args.polylines, 7);
    let cpu_batch = Batch::collate(&samples, &cfg.features, &Device::Cpu)?;
    let on_cpu_in_f32 = device.is_cpu() && dtype == DType::F32;
    // The model as `predict` runs it: fixed (loaded) weights, whose layers keep
    // their packed and folded forms (`prophnet_model::cpu::Prepared`); elsewhere a
    // copy on the device in the precision benchmarked.
    let model = convert_model(&cpu_model, &varmap, dtype, device)?;
    let batch = if on_cpu_in_f32 {
        cpu_batch.clone()
    } else {
        cpu_batch.to_device(device)?.to_dtype(dtype)?
    };
    let fast = time_model(&model, &batch, args.runs)?;
    let gpu_memory_after = gpu_memory_json(device);
    // The baseline of the same run: on the CPU in f32, candle's composed ops (the
    // fast kernels' reference); anywhere else, the same network on the CPU in f32
    // with the fast kernels (the device check's max |Δ|).
    let baseline = if args.no_reference {
        None
    } else if on_cpu_in_f32 {
        let difference = reference_difference(&model, &batch)?;
        Some(Baseline {
            kind: "reference path (candle's composed ops)",
            timing: with_reference_path(|| time_model(&model, &batch, args.runs))?,
            difference,
            output_scale: None,
        })
    } else {
        let (difference, scale) = output_difference(
            &model.forward_t(&batch, false)?,
            &cpu_model.forward_t(&cpu_batch, false)?,
        )?;
        Some(Baseline {
            kind: "cpu f32 (fast kernels)",
            timing: time_model(&cpu_model, &cpu_batch, args.runs)?,
            difference,
            output_scale: Some(scale),
        })
    };
    let ablation = if args.ablation {
        ABLATION
            .into_iter()
            .map(|(name, kernels)| {
                with_kernels(kernels, || time_model(&model, &batch, args.runs)).map(|t| (name, t))
            })
            .collect::<Result<_>>()?
    } else {
        Vec::new()
    };
    let shapes = Shapes {
        neighbors: args.neighbors,
        polylines: args.polylines,
    };
    Ok(ModelBench {
        fast,
        baseline,
        ablation,
        flops: flops_per_agent(cfg, shapes) as f64,
        executed: executed_macs_per_agent(cfg, shapes).map(|macs| 2.0 * macs as f64),
        matmul_rate: matmul_gflops(device, dtype)?,
        params: parameter_count(&varmap),
        gpu_memory_after,
        on_cpu_in_f32,
    })
}

impl ModelBench {
    /// Network FLOP/s at the median time, and the fast path's executed FLOP/s.
    fn rates(&self, agents: usize) -> (f64, Option<f64>) {
        let per_second = agents as f64 / (self.fast.median_ms / 1e3) / 1e9;
        (
            self.flops * per_second,
            self.executed.map(|e| e * per_second),
        )
    }
}

fn bench_json(
    args: &BenchArgs,
    bench: &ModelBench,
    device: &Device,
    threads: usize,
) -> serde_json::Value {
    let fast = &bench.fast;
    let (achieved, executed_rate) = bench.rates(args.agents);
    let mut value = serde_json::json!({
        "median_ms": fast.median_ms, "min_ms": fast.min_ms, "gflops_per_agent": bench.flops / 1e9, "params": bench.params, "threads": threads,
        "device": device_name(device), "device_description": device_description(device), "dtype": args.dtype,
        "gpu_memory_after_timing": bench.gpu_memory_after, "agents": args.agents, "neighbors": args.neighbors, "polylines": args.polylines, "segments": args.segments,
        "preset": args.preset, "flop_convention": "multiply-add = 2 FLOPs", "runs": fast.runs,
        "stages_ms": fast.stages_ms,
        "executed_gflops_per_agent": bench.executed.map(|e| e / 1e9),
        "achieved_gflops_per_s": achieved, "achieved_executed_gflops_per_s": executed_rate,
        "matmul_gflops_per_s": bench.matmul_rate,
        "fraction_of_matmul_rate": executed_rate.unwrap_or(achieved) / bench.matmul_rate,
    });
    if let Some(baseline) = &bench.baseline {
        let timing = &baseline.timing;
        value["reference"] = serde_json::json!({
            "kind": baseline.kind, "median_ms": timing.median_ms, "min_ms": timing.min_ms, "stages_ms": timing.stages_ms,
            "speedup": timing.median_ms / fast.median_ms, "max_abs_output_difference": baseline.difference,
            "output_scale": baseline.output_scale,
        });
    }
    if !bench.ablation.is_empty() {
        value["ablation"] = bench
            .ablation
            .iter()
            .map(|(name, t)| serde_json::json!({"kernels": name, "median_ms": t.median_ms, "min_ms": t.min_ms, "stages_ms": t.stages_ms}))
            .collect();
    }
    value
}

fn print_bench(args: &BenchArgs, bench: &ModelBench, device: &Device, threads: usize) {
    let fast = &bench.fast;
    println!(
        "ProphNet ({}) forward, {} agents × (B={}, L={}×{}), {} {} ({threads} CPU threads), {} runs",
        args.preset,
        args.agents,
        args.neighbors,
        args.polylines,
        args.segments,
        device_description(device),
        args.dtype,
        fast.runs
    );
    let ms = |v: &serde_json::Value, key: &str| v[key].as_f64().unwrap_or(0.0);
    match &bench.baseline {
        Some(baseline) => {
            let timing = &baseline.timing;
            if bench.on_cpu_in_f32 {
                println!("  stage                      fast ms  reference ms  speed-up");
            } else {
                println!(
                    "  stage                  {:>8} ms  cpu f32 ms  speed-up",
                    device_name(device)
                );
            }
            for key in STAGES {
                let (f, r) = (ms(&fast.stages_ms, key), ms(&timing.stages_ms, key));
                println!("  {key:<24} {f:>9.2}  {r:>12.2}  {:>7.2}×", r / f.max(1e-9));
            }
            println!(
                "  total                    {:>9.2}  {:>12.2}  {:>7.2}×   (min {:.2} / {:.2})",
                fast.median_ms,
                timing.median_ms,
                timing.median_ms / fast.median_ms,
                fast.min_ms,
                timing.min_ms
            );
            println!(
                "  outputs vs the {}: max |Δ| = {:.2e}",
                baseline.kind, baseline.difference
            );
        }
        None => {
            println!("  stage                     median ms");
            for key in STAGES {
                println!("  {key:<24}  {:>9.2}", ms(&fast.stages_ms, key));
            }
            println!(
                "  total                     {:>9.2}  (min {:.2})",
                fast.median_ms, fast.min_ms
            );
        }
    }
    if !bench.ablation.is_empty() {
        println!("  kernels (cumulative, same run)       encoders  proposals  attention  heads+NMS   total ms");
        for (name, t) in &bench.ablation {
            println!(
                "  {name:<34} {:>9.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
                ms(&t.stages_ms, "encoders"),
                ms(&t.stages_ms, "proposals"),
                ms(&t.stages_ms, "anchors_acsr_attention"),
                ms(&t.stages_ms, "aip_heads") + ms(&t.stages_ms, "nms_decode"),
                t.median_ms
            );
        }
    }
    let (achieved, executed_rate) = bench.rates(args.agents);
    println!(
        "  {:.3} GFLOPs/agent (multiply-add = 2, analytic count of the network), {} parameters",
        bench.flops / 1e9,
        bench.params
    );
    println!("  network FLOPs / median time: {achieved:.1} GFLOP/s");
    if let (Some(executed), Some(rate)) = (bench.executed, executed_rate) {
        println!(
            "  executed by the fast path: {:.3} GFLOPs/agent (folded encoders, t0-only relations, target-only last AcSR layer with folded keys and values) = {rate:.1} GFLOP/s",
            executed / 1e9
        );
    }
    println!(
        "  1024³ {} matmul (candle) in this run: {:.1} GFLOP/s; executed rate = {:.0} % of it",
        args.dtype,
        bench.matmul_rate,
        100.0 * executed_rate.unwrap_or(achieved) / bench.matmul_rate
    );
    if let Some((used, total)) = gpu_memory(device) {
        println!(
            "  GPU memory in use after timing (all processes): {:.2} GiB of {:.1} GiB",
            used as f64 / (1u64 << 30) as f64,
            total as f64 / (1u64 << 30) as f64
        );
    }
}
