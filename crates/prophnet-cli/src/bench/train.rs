//! `bench --stage train`: one training step's throughput and its stages.

use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::Device;
use candle_nn::VarMap;
use prophnet_data::Batch;
use prophnet_model::cpu::with_reference_path;
use prophnet_model::device::{device_description, device_name};
use prophnet_model::{ModelConfig, ProphNet};

use super::{gpu_memory_json, median, random_samples, BenchArgs};

pub(super) fn bench_train(
    args: &BenchArgs,
    cfg: &ModelConfig,
    device: &Device,
    threads: usize,
) -> Result<()> {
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
