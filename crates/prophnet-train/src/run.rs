//! The training run: run folder, epochs, logging, validation, checkpoints, resume.
//!
//! Run folder layout:
//! - `config.json`, `model.safetensors`: the latest checkpoint (a model folder that
//!   `prophnet-cli predict --checkpoint` accepts);
//! - `optimizer.safetensors`, `trainer_state.json`: what resume needs;
//! - `train_config.json`: the training settings;
//! - `best/`: the checkpoint with the lowest validation brier-minFDE_6;
//! - `training_coverage.json` (here and in `best/`): the training targets' object types
//!   and speeds at t0, which `prophnet-cli predict` checks its input against;
//! - `train_log.jsonl` (one line per step) and `val_log.jsonl` (one per validation).
//!
//! Every file is written to a temporary name and renamed, so a crash never leaves a
//! half-written checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use candle_nn::VarMap;
use indicatif::{ProgressBar, ProgressStyle};
use prophnet_data::dataset::SplitDataset;
use prophnet_data::training_coverage::{TrainingCoverage, COVERAGE_FILE};
use prophnet_metrics::DatasetMetrics;
use prophnet_model::checkpoint::{load_config, load_into_varmap, save_model, write_atomic};
use prophnet_model::{ModelConfig, ProphNet};

use crate::average::WeightAverage;
use crate::checkpoint;
use crate::config::TrainConfig;
use crate::error::{io, TrainError};
use crate::loader::{spawn_epoch, EpochPlan, LoadedBatch};
use crate::optimizer::Adam;
use crate::parallel::{any_rank, broadcast_parameters, Collective};
use crate::step::{train_step_synced, GradientSync};

pub use crate::checkpoint::{
    TrainerState, AVERAGE_FILE, OPTIMIZER_FILE, STATE_FILE, TRAIN_CONFIG_FILE, TRAIN_LOG, VAL_LOG,
};

/// The data of a run.
pub struct TrainData {
    pub train: Arc<SplitDataset>,
    /// The validation split (focal targets), read scene by scene at each validation;
    /// `None` = no validation.
    pub val: Option<Arc<SplitDataset>>,
    /// Training samples per epoch when known (sizes the schedule before the first
    /// epoch has been counted).
    pub train_samples: Option<usize>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub state: TrainerState,
    pub final_val: Option<DatasetMetrics>,
    pub samples_per_second: f64,
    pub run_dir: PathBuf,
    pub parameters: usize,
    /// Why training stopped: `epochs`, `max_steps` or `max_seconds`.
    pub stop_reason: String,
}

fn append_line(path: &Path, value: &serde_json::Value) -> Result<(), TrainError> {
    let line = format!("{value}\n");
    prophnet_data::atomic::charge_write(line.len()).map_err(io(path))?;
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io(path))?;
    file.write_all(line.as_bytes()).map_err(io(path))
}

