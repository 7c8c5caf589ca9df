//! Checkpoints that cannot tear. A checkpoint is a folder of its own,
//! `checkpoints/NNNNNN/` (a save counter), holding the weights, the optimizer state,
//! the weight average, the trainer state and a `manifest.json` with the step and a
//! fingerprint of every file. It is written under a temporary name, synced and renamed
//! whole; then `checkpoint.json` in the run folder — the one file resume reads first —
//! is pointed at it (atomically). A kill at any point leaves the pointer at the last
//! complete checkpoint, so a resumed run redoes the steps since then exactly as the
//! uninterrupted run did them. Resume checks every file against the manifest and
//! refuses, naming the file, a checkpoint that was altered or mixed by hand.
//!
//! The run folder keeps its top-level `config.json`, `model.safetensors` and
//! `trainer_state.json` (hard links to the latest checkpoint's, refreshed after the
//! pointer) so it stays a model folder `predict --checkpoint` reads. A run folder of
//! older code (top-level files only, no `checkpoint.json`) still resumes from them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_nn::VarMap;
use prophnet_data::config::fnv1a;
use prophnet_model::checkpoint::{write_atomic, write_safetensors, CONFIG_FILE, WEIGHTS_FILE};
use prophnet_model::{ModelConfig, ProphNet};
use serde::{Deserialize, Serialize};

use crate::average::WeightAverage;
use crate::error::{io, TrainError};
use crate::optimizer::Adam;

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

/// The run folder's pointer to its latest complete checkpoint.
pub const POINTER_FILE: &str = "checkpoint.json";
/// The folder of the checkpoints.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// A checkpoint's list of its files and their fingerprints.
pub const MANIFEST_FILE: &str = "manifest.json";

/// `checkpoint.json`: which checkpoint is the latest complete one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pointer {
    /// The checkpoint folder, relative to the run folder.
    pub folder: String,
    /// Its save number (the next checkpoint is number + 1).
    pub number: u64,
    /// The global step it holds.
    pub step: usize,
}

/// `manifest.json`: a checkpoint's step and the FNV-1a fingerprint of each file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub step: usize,
    pub files: BTreeMap<String, String>,
}

/// Where resume reads a run from.
pub enum Saved {
    /// A checkpoint folder whose files match its manifest.
    Checkpoint(PathBuf),
    /// A run folder of older code: its top-level files (not checkable).
    Legacy(PathBuf),
}

fn fingerprint(bytes: &[u8]) -> String {
    format!("{:016x}", fnv1a(bytes))
}

/// The pointer of `run_dir`, when it has one.
pub fn read_pointer(run_dir: &Path) -> Result<Option<Pointer>, TrainError> {
    let path = run_dir.join(POINTER_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| TrainError::Run {
                path,
                message: format!("not a checkpoint pointer: {e}"),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&path)(e)),
    }
}

/// Whether `run_dir` holds a run (a checkpoint, or an older run's state file).
pub fn holds_run(run_dir: &Path) -> bool {
    run_dir.join(POINTER_FILE).is_file() || run_dir.join(STATE_FILE).is_file()
}

/// Where to resume `run_dir` from: the latest checkpoint, verified against its
/// manifest (a mismatch is an error naming the file), or an older run's top level.
pub fn locate(run_dir: &Path) -> Result<Saved, TrainError> {
    let Some(pointer) = read_pointer(run_dir)? else {
        return Ok(Saved::Legacy(run_dir.to_path_buf()));
    };
    let folder = run_dir.join(&pointer.folder);
    let manifest_path = folder.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&manifest_path).map_err(io(&manifest_path))?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| TrainError::Run {
        path: manifest_path.clone(),
        message: format!("not a checkpoint manifest: {e}"),
    })?;
    if manifest.step != pointer.step {
        return Err(TrainError::Run {
            path: manifest_path,
            message: format!(
                "the checkpoint holds step {} but {POINTER_FILE} says step {}: a checkpoint mixed by hand; restore the run folder or start a new run",
                manifest.step, pointer.step
            ),
        });
    }
    for (name, expected) in &manifest.files {
        let path = folder.join(name);
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        if &fingerprint(&bytes) != expected {
            return Err(TrainError::Run {
                path,
                message: format!(
                    "does not belong to the checkpoint of step {} (its fingerprint is not the one {MANIFEST_FILE} recorded): the checkpoint was altered or mixed by hand; restore it or start a new run",
                    manifest.step
                ),
            });
        }
    }
    Ok(Saved::Checkpoint(folder))
}

