//! Typed errors of training.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] prophnet_data::DataError),
    #[error(transparent)]
    Checkpoint(#[from] prophnet_model::CheckpointError),
    #[error("model: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Metrics(#[from] prophnet_metrics::MetricsError),
    #[error(transparent)]
    Forecast(#[from] prophnet_forecast::ForecastError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Run { path: PathBuf, message: String },
    #[error("{0}")]
    Config(String),
}

pub(crate) fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}
