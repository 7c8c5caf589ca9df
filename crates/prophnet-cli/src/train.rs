//! `train`: ProphNet training on a dataset root with train/ and val/ splits (AV2
//! scenes or AV1 sequences, detected or given by `--dataset`); `--gpus N` trains
//! data-parallel on N GPUs, one process per GPU (docs/design.md, "Several GPUs").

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
use prophnet_train::parallel::Collective;
use prophnet_train::run::train_replica;
use prophnet_train::{TrainConfig, TrainData};

use crate::progress::progress_bar;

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
    /// cpu | cuda | cuda:N | auto
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Data-parallel training on GPUs 0..N (cuda builds): one process per GPU, the
    /// gradients summed over NCCL; --batch-size is per GPU (global batch N ×). With
    /// 1 the same NCCL path runs in this process.
    #[arg(long, conflicts_with = "device")]
    gpus: Option<usize>,
    /// Continue the run in --out where it stopped.
    #[arg(long)]
    resume: bool,
    /// With --gpus N: seconds a rank may keep running after another one exited
    /// before every rank is stopped (a rank stuck in a collective nobody joins).
    #[arg(long, default_value_t = 60.0)]
    rank_exit_timeout: f64,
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
    /// AV2 training with real AV1 motion mixed in: AV1 sequence CSVs in the train
    /// split (e.g. a sub-folder of them beside the scene folders) are placed on AV2's
    /// timeline (2 s history, 3 s future, the rest masked; no map). The model stays
    /// an AV2 model; validation reads AV2 scenes only.
    #[arg(long)]
    av1_in_av2_timeline: bool,
}

/// Where this process stands in a `--gpus` run: the environment the launcher gives
/// each of its per-GPU processes.
const RANK_VAR: &str = "PROPHNET_RANK";
const WORLD_VAR: &str = "PROPHNET_WORLD_SIZE";
const NCCL_ID_VAR: &str = "PROPHNET_NCCL_ID_FILE";

/// A per-GPU process's rank, world size and NCCL id file (set by the launcher).
fn replica_from_env() -> Result<Option<(usize, usize, PathBuf)>> {
    let Ok(rank) = std::env::var(RANK_VAR) else {
        return Ok(None);
    };
    let parse = |name: &str, value: &str| -> Result<usize> {
        value
            .parse()
            .with_context(|| format!("{name}={value}: not a number"))
    };
    let rank = parse(RANK_VAR, &rank)?;
    let world = parse(WORLD_VAR, &std::env::var(WORLD_VAR).unwrap_or_default())?;
    let id_file = std::env::var_os(NCCL_ID_VAR)
        .map(PathBuf::from)
        .with_context(|| format!("{RANK_VAR} is set but {NCCL_ID_VAR} is not"))?;
    Ok(Some((rank, world, id_file)))
}

pub fn train(args: TrainArgs) -> Result<()> {
    let replica = replica_from_env()?;
    if let (Some(gpus), None) = (args.gpus, &replica) {
        if gpus == 0 {
            bail!("--gpus 0: give the number of GPUs to train on (or --device cpu)");
        }
        if !prophnet_model::device::cuda_built() {
            bail!("--gpus needs a CUDA build: this binary was built without the `cuda` feature (docs/gpu.md)");
        }
    }
    let leader = replica.as_ref().is_none_or(|(rank, _, _)| *rank == 0);
    // Per-GPU processes start after the launcher has featurized and cached the data;
    // they re-open it quietly (cache hits) and rank 0 reports the training.
    let output = Output {
        quiet: replica.is_some(),
    };
    let train_dir = args.data.join("train");
    if !train_dir.is_dir() {
        bail!("{}: no train/ split folder", args.data.display());
    }
    let train_config = train_config(&args)?;
    let dataset = match args.dataset.as_deref() {
        Some(name) => {
            Dataset::parse(name).with_context(|| format!("unknown dataset `{name}` (av2, av1)"))?
        }
        // AV1 sequences on AV2's timeline train an AV2 model, whichever file comes first.
        None if train_config.av1_in_av2_timeline => Dataset::Av2,
        None => detect_dataset(&train_dir)
            .with_context(|| format!("cannot read scenes from {}", train_dir.display()))?,
    };
    if train_config.av1_in_av2_timeline && dataset != Dataset::Av2 {
        bail!(
            "--av1-in-av2-timeline trains an AV2 model, but the dataset is {}",
            dataset.name().to_uppercase()
        );
    }
    let model_config = model_config(&args, dataset)?;
    if model_config.features.dataset != dataset {
        bail!(
            "the model config is for {} but {} holds {} data",
            model_config.features.dataset.name().to_uppercase(),
            train_dir.display(),
            dataset.name().to_uppercase()
        );
    }
    output.say(format!(
        "dataset: {} (T = {}, H = {}, {})",
        dataset.name().to_uppercase(),
        model_config.features.history_steps,
        model_config.features.future_steps,
        if model_config.features.map_free() {
            "map-free".to_string()
        } else {
            format!("{} polylines", model_config.features.max_polylines)
        }
    ));
    let device = match (&replica, args.gpus) {
        (Some((rank, _, _)), _) => device_from_name(&format!("cuda:{rank}"))?,
        // The launcher of several processes trains nothing itself.
        (None, Some(gpus)) if gpus > 1 => candle_core::Device::Cpu,
        (None, Some(_)) => device_from_name("cuda:0")?,
        (None, None) => device_from_name(&args.device)?,
    };
    let data = open_data(&args, &model_config, &train_config, leader, output)?;
    let caching_peak = crate::memory::peak_rss_bytes();
    crate::memory::reset_peak_rss();
    if let (Some(gpus), None) = (args.gpus, &replica) {
        if gpus > 1 {
            return launch_replicas(gpus, &args.out, args.rank_exit_timeout);
        }
    }
    let collective = match (&replica, args.gpus) {
        (Some((rank, world, id_file)), _) => Some(join_group(&device, *rank, *world, id_file)?),
        (None, Some(_)) => {
            // --gpus 1: the NCCL path in this process (a group of one).
            std::fs::create_dir_all(&args.out)
                .with_context(|| format!("cannot create {}", args.out.display()))?;
            let id_file = args.out.join(format!(".nccl-id-{}", std::process::id()));
            let joined = join_group(&device, 0, 1, &id_file);
            let _ = std::fs::remove_file(&id_file);
            Some(joined?)
        }
        (None, None) => None,
    };
    let summary = train_replica(
        &data,
        &model_config,
        &train_config,
        &args.out,
        args.resume,
        &device,
        true,
        collective.as_deref(),
    )?;
    if leader {
        let gpus = collective.as_ref().map_or(0, |c| c.world_size());
        report(&args, &summary, &device, gpus, caching_peak)?;
    }
    Ok(())
}

