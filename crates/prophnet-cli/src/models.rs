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
use prophnet_model::ensemble::{combine, mirror_back, EnsembleConfig};
use prophnet_model::{AgentPrediction, ProphNet};

/// A default model embedded at build time (see build.rs): its members' config JSON and
/// weights (one for a single model), its `ensemble.json` and `training_coverage.json`.
struct EmbeddedModel {
    members: &'static [(&'static str, &'static [u8])],
    ensemble: Option<&'static str>,
    coverage: Option<&'static str>,
}

// const DEFAULT_AV2 / DEFAULT_AV1: Option<EmbeddedModel>.
include!(concat!(env!("OUT_DIR"), "/embedded_models.rs"));

/// An ensemble folder's aggregation settings (its members are `members/*/`).
pub const ENSEMBLE_FILE: &str = "ensemble.json";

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
    /// One ProphNet, or an ensemble of several (all with the same featurization)
    /// whose forecasts `ensemble` combines.
    ProphNet {
        members: Vec<ProphNet>,
        /// How the members' forecasts (and mirrored views) are combined; `None`: one
        /// model, its own forecast.
        ensemble: Option<EnsembleConfig>,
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

/// ProphNet models ready to forecast: one, or an ensemble's members.
pub struct LoadedModels {
    pub members: Vec<ProphNet>,
    /// How the members' forecasts are combined (`None`: one model as it is).
    pub ensemble: Option<EnsembleConfig>,
    pub coverage: Option<TrainingCoverage>,
}

/// Parses an ensemble's aggregation settings; errors name the file.
fn parse_ensemble(text: &str, what: &str) -> Result<EnsembleConfig> {
    serde_json::from_str(text).with_context(|| format!("{what} is not a valid {ENSEMBLE_FILE}"))
}

/// An embedded default model; `folder` names it in errors.
fn embedded_model(
    embedded: Option<EmbeddedModel>,
    folder: &str,
    device: &Device,
) -> Result<LoadedModels> {
    let Some(embedded) = embedded else {
        bail!("this build has no default model for this dataset ({folder}/ was missing at build time); pass --checkpoint RUN_DIR")
    };
    let mut members = Vec::with_capacity(embedded.members.len());
    for (i, (config, weights)) in embedded.members.iter().enumerate() {
        let origin = PathBuf::from(format!("<embedded {folder} member {i}>"));
        let config = config_from_json(config, &origin)?;
        members.push(model_from_bytes(&config, weights, device, &origin)?);
    }
    let what = format!("the embedded {folder}/{ENSEMBLE_FILE}");
    let ensemble = embedded
        .ensemble
        .map(|text| parse_ensemble(text, &what))
        .transpose()?;
    let coverage = embedded
        .coverage
        .map(|text| parse_coverage(text, "the embedded training coverage"))
        .transpose()?;
    check_members_agree(&members, folder)?;
    Ok(LoadedModels {
        members,
        ensemble,
        coverage,
    })
}

/// The default model for `dataset` and where it came from.
pub fn default_model_for(
    dataset: Dataset,
    device: &Device,
) -> Result<(LoadedModels, &'static str)> {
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

/// A model folder's `training_coverage.json`, when it has one.
fn read_coverage(dir: &Path) -> Result<Option<TrainingCoverage>> {
    let path = dir.join(COVERAGE_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => Ok(Some(parse_coverage(&text, &path.display().to_string())?)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(error) => Err(error).with_context(|| format!("cannot read {}", path.display())),
    }
}

/// The member folders of an ensemble folder: `members/*/` in name order.
pub fn ensemble_members(dir: &Path) -> Result<Vec<PathBuf>> {
    let members_dir = dir.join("members");
    let mut members: Vec<PathBuf> = std::fs::read_dir(&members_dir)
        .with_context(|| {
            format!(
                "{}: an ensemble folder ({ENSEMBLE_FILE}) needs its members in {}/NAME/",
                dir.display(),
                members_dir.display()
            )
        })?
        .filter_map(|entry| entry.ok())
        .map(|entry| entry.path())
        .filter(|path| path.is_dir())
        .collect();
    members.sort();
    if members.is_empty() {
        bail!("{}: an ensemble with no members", members_dir.display());
    }
    Ok(members)
}

/// Loads checkpoint folders: one model folder, one ensemble folder (`ensemble.json` +
/// `members/*/`), or several model folders combined with `EnsembleConfig::default()`.
/// The coverage is the ensemble folder's or the first model's.
pub fn load_checkpoints(dirs: &[PathBuf], device: &Device) -> Result<LoadedModels> {
    let mut folders = Vec::new();
    let mut ensemble = (dirs.len() > 1).then(EnsembleConfig::default);
    let mut coverage = None;
    for dir in dirs {
        let file = dir.join(ENSEMBLE_FILE);
        if file.is_file() {
            if dirs.len() > 1 {
                bail!(
                    "{} is an ensemble folder; pass it as the only --checkpoint (or its members one by one)",
                    dir.display()
                );
            }
            let text = std::fs::read_to_string(&file)
                .with_context(|| format!("cannot read {}", file.display()))?;
            ensemble = Some(parse_ensemble(&text, &file.display().to_string())?);
            coverage = read_coverage(dir)?;
            folders.extend(ensemble_members(dir)?);
        } else {
            folders.push(dir.clone());
        }
    }
    let mut members = Vec::with_capacity(folders.len());
    for dir in &folders {
        let dir = resolve_checkpoint(dir)?;
        members.push(
            load_model(&dir, device)
                .with_context(|| format!("cannot load the checkpoint {}", dir.display()))?,
        );
        if coverage.is_none() {
            coverage = read_coverage(&dir)?;
        }
    }
    let names: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
    check_members_agree(&members, &names.join(", "))?;
    Ok(LoadedModels {
        members,
        ensemble,
        coverage,
    })
}

/// An ensemble's members must featurize alike (one featurization feeds them all).
fn check_members_agree(members: &[ProphNet], what: &str) -> Result<()> {
    if let Some((first, rest)) = members.split_first() {
        for (i, member) in rest.iter().enumerate() {
            // Which targets training used does not change featurization at inference.
            let mut features = member.config.features.clone();
            features.include_scored_targets = first.config.features.include_scored_targets;
            if features != first.config.features {
                bail!(
                    "{what}: ensemble member {} featurizes differently from member 0 ({:?} vs {:?}); an ensemble's models must share their feature config",
                    i + 1,
                    member.config.features,
                    first.config.features
                );
            }
        }
    }
    Ok(())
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
    /// model; several checkpoints (or an ensemble folder) are an ensemble, and
    /// `test_time_mirror` adds the mirrored view of every input; a checkpoint made for
    /// another dataset is refused (a T or H the data cannot hold is refused per scene
    /// by featurization).
    /// `train_data` is the training split the nearest-neighbour baseline looks up.
    pub fn open(
        kind: &str,
        checkpoints: &[PathBuf],
        test_time_mirror: bool,
        dataset: Dataset,
        train_data: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let features = FeatureConfig::for_dataset(dataset);
        match kind {
            "prophnet" => {
                let (mut loaded, source) = if checkpoints.is_empty() {
                    let (loaded, origin) = default_model_for(dataset, device)?;
                    (loaded, origin.to_string())
                } else {
                    let names: Vec<String> =
                        checkpoints.iter().map(|d| d.display().to_string()).collect();
                    (
                        load_checkpoints(checkpoints, device)?,
                        format!("checkpoint {}", names.join(" + ")),
                    )
                };
                if test_time_mirror {
                    loaded
                        .ensemble
                        .get_or_insert_with(EnsembleConfig::default)
                        .test_time_mirror = true;
                }
                for member in &loaded.members {
                    check_model_fits(member, dataset, &source)?;
                }
                Ok(Forecaster::ProphNet {
                    members: loaded.members,
                    ensemble: loaded.ensemble,
                    source,
                    coverage: loaded.coverage,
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
                members,
                ensemble,
                source,
                coverage,
            } => format!(
                "ProphNet {}({source}; D={}, K={}, M={}, N={}){}",
                match ensemble {
                    Some(e) => format!(
                        "ensemble of {} model(s){}, {} modes by {} ",
                        members.len(),
                        if e.test_time_mirror {
                            " × 2 views (mirrored)"
                        } else {
                            ""
                        },
                        e.modes,
                        if e.iterations == 0 {
                            "NMS pooling".to_string()
                        } else {
                            format!(
                                "weighted k-means of the endpoints ({} iterations)",
                                e.iterations
                            )
                        }
                    ),
                    None => String::new(),
                },
                members[0].config.d_model,
                members[0].config.num_proposals,
                members[0].config.num_modes,
                members[0].config.num_hydra_heads,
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
            Forecaster::ProphNet { members, .. } => members[0].config.features.clone(),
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
            Forecaster::ProphNet {
                members, ensemble, ..
            } => {
                let Some(ensemble) = ensemble else {
                    return Ok(prophnet_train::predictions_for_samples(
                        &members[0],
                        samples,
                        batch_size,
                        device,
                    )?);
                };
                // views[v][i]: one member's forecast of sample i on view v.
                let mirrored: Vec<AgentSample> = if ensemble.test_time_mirror {
                    samples
                        .iter()
                        .map(|s| {
                            let mut m = s.clone();
                            m.mirror();
                            m
                        })
                        .collect()
                } else {
                    Vec::new()
                };
                let mut views: Vec<Vec<AgentPrediction>> = Vec::new();
                for member in members {
                    views.push(prophnet_train::predictions_for_samples(
                        member, samples, batch_size, device,
                    )?);
                    if ensemble.test_time_mirror {
                        let mut back = prophnet_train::predictions_for_samples(
                            member, &mirrored, batch_size, device,
                        )?;
                        back.iter_mut().for_each(mirror_back);
                        views.push(back);
                    }
                }
                Ok((0..samples.len())
                    .map(|i| {
                        let forecasts: Vec<AgentPrediction> =
                            views.iter().map(|view| view[i].clone()).collect();
                        combine(&forecasts, ensemble)
                    })
                    .collect())
            }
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
