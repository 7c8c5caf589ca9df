//! Which forecaster `predict`, `evaluate` and `bench` use: a checkpoint folder, the
//! default model of the data's dataset embedded in the binary (AV2: `fixtures/model`,
//! AV1: `fixtures/model-av1`), or a baseline — all through one path.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::{AgentSample, Dataset, FeatureConfig, TargetSelection, TrainingCoverage};
use prophnet_model::baselines::{constant_velocity, lane_following, NearestNeighbors};
use prophnet_model::checkpoint::{config_from_json, load_model, model_from_bytes};
use prophnet_model::{AgentPrediction, ProphNet};

/// The embedded default models (config JSON, weights), when their folders existed at
/// build time.
#[cfg(default_model)]
const DEFAULT_AV2: Option<(&str, &[u8])> = Some((
    include_str!("../../../fixtures/model/config.json"),
    include_bytes!("../../../fixtures/model/model.safetensors"),
));
#[cfg(not(default_model))]
const DEFAULT_AV2: Option<(&str, &[u8])> = None;
#[cfg(default_model_av1)]
const DEFAULT_AV1: Option<(&str, &[u8])> = Some((
    include_str!("../../../fixtures/model-av1/config.json"),
    include_bytes!("../../../fixtures/model-av1/model.safetensors"),
));
#[cfg(not(default_model_av1))]
const DEFAULT_AV1: Option<(&str, &[u8])> = None;
/// Their training coverage (`training_coverage.json`), when it existed at build time.
#[cfg(default_model_coverage)]
const DEFAULT_AV2_COVERAGE: Option<&str> = Some(include_str!(
    "../../../fixtures/model/training_coverage.json"
));
#[cfg(not(default_model_coverage))]
const DEFAULT_AV2_COVERAGE: Option<&str> = None;
#[cfg(default_model_av1_coverage)]
const DEFAULT_AV1_COVERAGE: Option<&str> = Some(include_str!(
    "../../../fixtures/model-av1/training_coverage.json"
));
#[cfg(not(default_model_av1_coverage))]
const DEFAULT_AV1_COVERAGE: Option<&str> = None;

use prophnet_data::coverage::COVERAGE_FILE;

/// Parses a training coverage file; errors name it.
fn parse_coverage(text: &str, what: &str) -> Result<TrainingCoverage> {
    serde_json::from_str(text)
        .with_context(|| format!("{what} is not a valid training coverage file"))
}

/// What the embedded default models were trained on (shown by `predict`).
pub const DEFAULT_AV2_ORIGIN: &str = "the default AV2 model shipped in fixtures/model (small preset, trained on synthetic AV2-format scenes by `cargo xtask train`)";
pub const DEFAULT_AV1_ORIGIN: &str = "the default AV1 model shipped in fixtures/model-av1 (av1-small preset, map-free, trained on 2,888 real Argoverse 1 sequences)";

/// A forecaster.
pub enum Forecaster {
    ProphNet {
        model: Box<ProphNet>,
        source: String,
        /// What its training targets covered, when the model has a coverage file.
        coverage: Option<TrainingCoverage>,
    },
    ConstantVelocity {
        features: FeatureConfig,
    },
    LaneFollowing {
        features: FeatureConfig,
        modes: usize,
    },
    NearestNeighbor {
        features: FeatureConfig,
        index: Box<NearestNeighbors>,
        source: String,
    },
}

/// An embedded default model; `folder` names it in errors.
fn embedded_model(
    embedded: Option<(&str, &[u8])>,
    folder: &str,
    device: &Device,
) -> Result<ProphNet> {
    let Some((config, weights)) = embedded else {
        bail!("this build has no default model for this dataset ({folder}/ was missing at build time); pass --checkpoint RUN_DIR")
    };
    let origin = PathBuf::from(format!("<embedded {folder}>"));
    let config = config_from_json(config, &origin)?;
    Ok(model_from_bytes(&config, weights, device, &origin)?)
}

/// The default model for `dataset` and where it came from.
pub fn default_model_for(dataset: Dataset, device: &Device) -> Result<(ProphNet, &'static str)> {
    match dataset {
        Dataset::Av2 => Ok((
            embedded_model(DEFAULT_AV2, "fixtures/model", device)?,
            DEFAULT_AV2_ORIGIN,
        )),
        Dataset::Av1 => Ok((
            embedded_model(DEFAULT_AV1, "fixtures/model-av1", device)?,
            DEFAULT_AV1_ORIGIN,
        )),
    }
}