/// What a process prints: nothing from the per-GPU processes of a `--gpus` run
/// (the launcher reported the data, rank 0 reports the training).
#[derive(Clone, Copy)]
struct Output {
    quiet: bool,
}

impl Output {
    fn say(self, line: String) {
        if !self.quiet {
            println!("{line}");
        }
    }

    fn featurize_bar(self, len: usize, label: &str) -> indicatif::ProgressBar {
        if self.quiet {
            indicatif::ProgressBar::hidden()
        } else {
            progress_bar(len, label)
        }
    }
}

/// The model config: the run's own when resuming, else `--config`, else the preset.
fn model_config(args: &TrainArgs, dataset: Dataset) -> Result<ModelConfig> {
    Ok(if args.resume && args.out.join("config.json").is_file() {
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
    })
}

/// The training config: `--train-config` (or the run's own when resuming) with the
/// flags on top.
fn train_config(args: &TrainArgs) -> Result<TrainConfig> {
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
        train_config.init_from =
            Some(prophnet_forecast::layout::single_model_folder(dir).map_err(anyhow::Error::msg)?);
    }
    if args.av1_in_av2_timeline {
        train_config.av1_in_av2_timeline = true;
    }
    train_config.max_seconds = args.max_seconds.or(train_config.max_seconds);
    train_config.max_steps = args.max_steps.or(train_config.max_steps);
    Ok(train_config)
}

/// The splits, featurized into the sample cache (what it lacks; an interrupted build
/// resumes), bad scenes skipped and listed in the run folder.
fn open_data(
    args: &TrainArgs,
    model_config: &ModelConfig,
    train_config: &TrainConfig,
    leader: bool,
    output: Output,
) -> Result<TrainData> {
    let (train_dir, val_dir) = (args.data.join("train"), args.data.join("val"));
    let cache = args
        .cache
        .clone()
        .unwrap_or_else(|| args.data.join(".prophnet-cache"));
    let selection = TargetSelection::for_training(&model_config.features);
    let mut train_features = model_config.features.clone();
    train_features.av1_in_av2_timeline = train_config.av1_in_av2_timeline;
    let mut train_set = SplitDataset::open(&train_dir, train_features, selection, Some(&cache))
        .with_context(|| format!("cannot index {}", train_dir.display()))?;
    // Featurize what the cache lacks into its shards (resumes an interrupted build);
    // epochs then read the shards.
    let bar = output.featurize_bar(train_set.len(), "featurize train");
    let on_bad = OnBadScene::strict(args.strict);
    let mut skips = SkipLog::default();
    let stats = train_set.build_cache(&|done| bar.set_position(done as u64), on_bad, &mut skips)?;
    bar.finish_and_clear();
    output.say(format!(
        "train: {} scenes, {} samples ({} with a future; {} scenes from the cache) in {:.1}s",
        stats.scenes, stats.samples, stats.samples_with_future, stats.cache_hits, stats.seconds
    ));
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
        let bar = output.featurize_bar(val_set.len(), "featurize val");
        let stats =
            val_set.build_cache(&|done| bar.set_position(done as u64), on_bad, &mut skips)?;
        bar.finish_and_clear();
        output.say(format!(
            "val: {} scenes, {} focal samples in {:.1}s",
            stats.scenes, stats.samples, stats.seconds
        ));
        Some(Arc::new(val_set))
    } else {
        output.say(format!(
            "val: no val/ split under {}; validation skipped",
            args.data.display()
        ));
        None
    };
    if !skips.is_empty() && leader {
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("cannot create {}", args.out.display()))?;
        let list = args.out.join("skipped_scenes.jsonl");
        skips
            .write(&list)
            .with_context(|| format!("cannot write {}", list.display()))?;
        output.say(format!(
            "data: {}; the list is in {}",
            skips.summary(),
            list.display()
        ));
    }
    Ok(TrainData {
        train: Arc::new(train_set),
        val,
        train_samples: Some(stats.samples_with_future),
    })
}

