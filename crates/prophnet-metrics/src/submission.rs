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
/// Steps per trajectory of an AV1 forecast (3 s at 10 Hz).
pub const AV1_HORIZON: usize = 30;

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

/// `np.isclose`'s tolerances, which av2 applies to a scenario's probability sum (and
/// which this crate also applies between the tracks of one scenario).
pub const ISCLOSE_RTOL: f64 = 1e-5;
pub const ISCLOSE_ATOL: f64 = 1e-8;

/// `np.isclose(a, b)` with its default tolerances.
pub fn isclose(a: f64, b: f64) -> bool {
    (a - b).abs() <= ISCLOSE_ATOL + ISCLOSE_RTOL * b.abs()
}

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
        let mut reference: Option<(&String, &Vec<f64>)> = None;
        for (track_id, track) in &self.tracks {
            let context = format!("scenario {scenario_id}, track {track_id}");
            crate::agent::validate_forecast(
                &track.trajectories,
                &track.probabilities,
                horizon,
                &context,
            )?;
            let sum: f64 = track.probabilities.iter().sum();
            if !isclose(sum, 1.0) {
                return Err(MetricsError::invalid(
                    context,
                    format!("probabilities sum to {sum}, not 1 (np.isclose)"),
                ));
            }
            match reference {
                None => reference = Some((track_id, &track.probabilities)),
                Some((_, r)) if r.len() != track.probabilities.len() => {
                    return Err(MetricsError::invalid(
                        context,
                        "tracks of a scenario have different numbers of trajectories",
                    ));
                }
                Some((first, r)) => {
                    // One probability vector per scenario (av2's ChallengeSubmission):
                    // every track repeats it.
                    if let Some(i) = (0..r.len()).find(|&i| !isclose(track.probabilities[i], r[i]))
                    {
                        return Err(MetricsError::invalid(
                            context,
                            format!(
                                "probability {i} is {} but {} for track {first}: the tracks of a scenario share one probability per trajectory",
                                track.probabilities[i], r[i]
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}
