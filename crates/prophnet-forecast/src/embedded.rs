//! The default models embedded at build time (`build.rs`): AV2 `fixtures/model`,
//! AV1 `fixtures/model-av1` (an ensemble), each with its training coverage.

use std::path::PathBuf;

use candle_core::Device;
use prophnet_data::Dataset;
use prophnet_model::checkpoint::{config_from_json, model_from_bytes};

use crate::error::{ForecastError, Result};
use crate::forecaster::{parse_coverage, parse_ensemble, Forecaster};

/// An embedded model: its members' config JSON and weights (one for a single
/// model), its `ensemble.json` and `training_coverage.json`.
struct EmbeddedModel {
    members: &'static [(&'static str, &'static [u8])],
    ensemble: Option<&'static str>,
    coverage: Option<&'static str>,
}

// const DEFAULT_AV2 / DEFAULT_AV1: Option<EmbeddedModel>.
include!(concat!(env!("OUT_DIR"), "/embedded_models.rs"));

/// What the embedded default models were trained on (shown by `predict`).
pub const DEFAULT_AV2_ORIGIN: &str = "the default AV2 model shipped in fixtures/model (small preset: the procedural model fine-tuned on traffic simulated on 11 real AV2 road networks and on 31 real tracks of the shared scenes, scripts/train-real-roads.sh)";
pub const DEFAULT_AV1_ORIGIN: &str = "the default AV1 model shipped in fixtures/model-av1 (av1-small preset, map-free, trained on 2,888 real Argoverse 1 sequences)";

/// Whether this build embeds a default model for `dataset`.
pub fn has_default_model(dataset: Dataset) -> bool {
    match dataset {
        Dataset::Av2 => DEFAULT_AV2.is_some(),
        Dataset::Av1 => DEFAULT_AV1.is_some(),
    }
}

/// The files of an embedded single model (not an ensemble).
#[derive(Debug, Clone, Copy)]
pub struct EmbeddedFiles {
    /// Its `config.json`.
    pub config_json: &'static str,
    /// Its `model.safetensors`.
    pub weights: &'static [u8],
    /// Its `training_coverage.json`, if it has one.
    pub coverage_json: Option<&'static str>,
    /// Where it came from, in words.
    pub origin: &'static str,
}

/// The embedded AV2 default model's files (`None` if this build has none); the AV1
/// default is an ensemble, whose members are exported one by one from their folders.
pub fn default_av2_files() -> Option<EmbeddedFiles> {
    let embedded = DEFAULT_AV2.as_ref()?;
    let [(config_json, weights)] = embedded.members else {
        return None;
    };
    Some(EmbeddedFiles {
        config_json,
        weights,
        coverage_json: embedded.coverage,
        origin: DEFAULT_AV2_ORIGIN,
    })
}

impl Forecaster {
    /// The default model of `dataset` embedded in this build (AV2: `fixtures/model`,
    /// AV1: `fixtures/model-av1`).
    pub fn default_model(dataset: Dataset, device: &Device) -> Result<Self> {
        default_model(dataset, device)
    }
}

/// The embedded default model of `dataset`.
fn default_model(dataset: Dataset, device: &Device) -> Result<Forecaster> {
    let (embedded, folder, origin) = match dataset {
        Dataset::Av2 => (DEFAULT_AV2, "fixtures/model", DEFAULT_AV2_ORIGIN),
        Dataset::Av1 => (DEFAULT_AV1, "fixtures/model-av1", DEFAULT_AV1_ORIGIN),
    };
    let Some(embedded) = embedded else {
        return Err(ForecastError::Request(format!(
            "this build has no default model for this dataset ({folder}/ was missing at build time); pass --checkpoint RUN_DIR"
        )));
    };
    let mut members = Vec::with_capacity(embedded.members.len());
    for (i, (config, weights)) in embedded.members.iter().enumerate() {
        let origin = PathBuf::from(format!("<embedded {folder} member {i}>"));
        let config = config_from_json(config, &origin)?;
        members.push(model_from_bytes(&config, weights, device, &origin)?);
    }
    let ensemble = embedded
        .ensemble
        .map(|text| {
            parse_ensemble(
                text,
                &PathBuf::from(format!("<embedded {folder}/ensemble.json>")),
            )
        })
        .transpose()?;
    let coverage = embedded
        .coverage
        .map(|text| parse_coverage(text, &PathBuf::from("<embedded training coverage>")))
        .transpose()?;
    Forecaster::from_models(members, ensemble, coverage, origin, device)
}