/// The run's summary on the terminal and in `summary.json`.
fn report(
    args: &TrainArgs,
    summary: &prophnet_train::RunSummary,
    device: &candle_core::Device,
    gpus: usize,
    caching_peak: Option<u64>,
) -> Result<()> {
    let training_peak = crate::memory::peak_rss_bytes();
    let on = if gpus > 0 {
        format!(" on {gpus} GPU(s)")
    } else {
        String::new()
    };
    println!(
        "stopped ({}) at epoch {}, step {}: {:.1} samples/s{on}, {:.0}s of training in total, {} parameters",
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
        "gpus": gpus, "device": prophnet_model::device::device_description(device),
    });
    crate::write_text_atomic(
        &args.out.join("summary.json"),
        &serde_json::to_string_pretty(&value)?,
    )?;
    println!("run folder: {}", args.out.display());
    Ok(())
}

/// This process's place in the NCCL group of a `--gpus` run.
#[cfg(feature = "cuda")]
fn join_group(
    device: &candle_core::Device,
    rank: usize,
    world: usize,
    id_file: &std::path::Path,
) -> Result<Box<dyn Collective>> {
    let joined = prophnet_train::parallel::nccl::NcclCollective::join(device, rank, world, id_file)
        .with_context(|| format!("rank {rank} of {world}: cannot join the NCCL group"))?;
    Ok(Box::new(joined))
}

#[cfg(not(feature = "cuda"))]
fn join_group(
    _device: &candle_core::Device,
    _rank: usize,
    _world: usize,
    _id_file: &std::path::Path,
) -> Result<Box<dyn Collective>> {
    bail!(
        "--gpus needs a CUDA build: this binary was built without the `cuda` feature (docs/gpu.md)"
    )
}

/// Runs this command again once per GPU (ranks 0..gpus, GPU r for rank r), with the
/// data already cached; waits for all of them. When one fails the others are
/// stopped (they would wait for it forever inside NCCL), and when one has exited
/// and another is still running `exit_timeout` seconds later, all are stopped.
fn launch_replicas(gpus: usize, out: &std::path::Path, exit_timeout: f64) -> Result<()> {
    let created = !out.exists();
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let id_file = out.join(format!(".nccl-id-{}", std::process::id()));
    let _ = std::fs::remove_file(&id_file);
    let exe = std::env::current_exe().context("cannot find this program's path")?;
    let args: Vec<_> = std::env::args_os().skip(1).collect();
    println!("launching {gpus} training processes, one per GPU (rank 0 reports)");
    let mut children = Vec::with_capacity(gpus);
    for rank in 0..gpus {
        let child = std::process::Command::new(&exe)
            .args(&args)
            .env(RANK_VAR, rank.to_string())
            .env(WORLD_VAR, gpus.to_string())
            .env(NCCL_ID_VAR, &id_file)
            .spawn()
            .with_context(|| format!("cannot start the process of rank {rank}"));
        match child {
            Ok(child) => children.push(child),
            Err(error) => {
                children.iter_mut().for_each(|c| {
                    let _ = c.kill();
                });
                let _ = std::fs::remove_file(&id_file);
                if created {
                    let _ = std::fs::remove_dir(out);
                }
                return Err(error);
            }
        }
    }
    let failure = prophnet_train::parallel::supervise_ranks(
        &mut children,
        std::time::Duration::from_secs_f64(exit_timeout.max(0.0)),
    )
    .err();
    let _ = std::fs::remove_file(&id_file);
    let Some(reason) = failure else {
        return Ok(());
    };
    if out.join(prophnet_train::run::STATE_FILE).is_file() {
        bail!("data-parallel training stopped: {reason}; the others were stopped (the run folder keeps the last checkpoint: --resume continues it)")
    }
    if created {
        // Nothing was trained: leave no empty run folder behind (a folder the ranks
        // wrote into is not empty and stays).
        let _ = std::fs::remove_dir(out);
    }
    bail!("data-parallel training stopped before the first checkpoint: {reason}; the others were stopped")
}
