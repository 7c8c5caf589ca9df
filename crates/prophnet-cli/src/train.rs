//! `train`: ProphNet training on a dataset root with train/ and val/ splits (AV2
//! scenes or AV1 sequences, detected or given by `--dataset`).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::{detect_dataset, Dataset, TargetSelection};
use prophnet_model::checkpoint::load_config;
use prophnet_model::device::device_from_name;
use prophnet_model::ModelConfig;
use prophnet_train::{train as run_training, TrainConfig, TrainData};

use crate::scene::progress_bar;

#[derive(Args)]
pub struct TrainArgs {
    /// Dataset root holding train/ and val/ split folders (AV2 scenes or AV1 CSVs).
    #[arg(long)]
    data: PathBuf,
    /// av2 | av1 (default: detected from the files under DATA/train).
    #[arg(long)]
    dataset: Option<String>,
    /// Run folder.
    #[arg(long)]
    out: PathBuf,
    /// Model preset: paper | small | tiny (for AV1 data the same widths with AV1's
    /// T = 20, H = 30 and no map; `av1-small` names it directly).
    #[arg(long, default_value = "small")]
    preset: String,
    /// Model config JSON (overrides --preset).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training config JSON (its fields override the defaults; flags override it).
    #[arg(long)]
    train_config: Option<PathBuf>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    /// Stop after this many seconds of training (checkpoint kept; resumable).
    #[arg(long)]
    max_seconds: Option<f64>,
    #[arg(long)]
    max_steps: Option<usize>,
    /// cpu | cuda | auto
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Continue the run in --out where it stopped.
    #[arg(long)]
    resume: bool,
    /// Sample cache folder (default: DATA/.prophnet-cache).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Validate on at most this many val scenes.
    #[arg(long)]
    val_scenes: Option<usize>,
    #[arg(long)]
    seed: Option<u64>,
    /// Start a new run from the weights of this model folder (fine-tuning).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Learning-rate schedule: step (the paper's) or cosine.
    #[arg(long)]
    schedule: Option<String>,
    /// Fail on the first bad scene (default: skip it with a warning, list it in
    /// RUN/skipped_scenes.jsonl).
    #[arg(long)]
    strict: bool,
}

