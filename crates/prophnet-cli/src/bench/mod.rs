//! `bench`: model latency at the SPEC shapes with a per-stage breakdown and the
//! machine's matmul rate measured in the same run ([`model`]); featurization and
//! cache throughput ([`data`]); training-step throughput ([`train`]).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use clap::Args;
use prophnet_data::features::{AgentSample, SampleMeta};
use prophnet_data::{ObjectCategory, ObjectType};
use prophnet_model::cpu::on_compute_pool;
use prophnet_model::device::{device_from_name, gpu_memory};
use prophnet_model::ModelConfig;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

mod data;
mod model;
mod train;

#[derive(Args)]
pub struct BenchArgs {
    /// model | data | train
    #[arg(long, default_value = "model")]
    pub(crate) stage: String,
    #[arg(long, default_value_t = 64)]
    pub(crate) agents: usize,
    #[arg(long, default_value_t = 32)]
    pub(crate) neighbors: usize,
    #[arg(long, default_value_t = 128)]
    pub(crate) polylines: usize,
    #[arg(long, default_value_t = 10)]
    pub(crate) segments: usize,
    #[arg(long, default_value_t = 20)]
    pub(crate) runs: usize,
    /// CPU threads (default: all cores).
    #[arg(long)]
    pub(crate) threads: Option<usize>,
    /// cpu | cuda | cuda:N | auto. On a GPU, `--stage model` also runs the same
    /// network on the CPU (f32) in the same run and reports the largest output
    /// difference.
    #[arg(long, default_value = "cpu")]
    pub(crate) device: String,
    /// Precision of `--stage model`: f32, bf16 or f16 (weights and inputs converted
    /// from the f32 model; NMS and decoding in f32).
    #[arg(long, default_value = "f32")]
    pub(crate) dtype: String,
    #[arg(long, default_value = "paper")]
    pub(crate) preset: String,
    /// A split folder for --stage data.
    #[arg(long)]
    pub(crate) data: Option<PathBuf>,
    /// Scratch cache folder for --stage data (must not exist; removed afterwards;
    /// default: under the system's temp folder).
    #[arg(long)]
    pub(crate) cache: Option<PathBuf>,
    /// Batch size for --stage train.
    #[arg(long, default_value_t = 32)]
    pub(crate) batch_size: usize,
    #[arg(long)]
    pub(crate) json: bool,
    /// Skip timing the reference path (candle's composed ops, no fast kernels) in
    /// the same run.
    #[arg(long)]
    pub(crate) no_reference: bool,
    /// Also time each fast-kernel family added one at a time (same run).
    #[arg(long)]
    pub(crate) ablation: bool,
    /// Override the preset's trajectory parametrisation (0 = the paper's per-step
    /// outputs, as the PyTorch peer computes; the small preset uses 6 control points).
    #[arg(long)]
    pub(crate) trajectory_basis: Option<usize>,
    /// Override the preset's dropout probability (the PyTorch peer trains with 0; the
    /// paper preset has 0.1).
    #[arg(long)]
    pub(crate) dropout: Option<f32>,
}

/// Random samples at the given shapes with realistic masks: some history steps
/// missing, neighbours with partial tracks.
pub(crate) fn random_samples(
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

pub(crate) fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Achieved GFLOP/s of candle's matmul in `dtype` (the linear layers' product) for
/// a square n = 1024 product on `device`, same run.
pub(crate) fn matmul_gflops(device: &Device, dtype: DType) -> Result<f64> {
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
    // What mimalloc read at process start, and candle's element-wise thread count.
    let purge_delay = std::env::var("MIMALLOC_PURGE_DELAY")
        .map_or_else(|_| "1000 ms (its default)".into(), |ms| format!("{ms} ms"));
    eprintln!(
        "allocator: mimalloc, purge delay {purge_delay}; candle's element-wise ops on {} thread(s) (CANDLE_NUM_THREADS)",
        std::env::var("CANDLE_NUM_THREADS").unwrap_or_else(|_| "all".into())
    );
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
    // The model and training stages run whole on the pool's first thread, as every
    // forward and step does (`on_compute_pool`): the weights, the batch and the
    // optimizer state are then allocated by the thread that later frees them. Built
    // on this thread instead, what a step replaced stayed in this thread's allocator
    // heap, which an idle thread never hands back (small-32 peak memory +9 MB with
    // immediate purging, `MIMALLOC_PURGE_DELAY=0`).
    match args.stage.as_str() {
        "model" => on_compute_pool(&device, || {
            model::bench_model(&args, &cfg, &device, threads)
        }),
        "train" => on_compute_pool(&device, || {
            train::bench_train(&args, &cfg, &device, threads)
        }),
        "data" => data::bench_data(&args, &cfg, threads),
        other => bail!("unknown stage `{other}` (model, data, train)"),
    }
}

/// Bytes of GPU memory in use now (all processes) and the card's total, for reports.
pub(crate) fn gpu_memory_json(device: &Device) -> serde_json::Value {
    match gpu_memory(device) {
        Some((used, total)) => serde_json::json!({"used_bytes": used, "total_bytes": total}),
        None => serde_json::Value::Null,
    }
}
