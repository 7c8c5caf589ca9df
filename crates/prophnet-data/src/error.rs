//! Typed errors of the data crate. Every error names the file it concerns.

use std::path::PathBuf;

/// Errors raised while loading, featurizing or caching AV2 data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a readable parquet file: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("{path}: column `{column}`: {message}")]
    Column {
        path: PathBuf,
        column: String,
        message: String,
    },
    #[error("{path}: invalid map JSON: {message}")]
    MapJson { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    InvalidScenario { path: PathBuf, message: String },
    #[error("{path}: its map {map} does not exist (a scene's map is the `log_map_archive_<id>.json` of its own id)")]
    MissingMap { path: PathBuf, map: PathBuf },
    #[error("{path}: no scenario parquet (`scenario_*.parquet`) found")]
    NoScenario { path: PathBuf },
    #[error("{path}: cache file is invalid: {message}")]
    Cache { path: PathBuf, message: String },
    #[cfg(feature = "tensors")]
    #[error("batching: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error("{0}")]
    Other(String),
}

impl DataError {
    /// A short category for summaries of skipped scenes ("unreadable parquet",
    /// "missing map", ...).
    pub fn kind(&self) -> &'static str {
        match self {
            DataError::Io { .. } => "unreadable file",
            DataError::Parquet { .. } => "unreadable parquet",
            DataError::Column { .. } => "bad column value",
            DataError::MapJson { .. } => "invalid map",
            DataError::InvalidScenario { .. } => "invalid scenario",
            DataError::MissingMap { .. } => "missing map",
            DataError::NoScenario { .. } => "no scenario",
            DataError::Cache { .. } => "corrupt cache",
            #[cfg(feature = "tensors")]
            DataError::Tensor(_) => "batching",
            DataError::Other(_) => "other",
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }
    #[cfg_attr(not(feature = "parquet"), allow(dead_code))]
    pub(crate) fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DataError::InvalidScenario {
            path: path.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, DataError>;
