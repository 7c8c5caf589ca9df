//! Typed errors of the forecasting library.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ForecastError {
    #[error(transparent)]
    Data(#[from] prophnet_data::DataError),
    #[error(transparent)]
    Checkpoint(#[from] prophnet_model::CheckpointError),
    #[error("model: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Metrics(#[from] prophnet_metrics::MetricsError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A model folder, ensemble or file that cannot be used as it is.
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    /// A request that cannot be served (an unknown model name, a model made for
    /// another dataset, a missing training split for the nearest-neighbour baseline).
    #[error("{0}")]
    Request(String),
}

pub type Result<T, E = ForecastError> = std::result::Result<T, E>;

pub(crate) fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> ForecastError + '_ {
    move |source| ForecastError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> ForecastError {
    ForecastError::Invalid {
        path: path.into(),
        message: message.into(),
    }
}
