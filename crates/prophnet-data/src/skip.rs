//! Skip-and-report for folder-level work: on a dataset of ≈200,000 scenes one bad
//! file must not sink a run. A bad scene is passed over with one warning line and
//! recorded here; the run ends with a summary by reason and writes the list of
//! skipped files with their errors beside its output. Strict mode (`--strict`)
//! makes the first bad scene fatal instead.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::DataError;

/// What to do with a bad scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnBadScene {
    /// Warn, record and go on (default).
    #[default]
    Skip,
    /// Fail on the first bad scene.
    Fail,
}

impl OnBadScene {
    pub fn strict(strict: bool) -> Self {
        if strict {
            OnBadScene::Fail
        } else {
            OnBadScene::Skip
        }
    }
}

/// One scene that was passed over.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SkippedScene {
    /// The scenario parquet.
    pub file: PathBuf,
    /// Category ([`DataError::kind`]).
    pub reason: String,
    /// The whole error message.
    pub error: String,
}

/// The scenes skipped by one run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SkipLog {
    pub scenes: Vec<SkippedScene>,
}

impl SkipLog {
    /// Records a bad scene (printing its one warning line), or returns the error in
    /// strict mode.
    pub fn record(
        &mut self,
        file: &Path,
        error: DataError,
        mode: OnBadScene,
    ) -> Result<(), DataError> {
        if mode == OnBadScene::Fail {
            return Err(error);
        }
        // Errors name their file; name it once.
        let message = error.to_string();
        if message.contains(&file.display().to_string()) {
            eprintln!("warning: skipped {message}");
        } else {
            eprintln!("warning: skipped {}: {message}", file.display());
        }
        self.scenes.push(SkippedScene {
            file: file.to_path_buf(),
            reason: error.kind().to_string(),
            error: message,
        });
        Ok(())
    }

    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }

    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    pub fn extend(&mut self, other: SkipLog) {
        self.scenes.extend(other.scenes);
    }

    /// `3 skipped (2 missing map, 1 unreadable parquet)`, or `none skipped`.
    pub fn summary(&self) -> String {
        if self.scenes.is_empty() {
            return "none skipped".into();
        }
        let mut by_reason: BTreeMap<&str, usize> = BTreeMap::new();
        for scene in &self.scenes {
            *by_reason.entry(scene.reason.as_str()).or_default() += 1;
        }
        let reasons: Vec<String> = by_reason
            .iter()
            .map(|(reason, n)| format!("{n} {reason}"))
            .collect();
        format!("{} skipped ({})", self.scenes.len(), reasons.join(", "))
    }

    /// Writes the list as JSON lines (`{"file", "reason", "error"}`) to `path`
    /// (atomically); writes nothing when no scene was skipped.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        if self.scenes.is_empty() {
            return Ok(());
        }
        let mut text = String::new();
        for scene in &self.scenes {
            text.push_str(&serde_json::to_string(scene).expect("a skipped scene serializes"));
            text.push('\n');
        }
        crate::atomic::write_atomic(path, text.as_bytes())
    }
}

/// The skip list beside an output file: `out.parquet` → `out.parquet.skipped.jsonl`.
pub fn skip_list_beside(output: &Path) -> PathBuf {
    let mut name = output.file_name().unwrap_or_default().to_os_string();
    name.push(".skipped.jsonl");
    output.with_file_name(name)
}
