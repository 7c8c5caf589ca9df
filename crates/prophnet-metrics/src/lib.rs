//! Official Argoverse 2 motion-forecasting metrics (SPEC "Evaluation") and the AV2
//! challenge submission file.
//!
//! The core ([`agent`], [`accumulate`], [`joint`], [`submission`]) works on plain
//! Rust slices and has no heavy dependency; the `arrow` feature (default) adds the
//! columnar interface ([`columnar`]: a RecordBatch in the submission schema) and
//! parquet submission files.
//!
//! Exact semantics: keep the k most probable trajectories (stable sort, descending),
//! renormalise their probabilities to sum to 1; j* = the kept trajectory with the
//! smallest FDE (first on ties); minFDE_k = FDE(j*); minADE_k = ADE(j*) (not the
//! smallest ADE — that one is `min_ade_best`); MR_k = FDE(j*) > 2.0 m (strict);
//! brier-minFDE_k = FDE(j*) + (1 − p_j*)². All arithmetic is in f64.

pub mod accumulate;
pub mod agent;
pub mod error;
pub mod joint;
pub mod submission;

#[cfg(feature = "arrow")]
pub mod columnar;

pub use accumulate::{DatasetMetrics, MetricsAccumulator, MetricsAtK};
pub use agent::{agent_metrics, AgentMetrics, MISS_THRESHOLD_M};
pub use error::MetricsError;
pub use joint::{joint_metrics, JointAccumulator, JointMetrics};
pub use submission::{ScenarioPrediction, Submission, TrackPrediction};