/// Removes what a killed checkpoint write left: temporary checkpoint folders, and
/// complete ones the pointer never reached.
pub fn remove_unfinished(run_dir: &Path) {
    let dir = run_dir.join(CHECKPOINTS_DIR);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    let current = read_pointer(run_dir).ok().flatten();
    for entry in entries.filter_map(|e| e.ok()) {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.contains(".tmp") {
            let _ = std::fs::remove_dir_all(entry.path());
        } else if let (Some(pointer), Ok(number)) = (&current, name.parse::<u64>()) {
            if number > pointer.number {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
    }
}

/// What one checkpoint holds.
pub struct Contents<'a> {
    pub config: &'a ModelConfig,
    pub varmap: &'a VarMap,
    pub model: &'a ProphNet,
    pub optimizer: &'a Adam,
    pub average: Option<&'a WeightAverage>,
    pub state: &'a TrainerState,
}

/// Saves a checkpoint of `run_dir` all-or-nothing (see the module docs).
pub fn save(run_dir: &Path, contents: Contents<'_>) -> Result<(), TrainError> {
    let previous = read_pointer(run_dir)?;
    let number = previous.as_ref().map_or(0, |p| p.number + 1);
    let checkpoints = run_dir.join(CHECKPOINTS_DIR);
    std::fs::create_dir_all(&checkpoints).map_err(io(&checkpoints))?;
    let name = format!("{number:06}");
    let temp = checkpoints.join(format!(".{name}.tmp{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&temp);
    std::fs::create_dir_all(&temp).map_err(io(&temp))?;
    let written = write_files(&temp, &contents);
    if let Err(error) = written {
        let _ = std::fs::remove_dir_all(&temp);
        return Err(error);
    }
    let folder = checkpoints.join(&name);
    let _ = std::fs::remove_dir_all(&folder);
    std::fs::rename(&temp, &folder).map_err(|e| {
        let _ = std::fs::remove_dir_all(&temp);
        io(&folder)(e)
    })?;
    prophnet_data::atomic::sync_parent(&folder);
    // The commit point: from here on resume reads this checkpoint.
    let pointer = Pointer {
        folder: format!("{CHECKPOINTS_DIR}/{name}"),
        number,
        step: contents.state.global_step,
    };
    let json = serde_json::to_string_pretty(&pointer).expect("a pointer serializes");
    write_atomic(&run_dir.join(POINTER_FILE), json.as_bytes())?;
    // The run folder stays a model folder of the latest weights.
    for file in [CONFIG_FILE, WEIGHTS_FILE, STATE_FILE] {
        publish(&folder.join(file), &run_dir.join(file))?;
    }
    // An older run's top-level optimizer files would be stale now.
    for file in [OPTIMIZER_FILE, AVERAGE_FILE] {
        let _ = std::fs::remove_file(run_dir.join(file));
    }
    // Keep this checkpoint and the one before it.
    if let Some(previous) = previous {
        let keep = previous.number;
        if let Ok(entries) = std::fs::read_dir(&checkpoints) {
            for entry in entries.filter_map(|e| e.ok()) {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.parse::<u64>().is_ok_and(|n| n < keep) {
                    let _ = std::fs::remove_dir_all(entry.path());
                }
            }
        }
    }
    Ok(())
}

/// Writes a checkpoint's files and manifest into `folder`.
fn write_files(folder: &Path, contents: &Contents<'_>) -> Result<(), TrainError> {
    prophnet_model::save_model(
        folder,
        contents.config,
        contents.varmap,
        contents.model.hydra_subsets(),
    )?;
    write_safetensors(
        &folder.join(OPTIMIZER_FILE),
        &contents.optimizer.state_tensors(),
    )?;
    if let Some(average) = contents.average {
        write_safetensors(&folder.join(AVERAGE_FILE), &average.state_tensors()?)?;
    }
    let state = serde_json::to_string_pretty(contents.state).expect("state serializes");
    write_atomic(&folder.join(STATE_FILE), state.as_bytes())?;
    let mut files = BTreeMap::new();
    for name in [
        CONFIG_FILE,
        WEIGHTS_FILE,
        OPTIMIZER_FILE,
        AVERAGE_FILE,
        STATE_FILE,
    ] {
        let path = folder.join(name);
        match std::fs::read(&path) {
            Ok(bytes) => {
                files.insert(name.to_string(), fingerprint(&bytes));
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io(&path)(e)),
        }
    }
    let manifest = Manifest {
        step: contents.state.global_step,
        files,
    };
    let json = serde_json::to_string_pretty(&manifest).expect("a manifest serializes");
    write_atomic(&folder.join(MANIFEST_FILE), json.as_bytes())?;
    Ok(())
}

/// Puts `source` at `target` atomically: a hard link renamed into place (no bytes
/// written), or a copy where the file system has no hard links.
fn publish(source: &Path, target: &Path) -> Result<(), TrainError> {
    let temp = prophnet_data::atomic::temp_path(target);
    let linked = std::fs::hard_link(source, &temp).and_then(|()| std::fs::rename(&temp, target));
    if linked.is_ok() {
        return Ok(());
    }
    let _ = std::fs::remove_file(&temp);
    let bytes = std::fs::read(source).map_err(io(source))?;
    write_atomic(target, &bytes)?;
    Ok(())
}
