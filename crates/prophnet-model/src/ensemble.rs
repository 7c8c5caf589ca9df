//! Ensembling forecasts of one target from several models (and several views of the
//! input): every forecast's modes are pooled, each model's probabilities weighted
//! equally, and clustered into M modes by probability-weighted k-means of the
//! endpoints, seeded by NMS. A cluster's trajectory is the probability-weighted mean of
//! its members and its probability their sum — so agreeing models reinforce a mode
//! instead of duplicating it, and the M modes spread over where the pool's mass is.

use serde::{Deserialize, Serialize};

use crate::nms::{nms_select, renormalize};
use crate::AgentPrediction;

/// How pooled forecasts become M modes: the contents of an ensemble folder's
/// `ensemble.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleConfig {
    /// Modes out (M).
    pub modes: usize,
    /// NMS threshold in metres for the seeds (the pool's most probable endpoints at
    /// least this far apart).
    pub seed_threshold: f32,
    /// k-means iterations after seeding; 0 keeps the NMS selection itself (NMS pooling).
    pub iterations: usize,
    /// Also run every model on the input mirrored left–right (y → −y in the agent
    /// frame) and pool the mirrored-back forecasts: test-time augmentation for models
    /// trained with mirror augmentation.
    pub test_time_mirror: bool,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self {
            modes: 6,
            seed_threshold: 2.0,
            iterations: 5,
            test_time_mirror: false,
        }
    }
}

impl EnsembleConfig {
    /// Checks the settings as an `ensemble.json` gives them; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.modes == 0 {
            return Err("`modes` must be at least 1 (got 0)".into());
        }
        if !self.seed_threshold.is_finite() || self.seed_threshold < 0.0 {
            return Err(format!(
                "`seed_threshold` must be a distance in metres, finite and ≥ 0 (got {})",
                self.seed_threshold
            ));
        }
        if self.iterations > MAX_ITERATIONS {
            return Err(format!(
                "`iterations` must be at most {MAX_ITERATIONS} (got {}; k-means settles in a few)",
                self.iterations
            ));
        }
        Ok(())
    }
}

/// More k-means iterations than anyone needs (it settles in a few): a typo guard.
pub const MAX_ITERATIONS: usize = 1000;

