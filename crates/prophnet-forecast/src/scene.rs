//! Forecasts of whole scenes: a [`Scenario`] (with its map) or a scene file in,
//! map-frame trajectories per target track out, plus the multi-agent benchmark's
//! joint worlds and the ground truth a scene holds.

use std::collections::BTreeMap;
use std::path::Path;

use prophnet_data::dataset::featurize_files;
use prophnet_data::{
    featurize_scenario, AgentSample, ArgoverseMap, ObjectCategory, ObjectType, Scenario,
    SceneFiles, TargetSelection,
};
use prophnet_metrics::{AgentMetrics, MetricsAccumulator, ScenarioPrediction, TrackPrediction};
use prophnet_model::AgentPrediction;

use crate::error::Result;
use crate::forecaster::Forecaster;

/// The forecast of one target track.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackForecast {
    pub track_id: String,
    pub category: ObjectCategory,
    pub object_type: ObjectType,
    /// The forecast in the map frame (the submission's numbers): M trajectories of H
    /// points, probabilities summing to 1, most probable first.
    pub map_frame: TrackPrediction,
    /// The same forecast in the target's agent frame (origin at its position at t0,
    /// x along its heading), as the network produced it.
    pub agent_frame: AgentPrediction,
    /// The ground truth in the agent frame when the scene holds every future step.
    pub ground_truth: Option<Vec<[f64; 2]>>,
}

/// The forecasts of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioForecast {
    pub scenario_id: String,
    /// Target tracks in featurization order (the focal track first).
    pub tracks: Vec<TrackForecast>,
}

impl ScenarioForecast {
    /// The submission entry of the scene: one prediction per track; with
    /// `joint_worlds`, the multi-agent benchmark's worlds ([`joint_worlds`]).
    pub fn to_prediction(&self, joint_worlds: bool) -> ScenarioPrediction {
        let mut prediction = ScenarioPrediction::default();
        for track in &self.tracks {
            prediction
                .tracks
                .insert(track.track_id.clone(), track.map_frame.clone());
        }
        if joint_worlds {
            self::joint_worlds(&mut prediction.tracks);
        }
        prediction
    }

    /// Adds the tracks with a complete future to `accumulator` (agent frame, which
    /// leaves every metric unchanged); returns each track's metrics per k (`None`
    /// without a future), in track order.
    pub fn score(
        &self,
        accumulator: &mut MetricsAccumulator,
    ) -> Result<Vec<Option<Vec<AgentMetrics>>>> {
        self.tracks
            .iter()
            .map(|track| {
                let Some(truth) = &track.ground_truth else {
                    return Ok(None);
                };
                let trajectories: Vec<Vec<[f64; 2]>> = track
                    .agent_frame
                    .trajectories
                    .iter()
                    .map(|t| to_f64(t))
                    .collect();
                let probabilities: Vec<f64> = track
                    .agent_frame
                    .probabilities
                    .iter()
                    .map(|p| f64::from(*p))
                    .collect();
                Ok(Some(accumulator.update(
                    &trajectories,
                    &probabilities,
                    truth,
                    &self.scenario_id,
                )?))
            })
            .collect()
    }
}

pub(crate) fn to_f64(trajectory: &[[f32; 2]]) -> Vec<[f64; 2]> {
    trajectory
        .iter()
        .map(|p| [f64::from(p[0]), f64::from(p[1])])
        .collect()
}

/// A forecast of `sample` (agent frame) in the map frame.
pub fn to_map_frame(sample: &AgentSample, prediction: &AgentPrediction) -> TrackPrediction {
    let frame = sample.meta.frame();
    TrackPrediction {
        trajectories: prediction
            .trajectories
            .iter()
            .map(|t| to_f64(t).into_iter().map(|p| frame.to_map(p)).collect())
            .collect(),
        probabilities: prediction
            .probabilities
            .iter()
            .map(|p| f64::from(*p))
            .collect(),
    }
}

/// The ground truth of a sample (agent frame) when every future step is observed.
pub fn ground_truth(sample: &AgentSample) -> Option<Vec<[f64; 2]>> {
    sample.future_mask.iter().all(|m| *m == 1).then(|| {
        sample
            .future
            .chunks(2)
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect()
    })
}

/// The track forecast of `sample` from its agent-frame `prediction`.
pub fn track_forecast(sample: &AgentSample, prediction: AgentPrediction) -> TrackForecast {
    TrackForecast {
        track_id: sample.meta.track_id.clone(),
        category: sample.meta.category,
        object_type: sample.meta.object_type,
        map_frame: to_map_frame(sample, &prediction),
        agent_frame: prediction,
        ground_truth: ground_truth(sample),
    }
}

/// Joint worlds for multi-agent submissions: world w = the w-th most probable mode
/// of every agent; its probability is the mean of the agents' w-th probabilities,
/// renormalised. Agents with fewer modes repeat their last one.
pub fn joint_worlds(tracks: &mut BTreeMap<String, TrackPrediction>) {
    let worlds = tracks
        .values()
        .map(|t| t.trajectories.len())
        .max()
        .unwrap_or(0);
    let mut probabilities = vec![0.0; worlds];
    for track in tracks.values_mut() {
        while track.trajectories.len() < worlds {
            let last = track.trajectories.last().cloned().unwrap_or_default();
            track.trajectories.push(last);
            track.probabilities.push(0.0);
        }
        for (w, p) in track.probabilities.iter().enumerate() {
            probabilities[w] += p;
        }
    }
    let total: f64 = probabilities.iter().sum();
    probabilities
        .iter_mut()
        .for_each(|p| *p /= total.max(1e-12));
    for track in tracks.values_mut() {
        track.probabilities = probabilities.clone();
    }
}

impl Forecaster {
    /// Forecasts the targets of one scene: the focal track, or every scored one too
    /// (`TargetSelection::FocalAndScored`), in the map frame.
    pub fn forecast_scenario(
        &self,
        scenario: &Scenario,
        map: &ArgoverseMap,
        selection: &TargetSelection,
    ) -> Result<ScenarioForecast> {
        let samples = featurize_scenario(scenario, map, selection, self.features())?;
        let forecasts = self.forecast_samples(&samples, samples.len().max(1))?;
        Ok(ScenarioForecast {
            scenario_id: scenario.scenario_id.clone(),
            tracks: samples
                .iter()
                .zip(forecasts)
                .map(|(sample, prediction)| track_forecast(sample, prediction))
                .collect(),
        })
    }

    /// Reads one scene (an AV2 scenario parquet or scenario folder, or an AV1 CSV)
    /// and forecasts its focal track.
    pub fn forecast_scene(&self, path: &Path) -> Result<ScenarioForecast> {
        let files = SceneFiles::locate(path)?;
        let samples = featurize_files(&files, &TargetSelection::Focal, self.features())?;
        self.forecast_featurized(&samples)
    }

    /// Forecasts the featurized targets of one scene (all in one network pass).
    pub fn forecast_featurized(&self, samples: &[AgentSample]) -> Result<ScenarioForecast> {
        let forecasts = self.forecast_samples(samples, samples.len().max(1))?;
        Ok(ScenarioForecast {
            scenario_id: samples
                .first()
                .map(|s| s.meta.scenario_id.clone())
                .unwrap_or_default(),
            tracks: samples
                .iter()
                .zip(forecasts)
                .map(|(sample, prediction)| track_forecast(sample, prediction))
                .collect(),
        })
    }
}
