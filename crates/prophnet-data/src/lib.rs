//! Argoverse 2 and Argoverse 1 motion-forecasting data for ProphNet: scenario parquet
//! and map JSON (AV2) and sequence CSV (AV1, map-free) loading, agent-centric featurization, batching into candle tensors, a cached
//! dataset over a split folder, and a synthetic scenario generator that writes the
//! exact AV2 on-disk format.
//!
//! Everything that touches parquet sits behind the default `parquet`
//! feature; no polars type appears in this crate's public API.

pub mod atomic;
#[cfg(feature = "tensors")]
pub mod batch;
pub mod behaviour;
pub mod cache;
pub mod config;
pub mod error;
pub mod features;
pub mod geometry;
pub mod map;
pub mod padded;
pub mod scenario;
pub mod skip;
pub mod test_support;
pub mod training_coverage;

#[cfg(feature = "parquet")]
pub mod av1;
#[cfg(feature = "parquet")]
pub mod av2_parquet;
#[cfg(feature = "parquet")]
pub mod dataset;
#[cfg(feature = "parquet")]
pub mod discovery;
#[cfg(feature = "parquet")]
pub mod synth;

#[cfg(feature = "tensors")]
pub use batch::Batch;
pub use config::{Dataset, FeatureConfig};
pub use error::{DataError, Result};
pub use features::{featurize_scenario, AgentSample, SampleMeta, TargetSelection};
pub use map::ArgoverseMap;
pub use scenario::{ObjectCategory, ObjectType, Scenario, Track, TrackState};
pub use training_coverage::TrainingCoverage;

#[cfg(feature = "parquet")]
pub use av2_parquet::load_scenario_parquet;
#[cfg(feature = "parquet")]
pub use discovery::{
    dataset_of, detect_dataset, discover_scenes, load_scene, scenario_files, Discovery, SceneFiles,
};