/// The Argoverse nearest-neighbour index over the focal tracks of a training split
/// (every sequence whose AGENT is observed at all T + H steps).
pub fn nearest_neighbor_index(
    train: &Path,
    features: &FeatureConfig,
    modes: usize,
) -> Result<NearestNeighbors> {
    let dataset = SplitDataset::open(train, features.clone(), TargetSelection::Focal, None)
        .with_context(|| format!("cannot index the training split {}", train.display()))?;
    let bar = crate::scene::progress_bar(dataset.len(), "nearest-neighbour index");
    let mut index = NearestNeighbors::new(modes);
    let mut unreadable = 0usize;
    for i in 0..dataset.len() {
        match dataset.load_scene(i) {
            Ok((samples, _)) => {
                for sample in &samples {
                    index.add(sample);
                }
            }
            Err(error) => {
                unreadable += 1;
                eprintln!("warning: nearest-neighbour index: {error}; skipped");
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if index.is_empty() {
        bail!(
            "{}: no training trajectory observed at all {} + {} steps; the nearest-neighbour baseline has nothing to look up",
            train.display(),
            features.history_steps,
            features.future_steps
        );
    }
    eprintln!(
        "nearest-neighbour index: {} training trajectories from {} sequences ({unreadable} unreadable)",
        index.len(),
        dataset.len()
    );
    Ok(index)
}

impl Forecaster {
    /// `kind`: prophnet | constant-velocity | lane-following | nearest-neighbor, for
    /// data of `dataset`. Without a checkpoint ProphNet is the dataset's default
    /// model; a checkpoint made for another dataset is refused (a T or H the data
    /// cannot hold is refused per scene by featurization).
    /// `train_data` is the training split the nearest-neighbour baseline looks up.
    pub fn open(
        kind: &str,
        checkpoint: Option<&Path>,
        dataset: Dataset,
        train_data: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let features = FeatureConfig::for_dataset(dataset);
        match kind {
            "prophnet" => {
                let (model, source, coverage) = match checkpoint {
                    Some(dir) => {
                        let dir = resolve_checkpoint(dir)?;
                        let model = load_model(&dir, device).with_context(|| {
                            format!("cannot load the checkpoint {}", dir.display())
                        })?;
                        let path = dir.join(COVERAGE_FILE);
                        let coverage = match std::fs::read_to_string(&path) {
                            Ok(text) => Some(parse_coverage(&text, &path.display().to_string())?),
                            Err(error) if error.kind() == std::io::ErrorKind::NotFound => None,
                            Err(error) => {
                                return Err(error)
                                    .with_context(|| format!("cannot read {}", path.display()))
                            }
                        };
                        (model, format!("checkpoint {}", dir.display()), coverage)
                    }
                    None => {
                        let (model, origin) = default_model_for(dataset, device)?;
                        let embedded = match dataset {
                            Dataset::Av2 => DEFAULT_AV2_COVERAGE,
                            Dataset::Av1 => DEFAULT_AV1_COVERAGE,
                        };
                        let coverage = embedded
                            .map(|text| parse_coverage(text, "the embedded training coverage"))
                            .transpose()?;
                        (model, origin.to_string(), coverage)
                    }
                };
                check_model_fits(&model, dataset, &source)?;
                Ok(Forecaster::ProphNet {
                    model: Box::new(model),
                    source,
                    coverage,
                })
            }
            "constant-velocity" => Ok(Forecaster::ConstantVelocity { features }),
            "lane-following" => Ok(Forecaster::LaneFollowing { features, modes: 6 }),
            "nearest-neighbor" | "nearest-neighbour" | "nn" => {
                let train = train_data.context(
                    "the nearest-neighbour baseline needs the training split to look up: pass --train-data DIR",
                )?;
                let index = nearest_neighbor_index(train, &features, 6)?;
                Ok(Forecaster::NearestNeighbor {
                    features,
                    index: Box::new(index),
                    source: train.display().to_string(),
                })
            }
            other => bail!(
                "unknown model `{other}` (expected prophnet, constant-velocity, lane-following or nearest-neighbor)"
            ),
        }
    }

    pub fn describe(&self) -> String {
        match self {
            Forecaster::ProphNet {
                model,
                source,
                coverage,
            } => format!(
                "ProphNet ({source}; D={}, K={}, M={}, N={}){}",
                model.config.d_model,
                model.config.num_proposals,
                model.config.num_modes,
                model.config.num_hydra_heads,
                match coverage {
                    Some(c) => format!(
                        "; trained on {} targets from {} ({}, up to {:.1} m/s at t0)",
                        c.samples,
                        c.source,
                        c.target_types
                            .iter()
                            .map(|(kind, count)| format!("{count} {kind}"))
                            .collect::<Vec<_>>()
                            .join(", "),
                        c.max_speed
                    ),
                    None => format!(
                        "; no {COVERAGE_FILE}: inputs are not checked against its training data"
                    ),
                }
            ),
            Forecaster::ConstantVelocity { .. } => "constant-velocity baseline".into(),
            Forecaster::LaneFollowing { .. } => "lane-following baseline".into(),
            Forecaster::NearestNeighbor { index, source, .. } => format!(
                "nearest-neighbour baseline ({} training trajectories of {source})",
                index.len()
            ),
        }
    }

    /// What the model's training targets covered (ProphNet with a coverage file).
    pub fn coverage(&self) -> Option<&TrainingCoverage> {
        match self {
            Forecaster::ProphNet { coverage, .. } => coverage.as_ref(),
            _ => None,
        }
    }

    /// The featurization settings the forecaster expects.
    pub fn features(&self) -> FeatureConfig {
        match self {
            Forecaster::ProphNet { model, .. } => model.config.features.clone(),
            Forecaster::ConstantVelocity { features }
            | Forecaster::LaneFollowing { features, .. }
            | Forecaster::NearestNeighbor { features, .. } => features.clone(),
        }
    }

    /// Predictions (agent frame) for samples, in batches.
    pub fn predict(
        &self,
        samples: &[AgentSample],
        batch_size: usize,
        device: &Device,
    ) -> Result<Vec<AgentPrediction>> {
        match self {
            Forecaster::ProphNet { model, .. } => Ok(prophnet_train::predictions_for_samples(
                model, samples, batch_size, device,
            )?),
            Forecaster::ConstantVelocity { features } => Ok(samples
                .iter()
                .map(|s| constant_velocity(s, features.future_steps))
                .collect()),
            Forecaster::LaneFollowing { features, modes } => Ok(samples
                .iter()
                .map(|s| lane_following(s, features.future_steps, *modes))
                .collect()),
            Forecaster::NearestNeighbor {
                features, index, ..
            } => Ok(samples
                .iter()
                .map(|s| index.predict(s, features.future_steps))
                .collect()),
        }
    }
}

/// Refuses a model made for another dataset, naming both T/H pairs (a T or H that
/// the data cannot hold is refused per scene by featurization, with both numbers).
pub fn check_model_fits(model: &ProphNet, dataset: Dataset, source: &str) -> Result<()> {
    let features = &model.config.features;
    let (t, h) = dataset.history_and_horizon();
    if features.dataset != dataset {
        bail!(
            "{source} was made for {} (T = {}, H = {}) but the data is {} (T = {t}, H = {h}); use a model trained on {} data{}",
            features.dataset.name().to_uppercase(),
            features.history_steps,
            features.future_steps,
            dataset.name().to_uppercase(),
            dataset.name().to_uppercase(),
            if dataset == Dataset::Av1 { " (e.g. the default: leave out --checkpoint)" } else { "" }
        );
    }
    Ok(())
}

/// A run folder may hold its best checkpoint under `best/`; the run folder itself
/// is the latest checkpoint. Gives a clear error when neither is a model folder.
pub fn resolve_checkpoint(dir: &Path) -> Result<PathBuf> {
    if dir.join("config.json").is_file() && dir.join("model.safetensors").is_file() {
        return Ok(dir.to_path_buf());
    }
    if !dir.exists() {
        bail!("{}: no such checkpoint folder", dir.display());
    }
    bail!(
        "{}: not a model folder (expected config.json and model.safetensors)",
        dir.display()
    )
}
