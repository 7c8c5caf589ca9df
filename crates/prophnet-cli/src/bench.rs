//! `bench`: model latency at the SPEC shapes with a per-stage breakdown and the
//! machine's matmul rate measured in the same run; featurization and training
//! throughput.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use clap::Args;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::features::{AgentSample, SampleMeta};
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{Batch, ObjectCategory, ObjectType, TargetSelection};
use prophnet_model::checkpoint::convert_model;
use prophnet_model::cpu::{with_kernels, with_reference_path, Kernels};
use prophnet_model::device::{device_description, device_from_name, device_name, gpu_memory};
use prophnet_model::flops::{executed_macs_per_agent, flops_per_agent, parameter_count, Shapes};
use prophnet_model::{ModelConfig, ProphNet, StageTimes};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

#[derive(Args)]
pub struct BenchArgs {
    /// model | data | train
    #[arg(long, default_value = "model")]
    stage: String,
    #[arg(long, default_value_t = 64)]
    agents: usize,
    #[arg(long, default_value_t = 32)]
    neighbors: usize,
    #[arg(long, default_value_t = 128)]
    polylines: usize,
    #[arg(long, default_value_t = 10)]
    segments: usize,
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// CPU threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// cpu | cuda | cuda:N | auto. On a GPU, `--stage model` also runs the same
    /// network on the CPU (f32) in the same run and reports the largest output
    /// difference.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Precision of `--stage model`: f32, bf16 or f16 (weights and inputs converted
    /// from the f32 model; NMS and decoding in f32).
    #[arg(long, default_value = "f32")]
    dtype: String,
    #[arg(long, default_value = "paper")]
    preset: String,
    /// A split folder for --stage data.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Scratch cache folder for --stage data (must not exist; removed afterwards;
    /// default: under the system's temp folder).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Batch size for --stage train.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    #[arg(long)]
    json: bool,
    /// Skip timing the reference path (candle's composed ops, no fast kernels) in
    /// the same run.
    #[arg(long)]
    no_reference: bool,
    /// Also time each fast-kernel family added one at a time (same run).
    #[arg(long)]
    ablation: bool,
    /// Override the preset's trajectory parametrisation (0 = the paper's per-step
    /// outputs, as the PyTorch peer computes; the small preset uses 6 control points).
    #[arg(long)]
    trajectory_basis: Option<usize>,
    /// Override the preset's dropout probability (the PyTorch peer trains with 0; the
    /// paper preset has 0.1).
    #[arg(long)]
    dropout: Option<f32>,
}

/// Random samples at the given shapes with realistic masks: some history steps
/// missing, neighbours with partial tracks.
fn random_samples(
    cfg: &ModelConfig,
    agents: usize,
    neighbors: usize,
    polylines: usize,
    seed: u64,
) -> Vec<AgentSample> {
    let mut rng = StdRng::seed_from_u64(seed);
    let f = &cfg.features;
    let (t, h, p, w) = (
        f.history_steps,
        f.future_steps,
        f.segments_per_polyline,
        f.segment_features(),
    );
    (0..agents)
        .map(|a| {
            let start = rng.random_range(0..t / 5);
            let history_mask: Vec<u8> = (0..t).map(|i| u8::from(i >= start)).collect();
            let mut noise = |n: usize, scale: f32| -> Vec<f32> {
                (0..n).map(|_| rng.random_range(-scale..scale)).collect()
            };
            let history = noise(t * 6, 10.0);
            let neighbors_data = noise(neighbors * t * 6, 30.0);
            let polyline_data = noise(polylines * p * w, 30.0);
            let points = noise(polylines * (p + 1) * 2, 30.0);
            let future = noise(h * 2, 30.0);
            let neighbor_mask: Vec<u8> = (0..neighbors * t)
                .map(|i| u8::from(i % t >= (i / t) % (t / 2)))
                .collect();
            AgentSample {
                meta: SampleMeta {
                    scenario_id: format!("bench-{a}"),
                    track_id: a.to_string(),
                    object_type: ObjectType::Vehicle,
                    category: ObjectCategory::Focal,
                    origin: [0.0, 0.0],
                    heading: 0.0,
                },
                history,
                history_mask,
                neighbors: neighbors_data,
                neighbor_mask,
                neighbor_types: (0..neighbors).map(|i| (i % 5) as u8).collect(),
                polylines: polyline_data,
                polyline_kinds: (0..polylines).map(|i| (i % 4) as u8).collect(),
                polyline_lane_types: vec![0; polylines],
                polyline_marks: (0..polylines).map(|i| (i % 16) as u8).collect(),
                polyline_intersections: (0..polylines).map(|i| (i % 2) as u8).collect(),
                polyline_points: points,
                future,
                future_mask: vec![1; h],
            }
        })
        .collect()
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Achieved GFLOP/s of candle's matmul in `dtype` (the linear layers' product) for
/// a square n = 1024 product on `device`, same run.
fn matmul_gflops(device: &Device, dtype: DType) -> Result<f64> {
    let n = 1024;
    let a = Tensor::randn(0f32, 1.0, (n, n), device)?.to_dtype(dtype)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), device)?.to_dtype(dtype)?;
    let _ = a.matmul(&b)?;
    let mut times = Vec::new();
    for _ in 0..10 {
        let start = Instant::now();
        let c = a.matmul(&b)?;
        c.device().synchronize()?;
        times.push(start.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n * n * n) as f64 / median(&mut times) / 1e9)
}

