//! Which forecaster `predict`, `evaluate` and `bench` use: a checkpoint folder, the
//! default model embedded in the binary, or a baseline — all through one path.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use prophnet_data::{AgentSample, FeatureConfig};
use prophnet_model::baselines::{constant_velocity, lane_following};
use prophnet_model::checkpoint::{config_from_json, load_model, model_from_bytes};
use prophnet_model::{AgentPrediction, ProphNet};

#[cfg(default_model)]
const DEFAULT_CONFIG: &str = include_str!("../../../fixtures/model/config.json");
#[cfg(default_model)]
const DEFAULT_WEIGHTS: &[u8] = include_bytes!("../../../fixtures/model/model.safetensors");

/// A forecaster.
pub enum Forecaster {
    ProphNet {
        model: Box<ProphNet>,
        source: String,
    },
    ConstantVelocity {
        features: FeatureConfig,
    },
    LaneFollowing {
        features: FeatureConfig,
        modes: usize,
    },
}

/// The default model embedded at build time.
pub fn default_model(device: &Device) -> Result<ProphNet> {
    #[cfg(default_model)]
    {
        let origin = Path::new("<embedded fixtures/model>");
        let config = config_from_json(DEFAULT_CONFIG, origin)?;
        Ok(model_from_bytes(&config, DEFAULT_WEIGHTS, device, origin)?)
    }
    #[cfg(not(default_model))]
    {
        let _ = (device, config_from_json, model_from_bytes);
        bail!("this build has no default model (fixtures/model/ was missing at build time); pass --checkpoint RUN_DIR")
    }
}

impl Forecaster {
    /// `kind`: prophnet | constant-velocity | lane-following.
    pub fn open(kind: &str, checkpoint: Option<&Path>, device: &Device) -> Result<Self> {
        let prophnet = |checkpoint: Option<&Path>| -> Result<Self> {
            match checkpoint {
                Some(dir) => {
                    let dir = resolve_checkpoint(dir)?;
                    let model = load_model(&dir, device).with_context(|| format!("cannot load the checkpoint {}", dir.display()))?;
                    Ok(Forecaster::ProphNet { model: Box::new(model), source: format!("checkpoint {}", dir.display()) })
                }
                None => Ok(Forecaster::ProphNet { model: Box::new(default_model(device)?), source: "the default model shipped in fixtures/model (small preset trained on synthetic scenes by `cargo xtask train`)".into() }),
            }
        };
        match kind {
            "prophnet" => prophnet(checkpoint),
            "constant-velocity" => Ok(Forecaster::ConstantVelocity {
                features: FeatureConfig::default(),
            }),
            "lane-following" => Ok(Forecaster::LaneFollowing {
                features: FeatureConfig::default(),
                modes: 6,
            }),
            other => bail!(
                "unknown model `{other}` (expected prophnet, constant-velocity or lane-following)"
            ),
        }
    }

    pub fn describe(&self) -> String {
        match self {
            Forecaster::ProphNet { model, source } => format!(
                "ProphNet ({source}; D={}, K={}, M={}, N={})",
                model.config.d_model,
                model.config.num_proposals,
                model.config.num_modes,
                model.config.num_hydra_heads
            ),
            Forecaster::ConstantVelocity { .. } => "constant-velocity baseline".into(),
            Forecaster::LaneFollowing { .. } => "lane-following baseline".into(),
        }
    }

    /// The featurization settings the forecaster expects.
    pub fn features(&self) -> FeatureConfig {
        match self {
            Forecaster::ProphNet { model, .. } => model.config.features.clone(),
            Forecaster::ConstantVelocity { features }
            | Forecaster::LaneFollowing { features, .. } => features.clone(),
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
        }
    }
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
