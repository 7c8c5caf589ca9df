//! [`Forecaster`]: one forecasting interface over a ProphNet model, an ensemble of
//! them (with or without the test-time mirror) and the baselines, loaded from a
//! model folder, an ensemble folder, the embedded default model or a name.

use std::path::{Path, PathBuf};

use candle_core::Device;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::training_coverage::TrainingCoverage;
use prophnet_data::{AgentSample, Batch, Dataset, FeatureConfig, TargetSelection};
use prophnet_model::baselines::{constant_velocity, lane_following, NearestNeighbors};
use prophnet_model::checkpoint::load_model;
use prophnet_model::ensemble::{combine, mirror_back, EnsembleConfig};
use prophnet_model::{AgentPrediction, ProphNet};

use crate::error::{invalid, io, ForecastError, Result};
use crate::layout::{model_folder, ModelFolder, COVERAGE_FILE};

/// Modes the baselines produce (the benchmark's k = 6).
pub const BASELINE_MODES: usize = 6;

/// A baseline forecaster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    /// One trajectory at the velocity at t0.
    ConstantVelocity,
    /// Up to six lane paths of the road graph at the speed at t0 (map-based data).
    LaneFollowing,
    /// The Argoverse nearest-neighbour baseline (needs a training split to look up).
    NearestNeighbor,
}

impl Baseline {
    /// `constant-velocity`, `lane-following`, `nearest-neighbor` (or `nearest-neighbour`, `nn`).
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "constant-velocity" => Some(Self::ConstantVelocity),
            "lane-following" => Some(Self::LaneFollowing),
            "nearest-neighbor" | "nearest-neighbour" | "nn" => Some(Self::NearestNeighbor),
            _ => None,
        }
    }
}

/// What forecasts.
enum Kind {
    /// One ProphNet, or an ensemble of several (all with the same featurization).
    ProphNet {
        members: Vec<ProphNet>,
        /// How the members' forecasts (and mirrored views) are combined; `None`: one
        /// model, its own forecast.
        ensemble: Option<EnsembleConfig>,
    },
    ConstantVelocity,
    LaneFollowing,
    NearestNeighbor(Box<NearestNeighbors>),
}

/// A forecaster: ProphNet (one model or an ensemble) or a baseline, with the
/// featurization it expects and the device it runs on.
///
/// ```no_run
/// use prophnet_forecast::Forecaster;
/// use prophnet_data::Dataset;
/// let device = candle_core::Device::Cpu;
/// // The shipped AV2 model, a model or ensemble folder, or a baseline by name:
/// let default = Forecaster::default_model(Dataset::Av2, &device)?;
/// let trained = Forecaster::load(std::path::Path::new("runs/mine/best"), &device)?;
/// let baseline = Forecaster::open("constant-velocity", &[], Dataset::Av2, None, &device)?;
/// # Ok::<(), prophnet_forecast::ForecastError>(())
/// ```
pub struct Forecaster {
    kind: Kind,
    features: FeatureConfig,
    device: Device,
    /// Where the model came from, in words.
    source: String,
    /// What its training targets covered, when the model has a coverage file.
    coverage: Option<TrainingCoverage>,
}

/// An ensemble's members must featurize alike (one featurization feeds them all).
pub(crate) fn check_members_agree(members: &[ProphNet], what: &str) -> Result<()> {
    if let Some((first, rest)) = members.split_first() {
        for (i, member) in rest.iter().enumerate() {
            // Which targets training used does not change featurization at inference.
            let mut features = member.config.features.clone();
            features.include_scored_targets = first.config.features.include_scored_targets;
            if features != first.config.features {
                return Err(ForecastError::Request(format!(
                    "{what}: ensemble member {} featurizes differently from member 0 ({:?} vs {:?}); an ensemble's models must share their feature config",
                    i + 1,
                    member.config.features,
                    first.config.features
                )));
            }
        }
    }
    Ok(())
}