pub fn bench(args: BenchArgs) -> Result<()> {
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let device = device_from_name(&args.device)?;
    let mut cfg = ModelConfig::preset(&args.preset)
        .with_context(|| format!("unknown preset `{}`", args.preset))?;
    cfg.features.segments_per_polyline = args.segments;
    if let Some(basis) = args.trajectory_basis {
        cfg.trajectory_basis = basis;
    }
    if let Some(dropout) = args.dropout {
        if !(0.0..1.0).contains(&dropout) {
            bail!("--dropout {dropout}: the probability has to be in [0, 1)");
        }
        cfg.dropout = dropout;
    }
    match args.stage.as_str() {
        "model" => bench_model(&args, &cfg, &device, threads),
        "train" => bench_train(&args, &cfg, &device, threads),
        "data" => bench_data(&args, &cfg, threads),
        other => bail!("unknown stage `{other}` (model, data, train)"),
    }
}

/// `--stage data`: featurize + cache a split with 1 thread and with `threads`, each
/// into a fresh cache folder (scenes/s, cache bytes per scene, peak RSS while
/// caching), then the time to open the cached split and one full read of it (what an
/// epoch reads) with its peak RSS.
fn bench_data(args: &BenchArgs, cfg: &ModelConfig, threads: usize) -> Result<()> {
    use crate::memory::{format_bytes, peak_rss_bytes, reset_peak_rss};
    let data = args
        .data
        .as_ref()
        .context("--stage data needs --data DIR (a split folder)")?;
    let selection = TargetSelection::for_training(&cfg.features);
    let scratch = args.cache.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("prophnet-bench-cache-{}", std::process::id()))
    });
    if scratch.exists() {
        bail!(
            "{}: the benchmark's cache folder exists; remove it or pass another --cache",
            scratch.display()
        );
    }
    let mut thread_counts = vec![1];
    if threads > 1 {
        thread_counts.push(threads);
    }
    let mut runs = Vec::new();
    let result = (|| -> Result<()> {
        let mut last_cache = None;
        for &n in &thread_counts {
            let cache_root = scratch.join(format!("threads-{n}"));
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .stack_size(64 << 20)
                .build()?;
            reset_peak_rss();
            let (stats, bytes) = pool.install(|| -> Result<_> {
                let mut set = SplitDataset::open(
                    data,
                    cfg.features.clone(),
                    selection.clone(),
                    Some(&cache_root),
                )?;
                let mut skips = SkipLog::default();
                let stats = set.build_cache(&|_| {}, OnBadScene::Skip, &mut skips)?;
                if !skips.is_empty() {
                    eprintln!("{}: {}", data.display(), skips.summary());
                }
                let bytes = set.cache().map_or(0, |c| c.size_bytes());
                Ok((stats, bytes))
            })?;
            let peak = peak_rss_bytes();
            eprintln!(
                "featurize + cache, {n} thread(s): {} scenes in {:.1}s = {:.1} scenes/s, {:.1} KB per scene, peak RSS {}",
                stats.scenes,
                stats.seconds,
                stats.scenes as f64 / stats.seconds.max(1e-9),
                bytes as f64 / stats.scenes.max(1) as f64 / 1024.0,
                format_bytes(peak)
            );
            runs.push(serde_json::json!({"threads": n, "scenes": stats.scenes, "samples": stats.samples,
                "seconds": stats.seconds, "scenes_per_s": stats.scenes as f64 / stats.seconds.max(1e-9),
                "cache_bytes": bytes, "cache_bytes_per_scene": bytes as f64 / stats.scenes.max(1) as f64,
                "peak_rss_bytes": peak}));
            last_cache = Some(cache_root);
        }
        let cache_root = last_cache.expect("at least one run");
        let opening = Instant::now();
        let set = SplitDataset::open(
            data,
            cfg.features.clone(),
            selection.clone(),
            Some(&cache_root),
        )?;
        let open_seconds = opening.elapsed().as_secs_f64();
        let cached = set.cached_scenes();
        reset_peak_rss();
        let reading = Instant::now();
        let mut samples = 0usize;
        set.for_each_chunk::<anyhow::Error>(256, &mut |_, loaded| {
            samples += loaded.iter().map(Vec::len).sum::<usize>();
            Ok(())
        })?;
        let read_seconds = reading.elapsed().as_secs_f64();
        let read_peak = peak_rss_bytes();
        let value = serde_json::json!({"stage": "data", "split": data, "scenes": set.len(),
            "featurize_and_cache": runs, "open_cached_seconds": open_seconds, "cached_scenes": cached,
            "read_all_seconds": read_seconds, "read_samples": samples,
            "read_scenes_per_s": set.len() as f64 / read_seconds.max(1e-9), "read_peak_rss_bytes": read_peak,
            "threads": threads});
        if args.json {
            println!("{value}");
        } else {
            println!(
                "open the cached split: {:.2}s ({cached} of {} scenes cached); read every sample: {:.1}s = {:.0} scenes/s, peak RSS {}",
                open_seconds,
                set.len(),
                read_seconds,
                set.len() as f64 / read_seconds.max(1e-9),
                format_bytes(read_peak)
            );
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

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

/// Bytes of GPU memory in use now (all processes) and the card's total, for reports.
fn gpu_memory_json(device: &Device) -> serde_json::Value {
    match gpu_memory(device) {
        Some((used, total)) => serde_json::json!({"used_bytes": used, "total_bytes": total}),
        None => serde_json::Value::Null,
    }
}

const STAGES: [&str; 5] = [
    "encoders",
    "proposals",
    "anchors_acsr_attention",
    "aip_heads",
    "nms_decode",
];

fn bench_model(args: &BenchArgs, cfg: &ModelConfig, device: &Device, threads: usize) -> Result<()> {
    let dtype = dtype_from_name(&args.dtype)?;
    // The network is built on the CPU in f32 (its seeded initialisation is the same
    // everywhere) and copied to the device and precision benchmarked.
    let varmap = VarMap::new();
    let cpu_model = ProphNet::new_trainable(cfg, &varmap, &Device::Cpu)?;
    let samples = random_samples(cfg, args.agents, args.neighbors, args.polylines, 7);
    let cpu_batch = Batch::collate(&samples, &cfg.features, &Device::Cpu)?;
    let on_cpu_in_f32 = device.is_cpu() && dtype == DType::F32;
    let (model, batch) = if on_cpu_in_f32 {
        (cpu_model.clone(), cpu_batch.clone())
    } else {
        (
            convert_model(&cpu_model, &varmap, dtype, device)?,
            cpu_batch.to_device(device)?.to_dtype(dtype)?,
        )
    };
    let fused = time_model(&model, &batch, args.runs)?;
    let gpu_memory_after = gpu_memory_json(device);
    // The baseline of the same run: on the CPU in f32, candle's composed ops (the
    // fast kernels' reference); anywhere else, the same network on the CPU in f32
    // with the fast kernels (the device check's max |Δ|).
    let reference_kind = if on_cpu_in_f32 {
        "reference path (candle's composed ops)"
    } else {
        "cpu f32 (fast kernels)"
    };
    let mut output_scale = None;
    let reference = if args.no_reference {
        None
    } else if on_cpu_in_f32 {
        let difference = reference_difference(&model, &batch)?;
        let timing = with_reference_path(|| time_model(&model, &batch, args.runs))?;
        Some((timing, difference))
    } else {
        let (difference, scale) = output_difference(
            &model.forward_t(&batch, false)?,
            &cpu_model.forward_t(&cpu_batch, false)?,
        )?;
        output_scale = Some(scale);
        let timing = time_model(&cpu_model, &cpu_batch, args.runs)?;
        Some((timing, difference))
    };
    // Cumulative kernel sets, each timed in this run: the reference, then one fast
    // kernel family added at a time. The third row still computes the network op
    // for op as written; the fourth adds the exact algebraic fold of the encoders'
    // input projection and pre-norm; the fifth the training kernels (dense layers as
    // one op on the tiled GEMM, which also run in evaluation).
    let ablation: Vec<(&str, Timing)> = if args.ablation {
        let steps = [
            ("reference (candle ops)", Kernels::NONE),
            (
                "+ fused attention core",
                Kernels {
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
        steps
            .into_iter()
            .map(|(name, kernels)| {
                with_kernels(kernels, || time_model(&model, &batch, args.runs)).map(|t| (name, t))
            })
            .collect::<Result<_>>()?
    } else {
        Vec::new()
    };
    let flops = flops_per_agent(
        cfg,
        Shapes {
            neighbors: args.neighbors,
            polylines: args.polylines,
        },
    ) as f64;
    let executed = executed_macs_per_agent(
        cfg,
        Shapes {
            neighbors: args.neighbors,
            polylines: args.polylines,
        },
    )
    .map(|macs| 2.0 * macs as f64);
    let achieved = flops * args.agents as f64 / (fused.median_ms / 1e3) / 1e9;
    let executed_rate = executed.map(|e| e * args.agents as f64 / (fused.median_ms / 1e3) / 1e9);
    let matmul_rate = matmul_gflops(device, dtype)?;
    let params = parameter_count(&varmap);
    let mut value = serde_json::json!({
        "median_ms": fused.median_ms, "min_ms": fused.min_ms, "gflops_per_agent": flops / 1e9, "params": params, "threads": threads,
        "device": device_name(device), "device_description": device_description(device), "dtype": args.dtype,
        "gpu_memory_after_timing": gpu_memory_after, "agents": args.agents, "neighbors": args.neighbors, "polylines": args.polylines, "segments": args.segments,
        "preset": args.preset, "flop_convention": "multiply-add = 2 FLOPs", "runs": fused.runs,
        "stages_ms": fused.stages_ms,
        "executed_gflops_per_agent": executed.map(|e| e / 1e9),
        "achieved_gflops_per_s": achieved, "achieved_executed_gflops_per_s": executed_rate,
        "matmul_gflops_per_s": matmul_rate,
        "fraction_of_matmul_rate": executed_rate.unwrap_or(achieved) / matmul_rate,
    });
    if let Some((timing, difference)) = &reference {
        value["reference"] = serde_json::json!({
            "kind": reference_kind, "median_ms": timing.median_ms, "min_ms": timing.min_ms, "stages_ms": timing.stages_ms,
            "speedup": timing.median_ms / fused.median_ms, "max_abs_output_difference": difference,
            "output_scale": output_scale,
        });
    }
    if !ablation.is_empty() {
        value["ablation"] = ablation
            .iter()
            .map(|(name, t)| serde_json::json!({"kernels": name, "median_ms": t.median_ms, "min_ms": t.min_ms, "stages_ms": t.stages_ms}))
            .collect();
    }
    if args.json {
        println!("{value}");
        return Ok(());
    }
    println!(
        "ProphNet ({}) forward, {} agents × (B={}, L={}×{}), {} {} ({threads} CPU threads), {} runs",
        args.preset,
        args.agents,
        args.neighbors,
        args.polylines,
        args.segments,
        device_description(device),
        args.dtype,
        fused.runs
    );
    let ms = |v: &serde_json::Value, key: &str| v[key].as_f64().unwrap_or(0.0);
    match &reference {
        Some((timing, difference)) => {
            if on_cpu_in_f32 {
                println!("  stage                      fast ms  reference ms  speed-up");
            } else {
                println!(
                    "  stage                  {:>8} ms  cpu f32 ms  speed-up",
                    device_name(device)
                );
            }
            for key in STAGES {
                let (f, r) = (ms(&fused.stages_ms, key), ms(&timing.stages_ms, key));
                println!("  {key:<24} {f:>9.2}  {r:>12.2}  {:>7.2}×", r / f.max(1e-9));
            }
            println!(
                "  total                    {:>9.2}  {:>12.2}  {:>7.2}×   (min {:.2} / {:.2})",
                fused.median_ms,
                timing.median_ms,
                timing.median_ms / fused.median_ms,
                fused.min_ms,
                timing.min_ms
            );
            println!("  outputs vs the {reference_kind}: max |Δ| = {difference:.2e}");
        }
        None => {
            println!("  stage                     median ms");
            for key in STAGES {
                println!("  {key:<24}  {:>9.2}", ms(&fused.stages_ms, key));
            }
            println!(
                "  total                     {:>9.2}  (min {:.2})",
                fused.median_ms, fused.min_ms
            );
        }
    }
    if !ablation.is_empty() {
        println!("  kernels (cumulative, same run)       encoders  proposals  attention  heads+NMS   total ms");
        for (name, t) in &ablation {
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
    println!(
        "  {:.3} GFLOPs/agent (multiply-add = 2, analytic count of the network), {params} parameters",
        flops / 1e9
    );
    println!("  network FLOPs / median time: {achieved:.1} GFLOP/s");
    if let (Some(executed), Some(rate)) = (executed, executed_rate) {
        println!(
            "  executed by the fast path: {:.3} GFLOPs/agent (folded encoders, t0-only relations, target-only last AcSR layer) = {rate:.1} GFLOP/s",
            executed / 1e9
        );
    }
    println!(
        "  1024³ {} matmul (candle) in this run: {matmul_rate:.1} GFLOP/s; executed rate = {:.0} % of it",
        args.dtype,
        100.0 * executed_rate.unwrap_or(achieved) / matmul_rate
    );
    if let Some((used, total)) = gpu_memory(device) {
        println!(
            "  GPU memory in use after timing (all processes): {:.2} GiB of {:.1} GiB",
            used as f64 / (1u64 << 30) as f64,
            total as f64 / (1u64 << 30) as f64
        );
    }
    Ok(())
}

fn bench_train(args: &BenchArgs, cfg: &ModelConfig, device: &Device, threads: usize) -> Result<()> {
    if args.dtype != "f32" {
        bail!(
            "--stage train runs in f32 (mixed-precision training is not implemented); drop --dtype"
        );
    }
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(cfg, &varmap, device)?;
    let mut optimizer = prophnet_train::optimizer::Adam::new(&varmap, 0.9, 0.999, 1e-8)?;
    let samples = random_samples(cfg, args.batch_size, args.neighbors, args.polylines, 11);
    let batch = Batch::collate(&samples, &cfg.features, device)?;
    // Median step and median stage times (ms): forward + loss, backward, Adam.
    let mut step_ms = || -> Result<(f64, [f64; 3])> {
        prophnet_train::train_step(&model, &mut optimizer, &batch, 1e-4, 5.0)?;
        let mut times = Vec::new();
        let mut stages: [Vec<f64>; 3] = Default::default();
        for _ in 0..args.runs.clamp(1, 10) {
            let start = Instant::now();
            let stats = prophnet_train::train_step(&model, &mut optimizer, &batch, 1e-4, 5.0)?;
            // The update's kernels are queued, not done, on a GPU.
            device.synchronize()?;
            times.push(start.elapsed().as_secs_f64());
            stages[0].push(stats.times.forward);
            stages[1].push(stats.times.backward);
            stages[2].push(stats.times.optimizer);
        }
        let stages_ms = stages.map(|mut values| median(&mut values) * 1e3);
        Ok((median(&mut times) * 1e3, stages_ms))
    };
    let (fast, [forward_ms, backward_ms, optimizer_ms]) = step_ms()?;
    // Training runs the composed ops either way (the fast kernels are for
    // inference); timed twice as a check that nothing changed there.
    let reference = if args.no_reference || !device.is_cpu() {
        None
    } else {
        Some(with_reference_path(&mut step_ms)?.0)
    };
    let per_s = |ms: f64| args.batch_size as f64 / (ms / 1e3);
    let value = serde_json::json!({"stage": "train", "batch_size": args.batch_size, "median_step_ms": fast, "samples_per_s": per_s(fast),
        "forward_ms": forward_ms, "backward_ms": backward_ms, "optimizer_ms": optimizer_ms, "peak_rss_bytes": crate::memory::peak_rss_bytes(),
        "reference_median_step_ms": reference, "reference_samples_per_s": reference.map(per_s),
        "threads": threads, "device": device_name(device), "device_description": device_description(device),
        "gpu_memory_after_timing": gpu_memory_json(device), "preset": args.preset, "neighbors": args.neighbors, "polylines": args.polylines});
    if args.json {
        println!("{value}")
    } else {
        println!(
            "training step ({}, batch {}, B={}, L={}): {fast:.1} ms median = {:.1} samples/s on {threads} threads",
            args.preset,
            args.batch_size,
            args.neighbors,
            args.polylines,
            per_s(fast)
        );
        println!(
            "  stages (medians): forward + loss {forward_ms:.1} ms, backward {backward_ms:.1} ms, Adam {optimizer_ms:.1} ms; peak resident memory {}",
            crate::memory::format_bytes(crate::memory::peak_rss_bytes())
        );
        if let Some(reference) = reference {
            println!(
                "  reference path: {reference:.1} ms = {:.1} samples/s (ratio {:.2})",
                per_s(reference),
                reference / fast
            );
        }
    }
    Ok(())
}
