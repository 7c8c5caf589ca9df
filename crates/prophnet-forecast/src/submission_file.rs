//! Submission files: the AV2 challenge parquet (written scenario by scenario, so a
//! whole split streams in bounded memory) or the same content as one JSON document
//! (`{scenario: {track: {probabilities, trajectories}}}`), chosen by the extension.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use prophnet_data::atomic::AtomicFile;
use prophnet_metrics::columnar::{read_parquet, SubmissionWriter};
use prophnet_metrics::{ScenarioPrediction, Submission, TrackPrediction};
use serde_json::json;

use crate::error::{invalid, io, Result};

/// The formats a submission file can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubmissionFormat {
    Parquet,
    Json,
}

impl SubmissionFormat {
    /// From the file's extension (`.parquet` or `.json`).
    pub fn of_path(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("parquet") => Ok(Self::Parquet),
            Some("json") => Ok(Self::Json),
            _ => Err(invalid(path, "a submission file ends in .parquet or .json")),
        }
    }
}

/// Where a forecast split's submission goes.
pub enum SubmissionSink {
    /// Written scenario by scenario; renamed into place by [`SubmissionSink::finish`].
    Parquet(Box<SubmissionWriter<AtomicFile>>),
    /// Assembled in memory, written by [`SubmissionSink::finish`].
    Json(PathBuf, Submission, usize),
}

impl SubmissionSink {
    /// A sink for `path` (its extension picks the format) of `horizon`-step trajectories.
    pub fn create(path: &Path, horizon: usize) -> Result<Self> {
        Ok(match SubmissionFormat::of_path(path)? {
            SubmissionFormat::Parquet => Self::Parquet(Box::new(parquet_writer(path, horizon)?)),
            SubmissionFormat::Json => {
                Self::Json(path.to_path_buf(), Submission::default(), horizon)
            }
        })
    }

    /// Adds one scenario's predictions.
    pub fn add(&mut self, scenario_id: &str, prediction: ScenarioPrediction) -> Result<()> {
        match self {
            Self::Parquet(writer) => writer.write_scenario(scenario_id, &prediction)?,
            Self::Json(_, submission, _) => {
                submission
                    .scenarios
                    .insert(scenario_id.to_string(), prediction);
            }
        }
        Ok(())
    }

    /// Completes the file (nothing is under the final name before this).
    pub fn finish(self) -> Result<()> {
        match self {
            Self::Parquet(writer) => {
                let path = writer_path(&writer);
                let file = writer.into_inner()?;
                file.commit().map_err(io(&path))
            }
            Self::Json(path, submission, horizon) => write_submission(&submission, &path, horizon),
        }
    }
}

/// A parquet submission writer into an atomic file at `path`.
fn parquet_writer(path: &Path, horizon: usize) -> Result<SubmissionWriter<AtomicFile>> {
    let file = AtomicFile::create(path).map_err(io(path))?;
    Ok(SubmissionWriter::to_writer(file, path, horizon)?)
}

/// The final path of a parquet sink's file.
fn writer_path(writer: &SubmissionWriter<AtomicFile>) -> PathBuf {
    writer.get_ref().path().to_path_buf()
}

/// Writes a whole submission (JSON or parquet, by extension), validated first, to a
/// temporary name renamed into place.
pub fn write_submission(submission: &Submission, out: &Path, horizon: usize) -> Result<()> {
    match SubmissionFormat::of_path(out)? {
        SubmissionFormat::Json => {
            submission
                .validate(horizon)
                .map_err(|e| invalid(out, format!("invalid submission: {e}")))?;
            let value: BTreeMap<&String, BTreeMap<&String, serde_json::Value>> = submission
                .scenarios
                .iter()
                .map(|(sid, s)| {
                    (
                        sid,
                        s.tracks
                            .iter()
                            .map(|(tid, t)| {
                                (
                                    tid,
                                    json!({"probabilities": t.probabilities, "trajectories": t.trajectories}),
                                )
                            })
                            .collect(),
                    )
                })
                .collect();
            let text = serde_json::to_string(&value).expect("a submission serializes");
            prophnet_data::atomic::write_atomic(out, text.as_bytes()).map_err(io(out))
        }
        SubmissionFormat::Parquet => {
            submission
                .validate(horizon)
                .map_err(|e| invalid(out, format!("invalid submission: {e}")))?;
            let mut writer = parquet_writer(out, horizon)?;
            for (scenario_id, scenario) in &submission.scenarios {
                writer.write_scenario(scenario_id, scenario)?;
            }
            writer.into_inner()?.commit().map_err(io(out))
        }
    }
}

/// Reads a submission (JSON or parquet) whose trajectories have `horizon` steps,
/// validated (probabilities in [0, 1] summing to 1 per scenario, no NaN).
pub fn read_submission(path: &Path, horizon: usize) -> Result<Submission> {
    match SubmissionFormat::of_path(path) {
        Ok(SubmissionFormat::Json) => {
            let text = std::fs::read_to_string(path).map_err(io(path))?;
            type Raw = BTreeMap<String, BTreeMap<String, RawTrack>>;
            #[derive(serde::Deserialize)]
            struct RawTrack {
                probabilities: Vec<f64>,
                trajectories: Vec<Vec<[f64; 2]>>,
            }
            let raw: Raw = serde_json::from_str(&text)
                .map_err(|e| invalid(path, format!("not a submission JSON: {e}")))?;
            let mut submission = Submission::default();
            for (sid, tracks) in raw {
                for (tid, t) in tracks {
                    submission.insert(
                        &sid,
                        &tid,
                        TrackPrediction {
                            trajectories: t.trajectories,
                            probabilities: t.probabilities,
                        },
                    );
                }
            }
            submission
                .validate(horizon)
                .map_err(|e| invalid(path, format!("invalid submission: {e}")))?;
            Ok(submission)
        }
        // Anything else is read as parquet (its reader says what is wrong).
        _ => Ok(read_parquet(path, horizon)?),
    }
}