pub fn train(args: TrainArgs) -> Result<()> {
    let train_dir = args.data.join("train");
    let val_dir = args.data.join("val");
    if !train_dir.is_dir() {
        bail!("{}: no train/ split folder", args.data.display());
    }
    let dataset = match args.dataset.as_deref() {
        Some(name) => {
            Dataset::parse(name).with_context(|| format!("unknown dataset `{name}` (av2, av1)"))?
        }
        None => detect_dataset(&train_dir)
            .with_context(|| format!("cannot read scenes from {}", train_dir.display()))?,
    };
    let model_config = if args.resume && args.out.join("config.json").is_file() {
        load_config(&args.out)?
    } else if let Some(path) = &args.config {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        prophnet_model::checkpoint::config_from_json(&text, path)?
    } else {
        ModelConfig::preset_for(&args.preset, dataset).with_context(|| {
            format!(
                "unknown preset `{}` (paper, small, tiny, av1-small)",
                args.preset
            )
        })?
    };
    if model_config.features.dataset != dataset {
        bail!(
            "the model config is for {} but {} holds {} data",
            model_config.features.dataset.name().to_uppercase(),
            train_dir.display(),
            dataset.name().to_uppercase()
        );
    }
    println!(
        "dataset: {} (T = {}, H = {}, {})",
        dataset.name().to_uppercase(),
        model_config.features.history_steps,
        model_config.features.future_steps,
        if model_config.features.map_free() {
            "map-free".to_string()
        } else {
            format!("{} polylines", model_config.features.max_polylines)
        }
    );
    let mut train_config = match &args.train_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: invalid training config", path.display()))?
        }
        None if args.resume && args.out.join("train_config.json").is_file() => {
            let path = args.out.join("train_config.json");
            serde_json::from_str(&std::fs::read_to_string(&path)?)
                .with_context(|| format!("{}: invalid training config", path.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(v) = args.epochs {
        train_config.epochs = v;
    }
    if let Some(v) = args.batch_size {
        train_config.batch_size = v;
    }
    if let Some(v) = args.lr {
        train_config.lr = v;
    }
    match args.schedule.as_deref() {
        None => {}
        Some("step") => {
            train_config.schedule = prophnet_train::LrSchedule::Step {
                drop_epoch: train_config.epochs * 5 / 6,
                factor: 0.1,
            }
        }
        Some("cosine") => {
            train_config.schedule = prophnet_train::LrSchedule::Cosine {
                min_lr: train_config.lr * 0.01,
            }
        }
        Some(other) => bail!("unknown schedule `{other}` (step, cosine)"),
    }
    if let Some(v) = args.seed {
        train_config.seed = v;
    }
    if let Some(dir) = &args.init_from {
        train_config.init_from = Some(crate::models::resolve_checkpoint(dir)?);
    }
    train_config.max_seconds = args.max_seconds.or(train_config.max_seconds);
    train_config.max_steps = args.max_steps.or(train_config.max_steps);
    let cache = args
        .cache
        .clone()
        .unwrap_or_else(|| args.data.join(".prophnet-cache"));
    let device = device_from_name(&args.device)?;
    let selection = TargetSelection::for_training(&model_config.features);
    let mut train_set = SplitDataset::open(
        &train_dir,
        model_config.features.clone(),
        selection,
        Some(&cache),
    )
    .with_context(|| format!("cannot index {}", train_dir.display()))?;
    // Featurize what the cache lacks into its shards (resumes an interrupted build);
    // epochs then read the shards.
    let bar = progress_bar(train_set.len(), "featurize train");
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let stats = train_set.build_cache(&|done| bar.set_position(done as u64), on_bad, &mut skips)?;
    bar.finish_and_clear();
    println!(
        "train: {} scenes, {} samples ({} with a future; {} scenes from the cache) in {:.1}s",
        stats.scenes, stats.samples, stats.samples_with_future, stats.cache_hits, stats.seconds
    );
    let val = if val_dir.is_dir() {
        let mut val_set = SplitDataset::open(
            &val_dir,
            model_config.features.clone(),
            TargetSelection::Focal,
            Some(&cache),
        )
        .with_context(|| format!("cannot index {}", val_dir.display()))?;
        if let Some(limit) = args.val_scenes {
            val_set.truncate(limit);
        }
        let bar = progress_bar(val_set.len(), "featurize val");
        let stats =
            val_set.build_cache(&|done| bar.set_position(done as u64), on_bad, &mut skips)?;
        bar.finish_and_clear();
        println!(
            "val: {} scenes, {} focal samples in {:.1}s",
            stats.scenes, stats.samples, stats.seconds
        );
        Some(Arc::new(val_set))
    } else {
        println!(
            "val: no val/ split under {}; validation skipped",
            args.data.display()
        );
        None
    };
    if !skips.is_empty() {
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("cannot create {}", args.out.display()))?;
        let list = args.out.join("skipped_scenes.jsonl");
        skips
            .write(&list)
            .with_context(|| format!("cannot write {}", list.display()))?;
        println!(
            "data: {}; the list is in {}",
            skips.summary(),
            list.display()
        );
    }
    let caching_peak = crate::memory::peak_rss_bytes();
    crate::memory::reset_peak_rss();
    let data = TrainData {
        train: Arc::new(train_set),
        val,
        train_samples: Some(stats.samples_with_future),
    };
    let summary = run_training(
        &data,
        &model_config,
        &train_config,
        &args.out,
        args.resume,
        &device,
        true,
    )?;
    let training_peak = crate::memory::peak_rss_bytes();
    println!(
        "stopped ({}) at epoch {}, step {}: {:.1} samples/s, {:.0}s of training in total, {} parameters",
        summary.stop_reason, summary.state.epoch, summary.state.global_step, summary.samples_per_second, summary.state.elapsed_seconds, summary.parameters
    );
    println!(
        "peak resident memory: {} while indexing and caching, {} while training",
        crate::memory::format_bytes(caching_peak),
        crate::memory::format_bytes(training_peak)
    );
    if let Some(m) = summary.final_val.as_ref().and_then(|m| m.by_k.get(&6)) {
        println!(
            "val: minADE_6 {:.3} minFDE_6 {:.3} MR_6 {:.3} brier-minFDE_6 {:.3}",
            m.min_ade, m.min_fde, m.miss_rate, m.brier_min_fde
        );
    }
    let value = serde_json::json!({
        "stop_reason": summary.stop_reason, "epoch": summary.state.epoch, "global_step": summary.state.global_step,
        "samples_per_second": summary.samples_per_second, "training_seconds": summary.state.elapsed_seconds,
        "parameters": summary.parameters, "best_brier_minFDE_6": summary.state.best_brier_min_fde_6,
        "peak_rss_bytes_caching": caching_peak, "peak_rss_bytes_training": training_peak,
    });
    crate::write_text_atomic(
        &args.out.join("summary.json"),
        &serde_json::to_string_pretty(&value)?,
    )?;
    println!("run folder: {}", args.out.display());
    Ok(())
}