/// Squared distance of two points.
fn distance2(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

/// One target's forecasts (one per model or view, each M_i modes with probabilities)
/// combined into `config.modes` modes, most probable first, with probabilities that
/// sum to one. Each forecast counts equally whatever its mode count. A single forecast
/// whose modes are further apart than the seed threshold comes back as it was.
pub fn combine(forecasts: &[AgentPrediction], config: &EnsembleConfig) -> AgentPrediction {
    let mut probabilities: Vec<f32> = Vec::new();
    let mut trajectories: Vec<&Vec<[f32; 2]>> = Vec::new();
    let share = 1.0 / forecasts.len().max(1) as f32;
    for forecast in forecasts {
        let mut own = forecast.probabilities.clone();
        renormalize(&mut own);
        for (p, trajectory) in own.iter().zip(&forecast.trajectories) {
            probabilities.push(p * share);
            trajectories.push(trajectory);
        }
    }
    let endpoints: Vec<[f32; 2]> = trajectories
        .iter()
        .map(|t| t.last().copied().unwrap_or([0.0, 0.0]))
        .collect();
    let seeds = nms_select(
        &endpoints,
        &probabilities,
        config.modes,
        config.seed_threshold,
    );
    if config.iterations == 0 {
        // NMS pooling: the seeds themselves.
        let mut chosen: Vec<f32> = seeds.iter().map(|&i| probabilities[i]).collect();
        renormalize(&mut chosen);
        return AgentPrediction {
            trajectories: seeds.iter().map(|&i| trajectories[i].clone()).collect(),
            probabilities: chosen,
        };
    }
    let mut centers: Vec<[f32; 2]> = seeds.iter().map(|&i| endpoints[i]).collect();
    // Every candidate starts in its seed's cluster when it is one (a seed belongs to
    // its own cluster even when another seed is as close), the nearest otherwise.
    let nearest = |centers: &[[f32; 2]], point: [f32; 2]| {
        (0..centers.len())
            .min_by(|&a, &b| distance2(point, centers[a]).total_cmp(&distance2(point, centers[b])))
            .unwrap_or(0)
    };
    let mut assignment: Vec<usize> = (0..endpoints.len())
        .map(|i| match seeds.iter().position(|&s| s == i) {
            Some(cluster) => cluster,
            None => nearest(&centers, endpoints[i]),
        })
        .collect();
    for iteration in 0..config.iterations {
        if iteration > 0 {
            for (i, cluster) in assignment.iter_mut().enumerate() {
                *cluster = nearest(&centers, endpoints[i]);
            }
        }
        for (cluster, center) in centers.iter_mut().enumerate() {
            let (mut weight, mut x, mut y) = (0.0f32, 0.0f32, 0.0f32);
            for (i, _) in assignment
                .iter()
                .enumerate()
                .filter(|(_, c)| **c == cluster)
            {
                weight += probabilities[i];
                x += probabilities[i] * endpoints[i][0];
                y += probabilities[i] * endpoints[i][1];
            }
            if weight > 0.0 {
                *center = [x / weight, y / weight];
            }
        }
    }
    let steps = trajectories.first().map_or(0, |t| t.len());
    let mut modes: Vec<(f32, Vec<[f32; 2]>)> = Vec::with_capacity(centers.len());
    for (cluster, &seed) in seeds.iter().enumerate() {
        let members: Vec<usize> = (0..assignment.len())
            .filter(|&i| assignment[i] == cluster)
            .collect();
        let weight: f32 = members.iter().map(|&i| probabilities[i]).sum();
        if members.is_empty() || weight <= 0.0 {
            // An emptied cluster keeps its seed's trajectory, with no probability of
            // its own (the seed's mass went to the cluster that took it).
            modes.push((0.0, trajectories[seed].clone()));
            continue;
        }
        let mut mean = vec![[0.0f32; 2]; steps];
        for &i in &members {
            let w = probabilities[i] / weight;
            for (point, source) in mean.iter_mut().zip(trajectories[i].iter()) {
                point[0] += w * source[0];
                point[1] += w * source[1];
            }
        }
        modes.push((weight, mean));
    }
    modes.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut chosen: Vec<f32> = modes.iter().map(|m| m.0).collect();
    renormalize(&mut chosen);
    AgentPrediction {
        trajectories: modes.into_iter().map(|m| m.1).collect(),
        probabilities: chosen,
    }
}

/// Mirrors a forecast made on a mirrored input back (y → −y in the agent frame).
pub fn mirror_back(prediction: &mut AgentPrediction) {
    for point in prediction.trajectories.iter_mut().flatten() {
        point[1] = -point[1];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight 3-step trajectory ending at `end`.
    fn line(end: [f32; 2]) -> Vec<[f32; 2]> {
        (1..=3)
            .map(|s| [end[0] * s as f32 / 3.0, end[1] * s as f32 / 3.0])
            .collect()
    }

    fn forecast(ends: &[[f32; 2]], probabilities: &[f32]) -> AgentPrediction {
        AgentPrediction {
            trajectories: ends.iter().map(|&e| line(e)).collect(),
            probabilities: probabilities.to_vec(),
        }
    }

    #[test]
    fn agreeing_models_merge_into_one_mode_with_their_summed_probability() {
        let a = forecast(&[[30.0, 0.0], [20.0, 10.0]], &[0.7, 0.3]);
        let b = forecast(&[[31.0, 0.0], [20.0, -10.0]], &[0.6, 0.4]);
        let config = EnsembleConfig {
            modes: 3,
            ..EnsembleConfig::default()
        };
        let combined = combine(&[a, b], &config);
        assert_eq!(combined.trajectories.len(), 3);
        // The straight modes (0.35 + 0.30) merge; their mean ends at the weighted mean.
        assert!((combined.probabilities[0] - 0.65).abs() < 1e-5);
        let end = combined.trajectories[0][2];
        let expected = (0.35 * 30.0 + 0.30 * 31.0) / 0.65;
        assert!((end[0] - expected).abs() < 1e-4 && end[1].abs() < 1e-6);
        assert!((combined.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        // The two turns stay apart.
        let mut lateral: Vec<f32> = combined.trajectories[1..].iter().map(|t| t[2][1]).collect();
        lateral.sort_by(f32::total_cmp);
        assert_eq!(lateral, vec![-10.0, 10.0]);
    }

    #[test]
    fn without_iterations_it_is_nms_pooling() {
        let a = forecast(&[[30.0, 0.0], [20.0, 10.0]], &[0.7, 0.3]);
        let b = forecast(&[[31.0, 0.0], [20.0, -10.0]], &[0.6, 0.4]);
        let config = EnsembleConfig {
            modes: 2,
            iterations: 0,
            ..EnsembleConfig::default()
        };
        let combined = combine(&[a, b], &config);
        // 0.35 at x = 30 first; x = 31 is suppressed; then the 0.2 left turn.
        assert_eq!(combined.trajectories[0][2], [30.0, 0.0]);
        assert_eq!(combined.trajectories[1][2], [20.0, -10.0]);
        assert!((combined.probabilities[0] - 0.35 / 0.55).abs() < 1e-5);
    }

    #[test]
    fn a_single_forecast_with_distinct_modes_comes_back_unchanged() {
        let one = forecast(&[[0.0, 0.0], [5.0, 3.0], [10.0, 0.0]], &[0.5, 0.3, 0.2]);
        let config = EnsembleConfig {
            modes: 3,
            ..EnsembleConfig::default()
        };
        let combined = combine(std::slice::from_ref(&one), &config);
        assert_eq!(combined, one);
        let mut mirrored = combined.clone();
        mirror_back(&mut mirrored);
        assert_eq!(mirrored.trajectories[1][2], [5.0, -3.0]);
    }
}
