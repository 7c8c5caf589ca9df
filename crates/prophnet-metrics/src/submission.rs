//! The AV2 challenge submission in memory: per scenario, per track, K trajectories
//! (60 × 2, map frame) and probabilities. Single-agent submissions hold the focal
//! track; multi-agent ones hold every scored track with the scenario's world
//! probabilities shared by its tracks. Validation follows the official format:
//! probabilities in [0, 1] summing to 1 per scenario, equal trajectory lengths, no
//! NaN.

use std::collections::BTreeMap;

use crate::error::MetricsError;

/// Horizon of the AV2 challenge (6 s at 10 Hz).
pub const AV2_HORIZON: usize = 60;

/// Trajectories of one track.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPrediction {
    /// K × H points (map frame).
    pub trajectories: Vec<Vec<[f64; 2]>>,
    /// K probabilities.
    pub probabilities: Vec<f64>,
}

/// Predictions for one scenario, by track id.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScenarioPrediction {
    pub tracks: BTreeMap<String, TrackPrediction>,
}

/// A whole submission, by scenario id.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Submission {
    pub scenarios: BTreeMap<String, ScenarioPrediction>,
}

/// Tolerance on the per-scenario probability sum.
pub const PROBABILITY_SUM_TOLERANCE: f64 = 1e-3;

impl Submission {
    pub fn insert(&mut self, scenario_id: &str, track_id: &str, prediction: TrackPrediction) {
        self.scenarios
            .entry(scenario_id.to_string())
            .or_default()
            .tracks
            .insert(track_id.to_string(), prediction);
    }

    /// Number of predicted tracks.
    pub fn num_tracks(&self) -> usize {
        self.scenarios.values().map(|s| s.tracks.len()).sum()
    }

    /// Checks the official format's rules; `horizon` is 60 for AV2.
    pub fn validate(&self, horizon: usize) -> Result<(), MetricsError> {
        for (scenario_id, scenario) in &self.scenarios {
            scenario.validate(scenario_id, horizon)?;
        }
        Ok(())
    }
}

impl ScenarioPrediction {
    /// Checks one scenario against the official format's rules.
    pub fn validate(&self, scenario_id: &str, horizon: usize) -> Result<(), MetricsError> {
        let mut reference: Option<&Vec<f64>> = None;
        for (track_id, track) in &self.tracks {
            let context = format!("scenario {scenario_id}, track {track_id}");
            crate::agent::validate_forecast(
                &track.trajectories,
                &track.probabilities,
                horizon,
                &context,
            )?;
            let sum: f64 = track.probabilities.iter().sum();
            if (sum - 1.0).abs() > PROBABILITY_SUM_TOLERANCE {
                return Err(MetricsError::invalid(
                    context,
                    format!("probabilities sum to {sum}, not 1"),
                ));
            }
            match reference {
                None => reference = Some(&track.probabilities),
                Some(r) if r.len() != track.probabilities.len() => {
                    return Err(MetricsError::invalid(
                        context,
                        "tracks of a scenario have different numbers of trajectories",
                    ));
                }
                Some(_) => {}
            }
        }
        Ok(())
    }
}
