//! Training ProphNet: Adam with the paper's step schedule (or warm-up + cosine),
//! gradient-norm clipping, random dropping of relation and road elements, data
//! loading overlapped with compute, an optional weight average, per-epoch validation through prophnet-forecast,
//! JSONL logs, atomic checkpoints and exact resume.

pub mod average;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod loader;
pub mod optimizer;
pub mod parallel;
pub mod run;
pub mod step;

pub use config::{LrSchedule, TrainConfig};
pub use error::TrainError;
pub use run::{train, RunSummary, TrainData};
pub use step::{train_step, train_step_synced, GradientSync, StepStats, StepTimes};
