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
use prophnet_data::training_coverage::{TrainingCoverage, COVERAGE_FILE};
use prophnet_data::dataset::SplitDataset;
use prophnet_metrics::DatasetMetrics;
use prophnet_model::checkpoint::{load_config, load_into_varmap, save_model, write_atomic};
use prophnet_model::{ModelConfig, ProphNet};
use serde::{Deserialize, Serialize};

use crate::average::WeightAverage;
use crate::config::TrainConfig;
use crate::error::{io, TrainError};
use crate::loader::{spawn_epoch, EpochPlan, LoadedBatch};
use crate::optimizer::Adam;
use crate::parallel::{any_rank, broadcast_parameters, Collective};
use crate::step::{train_step_synced, GradientSync};

pub const STATE_FILE: &str = "trainer_state.json";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The weight average (`ema_decay` > 0), for resume.
pub const AVERAGE_FILE: &str = "weight_average.safetensors";
pub const TRAIN_CONFIG_FILE: &str = "train_config.json";
pub const TRAIN_LOG: &str = "train_log.jsonl";
pub const VAL_LOG: &str = "val_log.jsonl";

/// Where training stands; saved with every checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// Epoch in progress (0-based).
    pub epoch: usize,
    /// Batches of `epoch` already done.
    pub batch_in_epoch: usize,
    /// Optimizer steps done in total.
    pub global_step: usize,
    /// Batches per epoch (known after the first epoch).
    pub steps_per_epoch: Option<usize>,
    pub best_brier_min_fde_6: Option<f64>,
    /// Training seconds so far (over all sessions of the run).
    pub elapsed_seconds: f64,
    pub samples_seen: usize,
    /// Data-parallel replicas the run trains with (1 = one device): a batch index of
    /// an epoch counts global batches of `world_size` × batch_size samples, so a run
    /// resumes with the same number.
    #[serde(default = "one")]
    pub world_size: usize,
}

fn one() -> usize {
    1
}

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

fn save_checkpoint(
    run_dir: &Path,
    config: &ModelConfig,
    varmap: &VarMap,
    model: &ProphNet,
    optimizer: &Adam,
    average: Option<&WeightAverage>,
    state: &TrainerState,
) -> Result<(), TrainError> {
    save_model(run_dir, config, varmap, model.hydra_subsets())?;
    let temp = prophnet_data::atomic::temp_path(&run_dir.join(OPTIMIZER_FILE));
    optimizer.save(&temp)?;
    prophnet_data::atomic::sync_and_rename(&temp, &run_dir.join(OPTIMIZER_FILE))
        .map_err(io(run_dir))?;
    if let Some(average) = average {
        let temp = prophnet_data::atomic::temp_path(&run_dir.join(AVERAGE_FILE));
        average.save(&temp)?;
        prophnet_data::atomic::sync_and_rename(&temp, &run_dir.join(AVERAGE_FILE))
            .map_err(io(run_dir))?;
    }
    // The state goes last: it only ever points at files that are complete.
    let json = serde_json::to_string_pretty(state).expect("state serializes");
    write_atomic(&run_dir.join(STATE_FILE), json.as_bytes())?;
    Ok(())
}