/// Removes the temporary files (`.name.tmpPID`) a killed process left in `dir`: they
/// were never renamed into place, so nothing refers to them.
fn remove_stale_temp_files(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.filter_map(|e| e.ok()) {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.contains(".tmp") {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// Drops log lines past `global_step` (steps redone after a resume).
fn truncate_log(path: &Path, global_step: usize) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|line| {
            serde_json::from_str::<serde_json::Value>(line)
                .ok()
                .and_then(|v| v.get("step").and_then(serde_json::Value::as_u64))
                .is_some_and(|s| s as usize <= global_step)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    write_atomic(path, out.as_bytes())?;
    Ok(())
}

/// Flat JSON of validation metrics.
pub fn metrics_json(metrics: &DatasetMetrics) -> serde_json::Value {
    serde_json::to_value(metrics.to_flat()).expect("metrics serialize")
}

/// Summarises the training split's targets (one pass over its cache) into `path`.
fn write_coverage(train: &SplitDataset, path: &Path) -> Result<(), TrainError> {
    let mut coverage = TrainingCoverage::new(format!(
        "the training split {} ({} scenes)",
        train.root.display(),
        train.len()
    ));
    train.for_each_chunk::<TrainError>(64, &mut |_, loaded| {
        for sample in loaded.iter().flatten() {
            coverage.add(sample);
        }
        Ok(())
    })?;
    let json = serde_json::to_vec_pretty(&coverage).expect("coverage serializes");
    write_atomic(path, &json)?;
    Ok(())
}

/// Trains (or resumes when `run_dir` holds a trainer state and `resume` is set).
pub fn train(
    data: &TrainData,
    model_config: &ModelConfig,
    train_config: &TrainConfig,
    run_dir: &Path,
    resume: bool,
    device: &Device,
    show_progress: bool,
) -> Result<RunSummary, TrainError> {
    train_replica(
        data,
        model_config,
        train_config,
        run_dir,
        resume,
        device,
        show_progress,
        None,
    )
}

/// [`train`] as one replica of a data-parallel group (`replica`; `None` = alone):
/// `train_config.batch_size` samples per replica, a global batch of world size ×
/// that; rank 0 alone writes the run folder, validates and shows progress, and the
/// other ranks only read it (to resume). Every rank must call this with the same
/// arguments.
pub fn train_replica(
    data: &TrainData,
    model_config: &ModelConfig,
    train_config: &TrainConfig,
    run_dir: &Path,
    resume: bool,
    device: &Device,
    show_progress: bool,
    replica: Option<&dyn Collective>,
) -> Result<RunSummary, TrainError> {
    let run = Run {
        data,
        model_config,
        config: train_config,
        run_dir,
        device,
        replica,
    };
    Trainer::open(run, resume, show_progress)?.run()
}

/// What a run is asked to do: its data, configs, folder, device and group.
#[derive(Clone, Copy)]
pub struct Run<'a> {
    pub data: &'a TrainData,
    pub model_config: &'a ModelConfig,
    pub config: &'a TrainConfig,
    pub run_dir: &'a Path,
    pub device: &'a Device,
    /// The data-parallel group this process is a replica of (`None`: alone).
    pub replica: Option<&'a dyn Collective>,
}

impl Run<'_> {
    /// Rank 0 (or the only process): the one that writes the run folder.
    fn leader(&self) -> bool {
        self.replica.is_none_or(|c| c.rank() == 0)
    }

    fn world(&self) -> usize {
        self.replica.map_or(1, |c| c.world_size())
    }
}

/// Why an epoch's loop ended.
enum EpochEnd {
    /// Every batch was trained on.
    Complete,
    /// `max_steps` or `max_seconds` was reached (the reason), mid-epoch or at its end.
    Stopped(&'static str),
}

/// A training run in progress: the model, its optimizer (and weight average), where
/// training stands, and the clock of this session.
pub struct Trainer<'a> {
    run: Run<'a>,
    varmap: VarMap,
    model: ProphNet,
    optimizer: Adam,
    average: Option<WeightAverage>,
    state: TrainerState,
    coverage_path: PathBuf,
    /// Batches per epoch until the first epoch has counted them.
    steps_estimate: usize,
    bar: ProgressBar,
    session_start: Instant,
    elapsed_before: f64,
    samples_before: usize,
}

impl<'a> Trainer<'a> {
    /// Opens the run folder: a new run (refusing a folder that holds one unless
    /// `resume`), or the saved run resumed exactly (weights, optimizer, average,
    /// state, logs truncated to the checkpoint's step).
    pub fn open(run: Run<'a>, resume: bool, show_progress: bool) -> Result<Self, TrainError> {
        if run.data.train.is_empty() {
            return Err(TrainError::Config("the training split is empty".into()));
        }
        // The train split may take AV1 sequences on AV2's timeline (a training
        // switch); every other feature setting must be the model's.
        let mut model_features = run.model_config.features.clone();
        model_features.av1_in_av2_timeline = run.config.av1_in_av2_timeline;
        if run.data.train.config != model_features {
            return Err(TrainError::Config(
                "the dataset's feature config differs from the model's".into(),
            ));
        }
        let run_dir = run.run_dir;
        std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
        let coverage_path = run_dir.join(COVERAGE_FILE);
        if run.leader() {
            remove_stale_temp_files(run_dir);
            remove_stale_temp_files(&run_dir.join("best"));
            checkpoint::remove_unfinished(run_dir);
            if !coverage_path.is_file() {
                write_coverage(&run.data.train, &coverage_path)?;
            }
        }
        let varmap = VarMap::new();
        let model = ProphNet::new_trainable(run.model_config, &varmap, run.device)?;
        let config = run.config;
        let optimizer = Adam::new(
            &varmap,
            config.adam_beta1,
            config.adam_beta2,
            config.adam_eps,
        )?;
        let average = if config.ema_decay > 0.0 {
            Some(WeightAverage::new(&varmap, config.ema_decay)?)
        } else {
            None
        };
        let mut trainer = Self {
            run,
            varmap,
            model,
            optimizer,
            average,
            state: TrainerState {
                world_size: run.world(),
                ..TrainerState::default()
            },
            coverage_path,
            steps_estimate: 1,
            bar: ProgressBar::hidden(),
            session_start: Instant::now(),
            elapsed_before: 0.0,
            samples_before: 0,
        };
        if checkpoint::holds_run(run_dir) {
            if !resume {
                return Err(TrainError::Run {
                    path: run_dir.to_path_buf(),
                    message:
                        "holds a previous run; pass --resume to continue it or choose another --out"
                            .into(),
                });
            }
            trainer.resume()?;
        } else {
            trainer.start_fresh()?;
        }
        if run.leader() {
            let json = serde_json::to_string_pretty(config).expect("config serializes");
            write_atomic(&run_dir.join(TRAIN_CONFIG_FILE), json.as_bytes())?;
        }
        if let Some(group) = run.replica {
            // Replicas start from rank 0's weights, and draw different dropout masks.
            broadcast_parameters(group, trainer.optimizer.vars())?;
            if run.device.is_cuda() {
                run.device
                    .set_seed(config.seed.wrapping_add(group.rank() as u64))?;
            }
        }
        trainer.steps_estimate = trainer.state.steps_per_epoch.unwrap_or_else(|| {
            run.data
                .train_samples
                .unwrap_or(run.data.train.len())
                .div_ceil(config.batch_size * run.world())
                .max(1)
        });
        if show_progress && run.leader() {
            trainer.bar = ProgressBar::new((trainer.steps_estimate * config.epochs) as u64);
        }
        trainer.bar.set_style(
            ProgressStyle::with_template(
                "{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]",
            )
            .expect("valid template"),
        );
        trainer.bar.set_position(trainer.state.global_step as u64);
        trainer.session_start = Instant::now();
        trainer.elapsed_before = trainer.state.elapsed_seconds;
        trainer.samples_before = trainer.state.samples_seen;
        Ok(trainer)
    }

    /// Loads the saved run — its latest complete checkpoint, checked against its
    /// manifest — whose config must be this one and world size this one.
    fn resume(&mut self) -> Result<(), TrainError> {
        let (run_dir, device) = (self.run.run_dir, self.run.device);
        let saved = match checkpoint::locate(run_dir)? {
            checkpoint::Saved::Checkpoint(folder) | checkpoint::Saved::Legacy(folder) => folder,
        };
        let saved_config = load_config(&saved)?;
        if &saved_config != self.run.model_config {
            return Err(TrainError::Run {
                path: saved.join("config.json"),
                message: "the run was started with another model config".into(),
            });
        }
        let state_path = saved.join(STATE_FILE);
        let text = std::fs::read_to_string(&state_path).map_err(io(&state_path))?;
        self.state = serde_json::from_str(&text).map_err(|e| TrainError::Run {
            path: state_path.clone(),
            message: e.to_string(),
        })?;
        let world = self.run.world();
        if self.state.world_size != world {
            return Err(TrainError::Run {
                path: state_path.clone(),
                message: format!(
                    "the run was trained on {} replica(s) (--gpus); resume it with the same number, not {world}",
                    self.state.world_size
                ),
            });
        }
        self.load_weights(&saved)?;
        let optimizer_path = saved.join(OPTIMIZER_FILE);
        self.optimizer
            .load(&optimizer_path, device)
            .map_err(|e| TrainError::Run {
                path: optimizer_path.clone(),
                message: e.to_string(),
            })?;
        self.optimizer.step = self.state.global_step;
        let average_path = saved.join(AVERAGE_FILE);
        if let (Some(average), true) = (&mut self.average, average_path.is_file()) {
            average
                .load(&average_path, device)
                .map_err(|e| TrainError::Run {
                    path: average_path.clone(),
                    message: e.to_string(),
                })?;
        }
        if self.run.leader() {
            truncate_log(&run_dir.join(TRAIN_LOG), self.state.global_step)?;
            truncate_log(&run_dir.join(VAL_LOG), self.state.global_step)?;
        }
        Ok(())
    }

    /// A new run: fresh logs, and the weights of `init_from` when fine-tuning.
    fn start_fresh(&mut self) -> Result<(), TrainError> {
        let run_dir = self.run.run_dir;
        if self.run.leader() {
            let _ = std::fs::remove_file(run_dir.join(TRAIN_LOG));
            let _ = std::fs::remove_file(run_dir.join(VAL_LOG));
        }
        if let Some(init) = &self.run.config.init_from {
            self.load_weights(init)?;
        }
        Ok(())
    }

    /// Loads a model folder's weights into the var map. A run started by older
    /// code keeps the hydra subsets it was trained with (they are saved with its
    /// weights); the model is rebuilt on the loaded variables then.
    fn load_weights(&mut self, dir: &Path) -> Result<(), TrainError> {
        let (config, device) = (self.run.model_config, self.run.device);
        let subsets = load_into_varmap(dir, config, &self.varmap, device)?;
        if subsets != self.model.hydra_subsets() {
            let vb =
                candle_nn::VarBuilder::from_varmap(&self.varmap, candle_core::DType::F32, device);
            self.model = ProphNet::new(config, Some(subsets), vb)?;
        }
        Ok(())
    }

    /// Trains until the epochs are done or a limit is reached; validates after every
    /// epoch (and when stopping early), checkpoints every `checkpoint_every` steps,
    /// at every epoch end and when stopping.
    pub fn run(mut self) -> Result<RunSummary, TrainError> {
        let mut stop_reason = "epochs";
        let mut final_val = None;
        while self.state.epoch < self.run.config.epochs {
            let epoch_start = Instant::now();
            let (end, epoch_loss, epoch_batches) = self.run_epoch()?;
            if let EpochEnd::Stopped(reason) = end {
                stop_reason = reason;
                final_val = self.validate()?;
                self.checkpoint()?;
                break;
            }
            if self.state.steps_per_epoch.is_none() && self.state.batch_in_epoch > 0 {
                self.state.steps_per_epoch = Some(self.state.batch_in_epoch);
                self.bar
                    .set_length((self.state.batch_in_epoch * self.run.config.epochs) as u64);
            }
            let val = self.validate()?;
            self.report_epoch(val.as_ref(), epoch_loss, epoch_batches, epoch_start);
            final_val = val;
            self.state.epoch += 1;
            self.state.batch_in_epoch = 0;
            self.checkpoint()?;
        }
        self.bar.finish_and_clear();
        let session_seconds = self.session_start.elapsed().as_secs_f64();
        Ok(RunSummary {
            samples_per_second: (self.state.samples_seen - self.samples_before) as f64
                / session_seconds.max(1e-9),
            parameters: prophnet_model::flops::parameter_count(&self.varmap),
            state: self.state,
            final_val,
            run_dir: self.run.run_dir.to_path_buf(),
            stop_reason: stop_reason.to_string(),
        })
    }

    /// One epoch's batches (from where a resumed run stopped); returns how it ended,
    /// the summed loss and the number of batches trained.
    fn run_epoch(&mut self) -> Result<(EpochEnd, f64, usize), TrainError> {
        let (config, world) = (self.run.config, self.run.world());
        let plan = EpochPlan {
            epoch: self.state.epoch,
            batch_size: config.batch_size * world,
            drop_prob: config.element_drop_prob,
            mirror_prob: config.mirror_prob,
            static_target_keep: config.static_target_keep,
            rotation_jitter_deg: config.rotation_jitter_deg,
            seed: config.seed,
            skip_batches: self.state.batch_in_epoch,
            chunk: config.loader_chunk,
            queue_depth: config.queue_depth,
            shard: self.run.replica.map(|group| (group.rank(), world)),
        };
        let loader = spawn_epoch(self.run.data.train.clone(), plan);
        let (mut epoch_loss, mut epoch_batches) = (0f64, 0usize);
        for item in loader.batches.iter() {
            let loss = self.train_batch(item?)?;
            epoch_loss += f64::from(loss);
            epoch_batches += 1;
            if config.checkpoint_every > 0
                && self
                    .state
                    .global_step
                    .is_multiple_of(config.checkpoint_every)
            {
                self.checkpoint()?;
            }
            if let Some(reason) = self.limit_reached()? {
                return Ok((EpochEnd::Stopped(reason), epoch_loss, epoch_batches));
            }
        }
        Ok((EpochEnd::Complete, epoch_loss, epoch_batches))
    }

    /// One optimizer step on a loaded batch, logged; returns its loss.
    fn train_batch(&mut self, loaded: LoadedBatch) -> Result<f32, TrainError> {
        let (config, device) = (self.run.config, self.run.device);
        let LoadedBatch {
            index,
            batch,
            global_samples,
            signature,
        } = loaded;
        let batch = if device.is_cpu() {
            batch
        } else {
            batch.to_device(device)?
        };
        let steps_per_epoch = self.state.steps_per_epoch.unwrap_or(self.steps_estimate);
        let lr = config.lr_at(self.state.global_step, self.state.epoch, steps_per_epoch);
        // Masks of this step: a function of the seed, the step and the replica only,
        // so a run is reproducible and a resumed one draws the same masks.
        self.model.set_dropout_seed(dropout_seed(
            config.seed,
            self.state.global_step,
            self.run.replica.map_or(0, |c| c.rank()),
        ));
        let sync = self.run.replica.map(|collective| GradientSync {
            collective,
            weight: batch.num_agents() as f64 / global_samples as f64,
            signature,
        });
        let stats = train_step_synced(
            &self.model,
            &mut self.optimizer,
            &batch,
            lr,
            config.grad_clip,
            sync,
        )?;
        if let Some(average) = &mut self.average {
            average.update()?;
        }
        let state = &mut self.state;
        state.global_step += 1;
        state.batch_in_epoch = index + 1;
        state.samples_seen += global_samples;
        let elapsed = self.elapsed_before + self.session_start.elapsed().as_secs_f64();
        let rate = (state.samples_seen - self.samples_before) as f64
            / self.session_start.elapsed().as_secs_f64().max(1e-9);
        if self.run.leader() {
            append_line(
                &self.run.run_dir.join(TRAIN_LOG),
                &serde_json::json!({
                    "step": state.global_step, "epoch": state.epoch, "loss": stats.loss,
                    "regression": stats.regression, "classification": stats.classification,
                    "endpoint": stats.endpoint, "lr": lr, "grad_norm": stats.grad_norm,
                    "samples_per_s": rate, "elapsed_s": elapsed,
                }),
            )?;
        }
        self.bar.set_position(state.global_step as u64);
        self.bar.set_message(format!(
            "epoch {} loss {:.3} lr {:.1e} {:.1} samples/s",
            state.epoch + 1,
            stats.loss,
            lr,
            rate
        ));
        state.elapsed_seconds = elapsed;
        Ok(stats.loss)
    }

    /// `max_steps` or `max_seconds` reached after this step (rank 0's clock decides
    /// for every replica: they must stop at the same step).
    fn limit_reached(&self) -> Result<Option<&'static str>, TrainError> {
        let config = self.run.config;
        let out_of_steps = config
            .max_steps
            .is_some_and(|m| self.state.global_step >= m);
        let mut out_of_time = config
            .max_seconds
            .is_some_and(|m| self.session_start.elapsed().as_secs_f64() >= m);
        if let (Some(group), Some(_)) = (self.run.replica, config.max_seconds) {
            out_of_time = any_rank(group, self.run.leader() && out_of_time, self.run.device)?;
        }
        Ok(if out_of_steps {
            Some("max_steps")
        } else if out_of_time {
            Some("max_seconds")
        } else {
            None
        })
    }

    /// The epoch's line on the terminal (above the progress bar when there is one).
    fn report_epoch(
        &self,
        val: Option<&DatasetMetrics>,
        epoch_loss: f64,
        epoch_batches: usize,
        epoch_start: Instant,
    ) {
        if !self.run.leader() {
            return;
        }
        let val_text = val
            .and_then(|m| {
                m.by_k.get(&6).map(|v| {
                    format!(
                        ", val minFDE_6 {:.3} MR_6 {:.3} brier-minFDE_6 {:.3}",
                        v.min_fde, v.miss_rate, v.brier_min_fde
                    )
                })
            })
            .unwrap_or_default();
        let line = format!(
            "epoch {}/{}: {} steps, mean loss {:.4}, {:.1}s{}",
            self.state.epoch + 1,
            self.run.config.epochs,
            epoch_batches,
            epoch_loss / epoch_batches.max(1) as f64,
            epoch_start.elapsed().as_secs_f64(),
            val_text
        );
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
    }

    /// Validation (rank 0, with a validation split) of the averaged weights when
    /// there are any, else the live ones; `best/` gets them when they are the best.
    fn validate(&mut self) -> Result<Option<DatasetMetrics>, TrainError> {
        let Some(val) = self.run.data.val.as_deref().filter(|_| self.run.leader()) else {
            return Ok(None);
        };
        let Self {
            run,
            varmap,
            model,
            average,
            state,
            coverage_path,
            ..
        } = self;
        let mut validate_model =
            || validate_weights(*run, val, model, varmap, state, coverage_path);
        match average {
            Some(average) => average.with_average(validate_model),
            None => validate_model(),
        }
    }

    /// Saves a checkpoint, all-or-nothing (rank 0 only; [`crate::checkpoint`]).
    fn checkpoint(&self) -> Result<(), TrainError> {
        if !self.run.leader() {
            return Ok(());
        }
        checkpoint::save(
            self.run.run_dir,
            checkpoint::Contents {
                config: self.run.model_config,
                varmap: &self.varmap,
                model: &self.model,
                optimizer: &self.optimizer,
                average: self.average.as_ref(),
                state: &self.state,
            },
        )
    }
}