/// Parses and checks an ensemble's aggregation settings; errors name the file and
/// the field.
pub(crate) fn parse_ensemble(text: &str, what: &Path) -> Result<EnsembleConfig> {
    let config: EnsembleConfig = serde_json::from_str(text).map_err(|error| {
        invalid(
            what,
            format!("not a valid {}: {error}", crate::layout::ENSEMBLE_FILE),
        )
    })?;
    config.validate().map_err(|message| {
        invalid(
            what,
            format!("invalid {}: {message}", crate::layout::ENSEMBLE_FILE),
        )
    })?;
    Ok(config)
}

/// Why the test-time mirror is refused for a model that reads a map.
const MIRROR_NEEDS_MAP_FREE: &str = "the test-time mirror is for map-free models: a mirrored map is a left-hand-traffic world this model never saw (its forecasts of it would be pooled at half weight); leave it off for map-based models";

/// Parses a training coverage file; errors name it.
pub(crate) fn parse_coverage(text: &str, what: &Path) -> Result<TrainingCoverage> {
    serde_json::from_str(text)
        .map_err(|error| invalid(what, format!("not a valid training coverage file: {error}")))
}

/// A model folder's `training_coverage.json`, when it has one.
fn read_coverage(dir: &Path) -> Result<Option<TrainingCoverage>> {
    let path = dir.join(COVERAGE_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => Ok(Some(parse_coverage(&text, &path)?)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(error) => Err(io(&path)(error)),
    }
}

/// Loads one model folder; errors name it.
fn load_member(dir: &Path, device: &Device) -> Result<ProphNet> {
    load_model(dir, device)
        .map_err(|error| invalid(dir, format!("cannot load the checkpoint: {error}")))
}

impl Forecaster {
    /// ProphNet models ready to forecast: one (`ensemble` = `None`), or an
    /// ensemble's members combined as `ensemble` says.
    pub fn from_models(
        members: Vec<ProphNet>,
        ensemble: Option<EnsembleConfig>,
        coverage: Option<TrainingCoverage>,
        source: impl Into<String>,
        device: &Device,
    ) -> Result<Self> {
        let source = source.into();
        let Some(first) = members.first() else {
            return Err(ForecastError::Request(format!(
                "{source}: no model to forecast with"
            )));
        };
        let features = first.config.features.clone();
        check_members_agree(&members, &source)?;
        if ensemble.as_ref().is_some_and(|e| e.test_time_mirror) && !features.map_free() {
            return Err(ForecastError::Request(format!(
                "{source}: `test_time_mirror` is set, but {MIRROR_NEEDS_MAP_FREE}"
            )));
        }
        Ok(Self {
            kind: Kind::ProphNet { members, ensemble },
            features,
            device: device.clone(),
            source,
            coverage,
        })
    }

    /// One model as it is (e.g. the model being trained, for validation).
    pub fn from_model(model: ProphNet, device: &Device) -> Self {
        Self {
            features: model.config.features.clone(),
            kind: Kind::ProphNet {
                members: vec![model],
                ensemble: None,
            },
            device: device.clone(),
            source: "a model in memory".into(),
            coverage: None,
        }
    }

    /// A model folder (a run folder is its latest checkpoint) or an ensemble folder.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        Self::load_checkpoints(&[dir.to_path_buf()], device)
    }

    /// Model folders: one model folder, one ensemble folder (`ensemble.json` +
    /// `members/*/`), or several model folders combined with
    /// `EnsembleConfig::default()`. The coverage is the ensemble folder's or the
    /// first model's.
    pub fn load_checkpoints(dirs: &[PathBuf], device: &Device) -> Result<Self> {
        let mut folders = Vec::new();
        let mut ensemble = (dirs.len() > 1).then(EnsembleConfig::default);
        let mut coverage = None;
        for dir in dirs {
            match model_folder(dir).map_err(ForecastError::Request)? {
                ModelFolder::Ensemble { settings, members } => {
                    if dirs.len() > 1 {
                        return Err(ForecastError::Request(format!(
                            "{} is an ensemble folder; pass it as the only --checkpoint (or its members one by one)",
                            dir.display()
                        )));
                    }
                    let text = std::fs::read_to_string(&settings).map_err(io(&settings))?;
                    ensemble = Some(parse_ensemble(&text, &settings)?);
                    coverage = read_coverage(dir)?;
                    folders.extend(members);
                }
                ModelFolder::Model(dir) => folders.push(dir),
            }
        }
        let mut members = Vec::with_capacity(folders.len());
        for dir in &folders {
            members.push(load_member(dir, device)?);
            if coverage.is_none() {
                coverage = read_coverage(dir)?;
            }
        }
        let names: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
        Self::from_models(
            members,
            ensemble,
            coverage,
            format!("checkpoint {}", names.join(" + ")),
            device,
        )
    }

    /// A baseline for data of `dataset`; the nearest-neighbour baseline indexes
    /// `train_data` (every focal track observed over T + H steps).
    pub fn baseline(
        baseline: Baseline,
        dataset: Dataset,
        train_data: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let features = FeatureConfig::for_dataset(dataset);
        let (kind, source) = match baseline {
            Baseline::ConstantVelocity => (Kind::ConstantVelocity, String::new()),
            Baseline::LaneFollowing => (Kind::LaneFollowing, String::new()),
            Baseline::NearestNeighbor => {
                let train = train_data.ok_or_else(|| {
                    ForecastError::Request(
                        "the nearest-neighbour baseline needs the training split to look up: pass --train-data DIR".into(),
                    )
                })?;
                let index = nearest_neighbor_index(train, &features, BASELINE_MODES)?;
                (
                    Kind::NearestNeighbor(Box::new(index)),
                    train.display().to_string(),
                )
            }
        };
        Ok(Self {
            kind,
            features,
            device: device.clone(),
            source,
            coverage: None,
        })
    }

    /// By name, for data of `dataset`: `prophnet` (the `checkpoints`, or the
    /// dataset's default model without any) or a baseline ([`Baseline::parse`]). A
    /// ProphNet made for another dataset is refused (a T or H the data cannot hold
    /// is refused per scene by featurization).
    pub fn open(
        name: &str,
        checkpoints: &[PathBuf],
        dataset: Dataset,
        train_data: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        if name == "prophnet" {
            let forecaster = if checkpoints.is_empty() {
                Self::default_model(dataset, device)?
            } else {
                Self::load_checkpoints(checkpoints, device)?
            };
            forecaster.check_dataset(dataset)?;
            return Ok(forecaster);
        }
        match Baseline::parse(name) {
            Some(baseline) => Self::baseline(baseline, dataset, train_data, device),
            None => Err(ForecastError::Request(format!(
                "unknown model `{name}` (expected prophnet, constant-velocity, lane-following or nearest-neighbor)"
            ))),
        }
    }

    /// Adds (or, with `false`, keeps out) the mirrored view of every input: each
    /// model also forecasts the input mirrored left–right and the mirrored-back
    /// forecasts are pooled with the others. Refused for models that read a map;
    /// baselines are left as they are.
    pub fn with_test_time_mirror(mut self, mirror: bool) -> Result<Self> {
        if mirror && matches!(self.kind, Kind::ProphNet { .. }) && !self.features.map_free() {
            return Err(ForecastError::Request(format!(
                "--test-time-mirror with {}: {MIRROR_NEEDS_MAP_FREE}",
                self.source
            )));
        }
        if let (Kind::ProphNet { ensemble, .. }, true) = (&mut self.kind, mirror) {
            ensemble
                .get_or_insert_with(EnsembleConfig::default)
                .test_time_mirror = true;
        }
        Ok(self)
    }

    /// Refuses a model made for another dataset, naming both T/H pairs.
    pub fn check_dataset(&self, dataset: Dataset) -> Result<()> {
        let features = &self.features;
        let (t, h) = dataset.history_and_horizon();
        if matches!(self.kind, Kind::ProphNet { .. }) && features.dataset != dataset {
            return Err(ForecastError::Request(format!(
                "{} was made for {} (T = {}, H = {}) but the data is {} (T = {t}, H = {h}); use a model trained on {} data{}",
                self.source,
                features.dataset.name().to_uppercase(),
                features.history_steps,
                features.future_steps,
                dataset.name().to_uppercase(),
                dataset.name().to_uppercase(),
                if dataset == Dataset::Av1 { " (e.g. the default: leave out --checkpoint)" } else { "" }
            )));
        }
        Ok(())
    }

    /// The featurization the forecaster expects.
    pub fn features(&self) -> &FeatureConfig {
        &self.features
    }

    /// The device it runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// What its training targets covered (ProphNet with a coverage file).
    pub fn coverage(&self) -> Option<&TrainingCoverage> {
        self.coverage.as_ref()
    }

    /// The ProphNet models (empty for a baseline).
    pub fn models(&self) -> &[ProphNet] {
        match &self.kind {
            Kind::ProphNet { members, .. } => members,
            _ => &[],
        }
    }

    /// How an ensemble combines its members (`None`: one model, or a baseline).
    pub fn ensemble(&self) -> Option<&EnsembleConfig> {
        match &self.kind {
            Kind::ProphNet { ensemble, .. } => ensemble.as_ref(),
            _ => None,
        }
    }

    /// Says what forecasts, where it came from and what it was trained on.
    pub fn describe(&self) -> String {
        match &self.kind {
            Kind::ProphNet { members, ensemble } => format!(
                "ProphNet {}({}; D={}, K={}, M={}, N={}){}",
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
                self.source,
                members[0].config.d_model,
                members[0].config.num_proposals,
                members[0].config.num_modes,
                members[0].config.num_hydra_heads,
                match &self.coverage {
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
            Kind::ConstantVelocity => "constant-velocity baseline".into(),
            Kind::LaneFollowing => "lane-following baseline".into(),
            Kind::NearestNeighbor(index) => format!(
                "nearest-neighbour baseline ({} training trajectories of {})",
                index.len(),
                self.source
            ),
        }
    }

    /// Forecasts (agent frame) for featurized samples, `batch_size` samples per
    /// network pass, in the order of `samples`.
    pub fn forecast_samples(
        &self,
        samples: &[AgentSample],
        batch_size: usize,
    ) -> Result<Vec<AgentPrediction>> {
        let horizon = self.features.future_steps;
        match &self.kind {
            Kind::ProphNet { members, ensemble } => {
                let Some(ensemble) = ensemble else {
                    return predict_samples(&members[0], samples, batch_size, &self.device);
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
                    views.push(predict_samples(member, samples, batch_size, &self.device)?);
                    if ensemble.test_time_mirror {
                        let mut back =
                            predict_samples(member, &mirrored, batch_size, &self.device)?;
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
            Kind::ConstantVelocity => Ok(samples
                .iter()
                .map(|s| constant_velocity(s, horizon))
                .collect()),
            Kind::LaneFollowing => Ok(samples
                .iter()
                .map(|s| lane_following(s, horizon, BASELINE_MODES))
                .collect()),
            Kind::NearestNeighbor(index) => {
                Ok(samples.iter().map(|s| index.predict(s, horizon)).collect())
            }
        }
    }
}

/// One model over samples, `batch_size` at a time (agent frame).
pub fn predict_samples(
    model: &ProphNet,
    samples: &[AgentSample],
    batch_size: usize,
    device: &Device,
) -> Result<Vec<AgentPrediction>> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch_size.max(1)) {
        let batch = Batch::collate(chunk, &model.config.features, device)?;
        out.extend(model.predict(&batch)?);
    }
    Ok(out)
}

/// The Argoverse nearest-neighbour index over the focal tracks of a training split
/// (every sequence whose AGENT is observed at all T + H steps). Unreadable scenes
/// are skipped with a warning on stderr.
pub fn nearest_neighbor_index(
    train: &Path,
    features: &FeatureConfig,
    modes: usize,
) -> Result<NearestNeighbors> {
    let dataset = SplitDataset::open(train, features.clone(), TargetSelection::Focal, None)
        .map_err(|error| invalid(train, format!("cannot index the training split: {error}")))?;
    let bar = crate::progress::bar(dataset.len(), "nearest-neighbour index");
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
        return Err(invalid(
            train,
            format!(
                "no training trajectory observed at all {} + {} steps; the nearest-neighbour baseline has nothing to look up",
                features.history_steps, features.future_steps
            ),
        ));
    }
    eprintln!(
        "nearest-neighbour index: {} training trajectories from {} sequences ({unreadable} unreadable)",
        index.len(),
        dataset.len()
    );
    Ok(index)
}
