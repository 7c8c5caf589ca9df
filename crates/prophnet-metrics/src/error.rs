//! Typed errors of the metrics crate.

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MetricsError {
    #[error("{context}: {message}")]
    Invalid { context: String, message: String },
    #[error("{path}: {message}")]
    File { path: String, message: String },
    /// Scenarios without a prediction, or predictions without a scenario.
    #[error("{message}")]
    Incomplete { message: String },
    /// No scenario could be scored (none has ground truth over the horizon).
    #[error("{message}")]
    NothingScored { message: String },
}

impl MetricsError {
    pub fn invalid(context: impl Into<String>, message: impl Into<String>) -> Self {
        MetricsError::Invalid {
            context: context.into(),
            message: message.into(),
        }
    }
}
