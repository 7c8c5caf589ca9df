//! The on-disk layout of model folders, defined once: a model folder holds
//! `config.json` + `model.safetensors` (and optionally `training_coverage.json`); an
//! ensemble folder holds `ensemble.json` and one model folder per member under
//! `members/`, taken in name order. A training run folder is itself a model folder
//! (its latest checkpoint), with its best one under `best/`.
//!
//! Plain `std` only: the crate's build script includes this file too (to embed the
//! default models), so the layout it embeds is the one the library loads.

use std::path::{Path, PathBuf};

/// A model's configuration (`ModelConfig` as JSON).
pub const CONFIG_FILE: &str = "config.json";
/// A model's weights.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// What a model's training targets covered (read by `predict` to warn about inputs
/// outside it).
pub const COVERAGE_FILE: &str = "training_coverage.json";
/// An ensemble folder's aggregation settings (`EnsembleConfig` as JSON).
pub const ENSEMBLE_FILE: &str = "ensemble.json";
/// The folder of an ensemble's members.
pub const MEMBERS_DIR: &str = "members";

/// What a folder holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelFolder {
    /// One model.
    Model(PathBuf),
    /// An ensemble: its `ensemble.json` and member folders (name order).
    Ensemble {
        settings: PathBuf,
        members: Vec<PathBuf>,
    },
}

/// Whether `dir` holds one model (`config.json` and `model.safetensors`).
pub fn is_model_folder(dir: &Path) -> bool {
    dir.join(CONFIG_FILE).is_file() && dir.join(WEIGHTS_FILE).is_file()
}

/// Whether `dir` is an ensemble folder (it has an `ensemble.json`).
pub fn is_ensemble_folder(dir: &Path) -> bool {
    dir.join(ENSEMBLE_FILE).is_file()
}

/// The member folders of an ensemble folder, in name order; every member must be a
/// model folder. Errors are sentences naming the folder.
pub fn ensemble_members(dir: &Path) -> Result<Vec<PathBuf>, String> {
    let members_dir = dir.join(MEMBERS_DIR);
    let entries = std::fs::read_dir(&members_dir).map_err(|error| {
        format!(
            "{}: an ensemble folder ({ENSEMBLE_FILE}) needs its members in {}/NAME/ ({error})",
            dir.display(),
            members_dir.display()
        )
    })?;
    let mut members: Vec<PathBuf> = entries
        .filter_map(|entry| entry.ok())
        .map(|entry| entry.path())
        .filter(|path| path.is_dir())
        .collect();
    members.sort();
    if members.is_empty() {
        return Err(format!(
            "{}: an ensemble with no members",
            members_dir.display()
        ));
    }
    if let Some(broken) = members.iter().find(|member| !is_model_folder(member)) {
        return Err(format!(
            "{}: an ensemble member needs {CONFIG_FILE} and {WEIGHTS_FILE}",
            broken.display()
        ));
    }
    Ok(members)
}

/// What `dir` holds: an ensemble folder, or a model folder. Anything else is an
/// error that says what was expected.
pub fn model_folder(dir: &Path) -> Result<ModelFolder, String> {
    if is_ensemble_folder(dir) {
        return Ok(ModelFolder::Ensemble {
            settings: dir.join(ENSEMBLE_FILE),
            members: ensemble_members(dir)?,
        });
    }
    if is_model_folder(dir) {
        return Ok(ModelFolder::Model(dir.to_path_buf()));
    }
    if !dir.exists() {
        return Err(format!("{}: no such checkpoint folder", dir.display()));
    }
    Err(format!(
        "{}: not a model folder (expected {CONFIG_FILE} and {WEIGHTS_FILE}, or {ENSEMBLE_FILE} and {MEMBERS_DIR}/)",
        dir.display()
    ))
}

/// `dir` when it holds one model (a run folder is its latest checkpoint); otherwise
/// an error saying why (missing, or not a model folder).
pub fn single_model_folder(dir: &Path) -> Result<PathBuf, String> {
    if is_model_folder(dir) {
        return Ok(dir.to_path_buf());
    }
    if !dir.exists() {
        return Err(format!("{}: no such checkpoint folder", dir.display()));
    }
    Err(format!(
        "{}: not a model folder (expected {CONFIG_FILE} and {WEIGHTS_FILE})",
        dir.display()
    ))
}