/// The dropout seed of one step of one replica.
fn dropout_seed(seed: u64, step: usize, rank: usize) -> u64 {
    prophnet_data::config::fnv1a(format!("dropout|{seed}|{step}|{rank}").as_bytes())
}

/// Validates the weights `model` holds now on `val`, logs the metrics, and saves
/// them as `best/` (with the coverage file) when their brier-minFDE_6 is the lowest.
fn validate_weights(
    run: Run<'_>,
    val: &SplitDataset,
    model: &ProphNet,
    varmap: &VarMap,
    state: &mut TrainerState,
    coverage_path: &Path,
) -> Result<Option<DatasetMetrics>, TrainError> {
    let metrics = prophnet_forecast::Forecaster::from_model(model.clone(), run.device)
        .evaluate_split(val, run.config.batch_size)?;
    let brier = metrics.by_k.get(&6).map(|m| m.brier_min_fde);
    let mut line = metrics_json(&metrics);
    line["epoch"] = serde_json::json!(state.epoch);
    line["step"] = serde_json::json!(state.global_step);
    append_line(&run.run_dir.join(VAL_LOG), &line)?;
    if let Some(b) = brier {
        if state.best_brier_min_fde_6.is_none_or(|best| b < best) {
            state.best_brier_min_fde_6 = Some(b);
            let best = run.run_dir.join("best");
            save_model(&best, run.model_config, varmap, model.hydra_subsets())?;
            let coverage = std::fs::read(coverage_path).map_err(io(coverage_path))?;
            write_atomic(&best.join(COVERAGE_FILE), &coverage)?;
        }
    }
    Ok(Some(metrics))
}
