//! `bench --stage data`: featurization and cache throughput, and reading a cached split.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use prophnet_data::dataset::SplitDataset;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::TargetSelection;
use prophnet_model::ModelConfig;

use super::BenchArgs;

/// `--stage data`: featurize + cache a split with 1 thread and with `threads`, each
/// into a fresh cache folder (scenes/s, cache bytes per scene, peak RSS while
/// caching), then the time to open the cached split and one full read of it (what an
/// epoch reads) with its peak RSS.
pub(super) fn bench_data(args: &BenchArgs, cfg: &ModelConfig, threads: usize) -> Result<()> {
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
