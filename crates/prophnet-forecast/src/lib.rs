//! Forecasting with ProphNet from Rust: what `prophnet-cli predict`, `evaluate` and
//! training's validation run, as a library for an onboard stack, a simulator or an
//! evaluation script.
//!
//! - [`Forecaster`]: load the embedded default model ([`Forecaster::default_model`]),
//!   a model or ensemble folder ([`Forecaster::load`]), or a baseline by name
//!   ([`Forecaster::open`]); forecast featurized samples
//!   ([`Forecaster::forecast_samples`], agent frame), one scene
//!   ([`Forecaster::forecast_scenario`], [`Forecaster::forecast_scene`], map frame), or
//!   stream a whole split ([`Forecaster::forecast_split`]) into a submission
//!   ([`SubmissionSink`]);
//! - [`score_submission`]: a submission against the ground truth of a folder of
//!   scenes (single- or multi-agent benchmark), through
//!   [`prophnet_metrics::score::SubmissionScorer`];
//! - [`layout`]: the model and ensemble folder layout, defined once (the build
//!   script embeds the default models with it).
//!
//! # Example
//! Forecast the focal agent of a scene with the shipped model:
//! ```no_run
//! use prophnet_forecast::Forecaster;
//! let device = candle_core::Device::Cpu;
//! let forecaster = Forecaster::default_model(prophnet_data::Dataset::Av2, &device)?;
//! let forecast = forecaster.forecast_scene(std::path::Path::new("scene_folder/"))?;
//! for track in &forecast.tracks {
//!     for (trajectory, p) in track.map_frame.trajectories.iter().zip(&track.map_frame.probabilities) {
//!         println!("{}: p = {p:.3}, ends at {:?}", track.track_id, trajectory.last());
//!     }
//! }
//! # Ok::<(), prophnet_forecast::ForecastError>(())
//! ```
//! `examples/forecast_scene.rs` is the same as a program
//! (`cargo run --release -p prophnet-forecast --example forecast_scene -- SCENE`).

pub mod embedded;
pub mod error;
pub mod evaluate;
pub mod forecaster;
pub mod layout;
pub mod progress;
pub mod scene;
pub mod score;
pub mod split;
pub mod submission_file;

pub use error::{ForecastError, Result};
pub use forecaster::{predict_samples, Baseline, Forecaster};
pub use scene::{ScenarioForecast, TrackForecast};
pub use score::score_submission;
pub use split::{SceneResult, SplitOptions, SplitReport};
pub use submission_file::{read_submission, write_submission, SubmissionSink};
