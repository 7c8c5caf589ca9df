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
//!
//! # Examples
//! One agent, two modes over a 3-step horizon (map frame, metres):
//! ```
//! use prophnet_metrics::agent_metrics;
//! let truth = [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]];
//! let near = vec![[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]]; // 1 m off at the end
//! let far = vec![[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]; // 3 m off at the end
//! let m6 = agent_metrics(&[near.clone(), far.clone()], &[0.25, 0.75], &truth, 6, "agent").unwrap();
//! assert_eq!(m6.min_fde, 1.0); // j* = the near mode
//! assert!((m6.min_ade - 1.0 / 3.0).abs() < 1e-12);
//! assert!(!m6.miss); // 1 m ≤ 2 m
//! assert!((m6.brier_min_fde - (1.0 + 0.75f64.powi(2))).abs() < 1e-12);
//! // k = 1 keeps only the most probable mode (far), renormalised to p = 1.
//! let m1 = agent_metrics(&[near, far], &[0.25, 0.75], &truth, 1, "agent").unwrap();
//! assert_eq!((m1.min_fde, m1.miss, m1.brier_min_fde), (3.0, true, 3.0));
//! ```
//!
//! A dataset: accumulate agents, then read the means at k = 1 and 6:
//! ```
//! use prophnet_metrics::MetricsAccumulator;
//! let mut dataset = MetricsAccumulator::new(&[1, 6]);
//! for offset in [0.5, 2.5] {
//!     let truth: Vec<[f64; 2]> = (1..=60).map(|i| [i as f64, 0.0]).collect();
//!     let guess: Vec<[f64; 2]> = truth.iter().map(|p| [p[0], offset]).collect();
//!     dataset.update(&[guess], &[1.0], &truth, "scenario").unwrap();
//! }
//! let metrics = dataset.compute();
//! assert_eq!(metrics.count, 2);
//! let at6 = metrics.by_k[&6];
//! assert!((at6.min_fde - 1.5).abs() < 1e-12);
//! assert_eq!(at6.miss_rate, 0.5); // 2.5 m > 2 m misses, 0.5 m does not
//! ```
//!
//! Submission files (the AV2 challenge parquet), written and read back:
//! ```
//! use prophnet_metrics::columnar::{read_parquet, write_parquet};
//! use prophnet_metrics::{Submission, TrackPrediction};
//! let mut submission = Submission::default();
//! let straight: Vec<[f64; 2]> = (1..=60).map(|i| [i as f64, 0.0]).collect();
//! submission.insert("scenario-1", "focal", TrackPrediction {
//!     trajectories: vec![straight],
//!     probabilities: vec![1.0],
//! });
//! let dir = std::env::temp_dir().join(format!("prophnet-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("submission.parquet");
//! write_parquet(&submission, &path, 60).unwrap();
//! assert_eq!(read_parquet(&path, 60).unwrap(), submission);
//! # std::fs::remove_dir_all(&dir).unwrap();
//! ```
//!
//! A whole evaluation script over a folder of scenes is
//! `examples/evaluate_submission.rs` (`cargo run -p prophnet-metrics --example
//! evaluate_submission -- SUBMISSION.parquet SCENES_DIR`).

pub mod accumulate;
pub mod agent;
pub mod error;
pub mod joint;
pub mod score;
pub mod submission;

#[cfg(feature = "arrow")]
pub mod columnar;

pub use accumulate::{DatasetMetrics, MetricsAccumulator, MetricsAtK};
pub use agent::{agent_metrics, mean_second_difference, AgentMetrics, MISS_THRESHOLD_M};
pub use error::MetricsError;
pub use joint::{joint_metrics, JointAccumulator, JointMetrics};
pub use submission::{ScenarioPrediction, Submission, TrackPrediction};
