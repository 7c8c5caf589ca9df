//! `bench`: model latency at the SPEC shapes with a per-stage breakdown and the
//! machine's matmul rate measured in the same run; featurization and training
//! throughput.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use clap::Args;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::features::{AgentSample, SampleMeta};
use prophnet_data::{Batch, ObjectCategory, ObjectType, TargetSelection};
use prophnet_model::device::{device_from_name, device_name};
use prophnet_model::flops::{flops_per_agent, parameter_count, Shapes};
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
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value = "paper")]
    preset: String,
    /// Scenes for --stage data.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Batch size for --stage train.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    #[arg(long)]
    json: bool,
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

/// Achieved GFLOP/s of a square f32 matmul on `device` (n = 512), same run.
fn matmul_gflops(device: &Device) -> Result<f64> {
    let n = 512;
    let a = Tensor::randn(0f32, 1.0, (n, n), device)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), device)?;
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
    match args.stage.as_str() {
        "model" => bench_model(&args, &cfg, &device, threads),
        "train" => bench_train(&args, &cfg, &device, threads),
        "data" => {
            let data = args
                .data
                .as_ref()
                .context("--stage data needs --data DIR")?;
            let set = SplitDataset::open(data, cfg.features.clone(), TargetSelection::Focal, None)?;
            let (samples, stats) = set.load_all(&|_| {})?;
            let value = serde_json::json!({"stage": "data", "scenes": stats.scenes, "samples": samples.len(), "seconds": stats.seconds,
                "scenes_per_s": stats.scenes as f64 / stats.seconds, "scenes_per_s_per_core": stats.scenes as f64 / stats.seconds / threads as f64, "threads": threads});
            if args.json {
                println!("{value}")
            } else {
                println!("featurization: {} scenes in {:.2}s = {:.1} scenes/s on {threads} threads ({:.1} per core)", stats.scenes, stats.seconds, value["scenes_per_s"].as_f64().unwrap_or(0.0), value["scenes_per_s_per_core"].as_f64().unwrap_or(0.0));
            }
            Ok(())
        }
        other => bail!("unknown stage `{other}` (model, data, train)"),
    }
}

fn bench_model(args: &BenchArgs, cfg: &ModelConfig, device: &Device, threads: usize) -> Result<()> {
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(cfg, &varmap, device)?;
    let samples = random_samples(cfg, args.agents, args.neighbors, args.polylines, 7);
    let batch = Batch::collate(&samples, &cfg.features, device)?;
    for _ in 0..3 {
        model.predict_timed(&batch)?;
    }
    let mut runs: Vec<StageTimes> = Vec::with_capacity(args.runs);
    for _ in 0..args.runs.max(1) {
        runs.push(model.predict_timed(&batch)?.1);
    }
    let stage = |f: fn(&StageTimes) -> f64| -> f64 {
        median(&mut runs.iter().map(f).collect::<Vec<_>>()) * 1e3
    };
    let median_ms = stage(|s| s.total);
    let min_ms = runs.iter().map(|s| s.total).fold(f64::INFINITY, f64::min) * 1e3;
    let flops = flops_per_agent(
        cfg,
        Shapes {
            neighbors: args.neighbors,
            polylines: args.polylines,
        },
    ) as f64;
    let achieved = flops * args.agents as f64 / (median_ms / 1e3) / 1e9;
    let peak = matmul_gflops(device)?;
    let params = parameter_count(&varmap);
    let value = serde_json::json!({
        "median_ms": median_ms, "min_ms": min_ms, "gflops_per_agent": flops / 1e9, "params": params, "threads": threads,
        "device": device_name(device), "agents": args.agents, "neighbors": args.neighbors, "polylines": args.polylines, "segments": args.segments,
        "preset": args.preset, "flop_convention": "multiply-add = 2 FLOPs",
        "stages_ms": {"encoders": stage(|s| s.encoders), "proposals": stage(|s| s.proposals), "anchors_acsr_attention": stage(|s| s.anchors), "aip_heads": stage(|s| s.heads), "nms_decode": stage(|s| s.decode)},
        "achieved_gflops_per_s": achieved, "matmul_gflops_per_s": peak, "fraction_of_matmul_rate": achieved / peak,
    });
    if args.json {
        println!("{value}");
    } else {
        println!(
            "ProphNet ({}) forward, {} agents × (B={}, L={}×{}), {} on {threads} threads, {} runs",
            args.preset,
            args.agents,
            args.neighbors,
            args.polylines,
            args.segments,
            device_name(device),
            runs.len()
        );
        println!("  stage                     median ms");
        for key in [
            "encoders",
            "proposals",
            "anchors_acsr_attention",
            "aip_heads",
            "nms_decode",
        ] {
            println!(
                "  {key:<24}  {:>9.2}",
                value["stages_ms"][key].as_f64().unwrap_or(0.0)
            );
        }
        println!("  total                     {median_ms:>9.2}  (min {min_ms:.2})");
        println!(
            "  {:.3} GFLOPs/agent (multiply-add = 2), {params} parameters",
            flops / 1e9
        );
        println!("  achieved {achieved:.1} GFLOP/s vs {peak:.1} GFLOP/s for a 512³ matmul in this run ({:.0} %)", 100.0 * achieved / peak);
    }
    Ok(())
}

fn bench_train(args: &BenchArgs, cfg: &ModelConfig, device: &Device, threads: usize) -> Result<()> {
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(cfg, &varmap, device)?;
    let mut optimizer = prophnet_train::optimizer::Adam::new(&varmap, 0.9, 0.999, 1e-8)?;
    let samples = random_samples(cfg, args.batch_size, args.neighbors, args.polylines, 11);
    let batch = Batch::collate(&samples, &cfg.features, device)?;
    prophnet_train::train_step(&model, &mut optimizer, &batch, 1e-4, 5.0)?;
    let mut times = Vec::new();
    for _ in 0..args.runs.clamp(1, 10) {
        let start = Instant::now();
        prophnet_train::train_step(&model, &mut optimizer, &batch, 1e-4, 5.0)?;
        times.push(start.elapsed().as_secs_f64());
    }
    let step = median(&mut times);
    let value = serde_json::json!({"stage": "train", "batch_size": args.batch_size, "median_step_ms": step * 1e3, "samples_per_s": args.batch_size as f64 / step, "threads": threads, "device": device_name(device), "preset": args.preset});
    if args.json {
        println!("{value}")
    } else {
        println!(
            "training step ({}, batch {}): {:.1} ms median = {:.1} samples/s on {threads} threads",
            args.preset,
            args.batch_size,
            step * 1e3,
            args.batch_size as f64 / step
        );
    }
    Ok(())
}