fn append_line(path: &Path, value: &serde_json::Value) -> Result<(), TrainError> {
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io(path))?;
    writeln!(file, "{value}").map_err(io(path))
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
    let leader = replica.is_none_or(|c| c.rank() == 0);
    let world = replica.map_or(1, |c| c.world_size());
    if data.train.is_empty() {
        return Err(TrainError::Config("the training split is empty".into()));
    }
    if data.train.config != model_config.features {
        return Err(TrainError::Config(
            "the dataset's feature config differs from the model's".into(),
        ));
    }
    std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
    let coverage_path = run_dir.join(COVERAGE_FILE);
    if leader {
        remove_stale_temp_files(run_dir);
        remove_stale_temp_files(&run_dir.join("best"));
        if !coverage_path.is_file() {
            write_coverage(&data.train, &coverage_path)?;
        }
    }
    let state_path = run_dir.join(STATE_FILE);
    let varmap = VarMap::new();
    let mut model = ProphNet::new_trainable(model_config, &varmap, device)?;
    let mut optimizer = Adam::new(
        &varmap,
        train_config.adam_beta1,
        train_config.adam_beta2,
        train_config.adam_eps,
    )?;
    let mut average = if train_config.ema_decay > 0.0 {
        Some(WeightAverage::new(&varmap, train_config.ema_decay)?)
    } else {
        None
    };
    let mut state = TrainerState {
        world_size: world,
        ..TrainerState::default()
    };
    if resume && state_path.is_file() {
        let saved = load_config(run_dir)?;
        if &saved != model_config {
            return Err(TrainError::Run {
                path: run_dir.join("config.json"),
                message: "the run was started with another model config".into(),
            });
        }
        let text = std::fs::read_to_string(&state_path).map_err(io(&state_path))?;
        state = serde_json::from_str(&text).map_err(|e| TrainError::Run {
            path: state_path.clone(),
            message: e.to_string(),
        })?;
        if state.world_size != world {
            return Err(TrainError::Run {
                path: state_path.clone(),
                message: format!(
                    "the run was trained on {} replica(s) (--gpus); resume it with the same number, not {world}",
                    state.world_size
                ),
            });
        }
        let subsets = load_into_varmap(run_dir, model_config, &varmap, device)?;
        if subsets != model.hydra_subsets() {
            // A run started by older code keeps the subsets it was trained with (they
            // are saved with its weights); the model shares the loaded variables.
            let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
            model = ProphNet::new(model_config, Some(subsets), vb)?;
        }
        optimizer
            .load(&run_dir.join(OPTIMIZER_FILE), device)
            .map_err(|e| TrainError::Run {
                path: run_dir.join(OPTIMIZER_FILE),
                message: e.to_string(),
            })?;
        optimizer.step = state.global_step;
        let average_path = run_dir.join(AVERAGE_FILE);
        if let (Some(average), true) = (&mut average, average_path.is_file()) {
            average
                .load(&average_path, device)
                .map_err(|e| TrainError::Run {
                    path: average_path.clone(),
                    message: e.to_string(),
                })?;
        }
        if leader {
            truncate_log(&run_dir.join(TRAIN_LOG), state.global_step)?;
            truncate_log(&run_dir.join(VAL_LOG), state.global_step)?;
        }
    } else if state_path.is_file() {
        return Err(TrainError::Run {
            path: run_dir.to_path_buf(),
            message: "holds a previous run; pass --resume to continue it or choose another --out"
                .into(),
        });
    } else {
        if leader {
            let _ = std::fs::remove_file(run_dir.join(TRAIN_LOG));
            let _ = std::fs::remove_file(run_dir.join(VAL_LOG));
        }
        if let Some(init) = &train_config.init_from {
            let subsets = load_into_varmap(init, model_config, &varmap, device)?;
            if subsets != model.hydra_subsets() {
                let vb =
                    candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
                model = ProphNet::new(model_config, Some(subsets), vb)?;
            }
        }
    }
    if leader {
        let json = serde_json::to_string_pretty(train_config).expect("config serializes");
        write_atomic(&run_dir.join(TRAIN_CONFIG_FILE), json.as_bytes())?;
    }
    let parameters = prophnet_model::flops::parameter_count(&varmap);
    if let Some(group) = replica {
        // Replicas start from rank 0's weights, and draw different dropout masks.
        broadcast_parameters(group, optimizer.vars())?;
        if device.is_cuda() {
            device.set_seed(train_config.seed.wrapping_add(group.rank() as u64))?;
        }
    }

    let estimate = state.steps_per_epoch.unwrap_or_else(|| {
        data.train_samples
            .unwrap_or(data.train.len())
            .div_ceil(train_config.batch_size * world)
            .max(1)
    });
    let bar = if show_progress && leader {
        ProgressBar::new((estimate * train_config.epochs) as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]",
        )
        .expect("valid template"),
    );
    bar.set_position(state.global_step as u64);

    let session_start = Instant::now();
    let elapsed_before = state.elapsed_seconds;
    let session_samples_start = state.samples_seen;
    let mut stop_reason = "epochs".to_string();
    let mut final_val = None;
    // Validation of the weights the model holds now (and `best/` when they are the best).
    let validate_weights_in_model = |model: &ProphNet,
                                     state: &mut TrainerState,
                                     varmap: &VarMap|
     -> Result<Option<DatasetMetrics>, TrainError> {
        let Some(val) = data.val.as_deref().filter(|_| leader) else {
            return Ok(None);
        };
        let metrics = prophnet_forecast::Forecaster::from_model(model.clone(), device)
            .evaluate_split(val, train_config.batch_size)?;
        let brier = metrics.by_k.get(&6).map(|m| m.brier_min_fde);
        let mut line = metrics_json(&metrics);
        line["epoch"] = serde_json::json!(state.epoch);
        line["step"] = serde_json::json!(state.global_step);
        append_line(&run_dir.join(VAL_LOG), &line)?;
        if let Some(b) = brier {
            if state.best_brier_min_fde_6.is_none_or(|best| b < best) {
                state.best_brier_min_fde_6 = Some(b);
                save_model(
                    &run_dir.join("best"),
                    model_config,
                    varmap,
                    model.hydra_subsets(),
                )?;
                let best_coverage = run_dir.join("best").join(COVERAGE_FILE);
                let coverage = std::fs::read(&coverage_path).map_err(io(&coverage_path))?;
                write_atomic(&best_coverage, &coverage)?;
            }
        }
        Ok(Some(metrics))
    };
    // Validation (and `best/`) with the averaged weights when there are any.
    let validate = |model: &ProphNet,
                    state: &mut TrainerState,
                    varmap: &VarMap,
                    average: &mut Option<WeightAverage>|
     -> Result<Option<DatasetMetrics>, TrainError> {
        match average {
            Some(average) => {
                average.with_average(|| validate_weights_in_model(model, state, varmap))
            }
            None => validate_weights_in_model(model, state, varmap),
        }
    };

    let checkpoint = |optimizer: &Adam, average: &Option<WeightAverage>, state: &TrainerState| {
        if !leader {
            return Ok(());
        }
        save_checkpoint(
            run_dir,
            model_config,
            &varmap,
            &model,
            optimizer,
            average.as_ref(),
            state,
        )
    };

    'epochs: while state.epoch < train_config.epochs {
        let plan = EpochPlan {
            epoch: state.epoch,
            batch_size: train_config.batch_size * world,
            drop_prob: train_config.element_drop_prob,
            mirror_prob: train_config.mirror_prob,
            static_target_keep: train_config.static_target_keep,
            rotation_jitter_deg: train_config.rotation_jitter_deg,
            seed: train_config.seed,
            skip_batches: state.batch_in_epoch,
            chunk: train_config.loader_chunk,
            queue_depth: train_config.queue_depth,
            shard: replica.map(|group| (group.rank(), world)),
        };
        let loader = spawn_epoch(data.train.clone(), plan);
        let epoch_start = Instant::now();
        let mut epoch_loss = 0f64;
        let mut epoch_batches = 0usize;
        for item in loader.batches.iter() {
            let LoadedBatch {
                index,
                batch,
                global_samples,
            } = item?;
            let batch = if device.is_cpu() {
                batch
            } else {
                batch.to_device(device)?
            };
            let steps_per_epoch = state.steps_per_epoch.unwrap_or(estimate);
            let lr = train_config.lr_at(state.global_step, state.epoch, steps_per_epoch);
            let sync = replica.map(|collective| GradientSync {
                collective,
                weight: batch.num_agents() as f64 / global_samples as f64,
            });
            let stats = train_step_synced(
                &model,
                &mut optimizer,
                &batch,
                lr,
                train_config.grad_clip,
                sync,
            )?;
            if let Some(average) = &mut average {
                average.update()?;
            }
            state.global_step += 1;
            state.batch_in_epoch = index + 1;
            state.samples_seen += global_samples;
            epoch_loss += f64::from(stats.loss);
            epoch_batches += 1;
            let elapsed = elapsed_before + session_start.elapsed().as_secs_f64();
            let rate = (state.samples_seen - session_samples_start) as f64
                / session_start.elapsed().as_secs_f64().max(1e-9);
            if leader {
                append_line(
                    &run_dir.join(TRAIN_LOG),
                    &serde_json::json!({
                        "step": state.global_step, "epoch": state.epoch, "loss": stats.loss,
                        "regression": stats.regression, "classification": stats.classification,
                        "endpoint": stats.endpoint, "lr": lr, "grad_norm": stats.grad_norm,
                        "samples_per_s": rate, "elapsed_s": elapsed,
                    }),
                )?;
            }
            bar.set_position(state.global_step as u64);
            bar.set_message(format!(
                "epoch {} loss {:.3} lr {:.1e} {:.1} samples/s",
                state.epoch + 1,
                stats.loss,
                lr,
                rate
            ));
            state.elapsed_seconds = elapsed;
            if train_config.checkpoint_every > 0
                && state
                    .global_step
                    .is_multiple_of(train_config.checkpoint_every)
            {
                checkpoint(&optimizer, &average, &state)?;
            }
            let out_of_steps = train_config
                .max_steps
                .is_some_and(|m| state.global_step >= m);
            let mut out_of_time = train_config
                .max_seconds
                .is_some_and(|m| session_start.elapsed().as_secs_f64() >= m);
            if let (Some(group), Some(_)) = (replica, train_config.max_seconds) {
                // Rank 0's clock decides for all: replicas must stop at the same step.
                out_of_time = any_rank(group, leader && out_of_time, device)?;
            }
            if out_of_steps || out_of_time {
                stop_reason = if out_of_steps {
                    "max_steps"
                } else {
                    "max_seconds"
                }
                .to_string();
                drop(loader);
                final_val = validate(&model, &mut state, &varmap, &mut average)?;
                checkpoint(&optimizer, &average, &state)?;
                break 'epochs;
            }
        }
        drop(loader);
        if state.steps_per_epoch.is_none() && state.batch_in_epoch > 0 {
            state.steps_per_epoch = Some(state.batch_in_epoch);
            bar.set_length((state.batch_in_epoch * train_config.epochs) as u64);
        }
        let val = validate(&model, &mut state, &varmap, &mut average)?;
        let val_text = val
            .as_ref()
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
            state.epoch + 1,
            train_config.epochs,
            epoch_batches,
            epoch_loss / epoch_batches.max(1) as f64,
            epoch_start.elapsed().as_secs_f64(),
            val_text
        );
        if leader && bar.is_hidden() {
            eprintln!("{line}");
        } else if leader {
            bar.println(line);
        }
        final_val = val;
        state.epoch += 1;
        state.batch_in_epoch = 0;
        checkpoint(&optimizer, &average, &state)?;
    }
    bar.finish_and_clear();
    let session_seconds = session_start.elapsed().as_secs_f64();
    Ok(RunSummary {
        samples_per_second: (state.samples_seen - session_samples_start) as f64
            / session_seconds.max(1e-9),
        state,
        final_val,
        run_dir: run_dir.to_path_buf(),
        parameters,
        stop_reason,
    })
}
