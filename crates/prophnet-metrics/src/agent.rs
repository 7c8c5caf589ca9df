//! Per-agent metrics for one k.

use crate::error::MetricsError;

/// Miss threshold of AV2 and AV1 (metres); a miss is FDE strictly greater than this.
pub const MISS_THRESHOLD_M: f64 = 2.0;
/// argoverse-api's `LOW_PROB_THRESHOLD_FOR_METRICS`: p-minFDE charges at most
/// −ln 0.05 for an improbable j*.
pub const LOW_PROBABILITY: f64 = 0.05;

/// Metrics of one agent at one k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentMetrics {
    /// ADE of the min-FDE trajectory j*.
    pub min_ade: f64,
    /// FDE of j*.
    pub min_fde: f64,
    /// FDE(j*) > 2.0 m.
    pub miss: bool,
    /// FDE(j*) + (1 − p_j*)², p renormalised over the kept k.
    pub brier_min_fde: f64,
    /// The smallest ADE over the kept trajectories (some peers report this).
    pub min_ade_best: f64,
    /// AV1's p-minFDE: FDE(j*) + min(−ln p_j*, −ln 0.05).
    pub p_min_fde: f64,
    /// Renormalised probability of j*.
    pub probability: f64,
}

/// Euclidean distance of two points.
pub(crate) fn l2(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Mean L2 error over the steps of `ground_truth`.
pub(crate) fn ade(trajectory: &[[f64; 2]], ground_truth: &[[f64; 2]]) -> f64 {
    trajectory
        .iter()
        .zip(ground_truth)
        .map(|(p, g)| l2(*p, *g))
        .sum::<f64>()
        / ground_truth.len() as f64
}

/// Smoothness of a trajectory: the mean over its inner steps of the second
/// difference ‖p[t+1] − 2·p[t] + p[t−1]‖ (metres per step²); 0 for a straight line at
/// constant speed, large for a zigzag. `None` below three points.
pub fn mean_second_difference(trajectory: &[[f64; 2]]) -> Option<f64> {
    if trajectory.len() < 3 {
        return None;
    }
    let total: f64 = trajectory
        .windows(3)
        .map(|w| {
            let x = w[2][0] - 2.0 * w[1][0] + w[0][0];
            let y = w[2][1] - 2.0 * w[1][1] + w[0][1];
            x.hypot(y)
        })
        .sum();
    Some(total / (trajectory.len() - 2) as f64)
}

/// Checks one agent's forecast: counts, lengths, NaN, probabilities in [0, 1].
pub fn validate_forecast(
    trajectories: &[Vec<[f64; 2]>],
    probabilities: &[f64],
    horizon: usize,
    context: &str,
) -> Result<(), MetricsError> {
    if trajectories.is_empty() {
        return Err(MetricsError::invalid(context, "no trajectories"));
    }
    if trajectories.len() != probabilities.len() {
        return Err(MetricsError::invalid(
            context,
            format!(
                "{} trajectories but {} probabilities",
                trajectories.len(),
                probabilities.len()
            ),
        ));
    }
    for (i, p) in probabilities.iter().enumerate() {
        if !p.is_finite() || !(0.0..=1.0).contains(p) {
            return Err(MetricsError::invalid(
                context,
                format!("probability {i} is {p}, outside [0, 1]"),
            ));
        }
    }
    for (i, t) in trajectories.iter().enumerate() {
        if t.len() != horizon {
            return Err(MetricsError::invalid(
                context,
                format!("trajectory {i} has {} steps, expected {horizon}", t.len()),
            ));
        }
        if t.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
            return Err(MetricsError::invalid(
                context,
                format!("trajectory {i} contains NaN or infinite values"),
            ));
        }
    }
    Ok(())
}

/// Indices of the k most probable trajectories (stable sort, descending) and their
/// renormalised probabilities.
pub fn top_k(
    probabilities: &[f64],
    k: usize,
    context: &str,
) -> Result<(Vec<usize>, Vec<f64>), MetricsError> {
    let mut order: Vec<usize> = (0..probabilities.len()).collect();
    // Stable sort keeps the original order among equal probabilities.
    order.sort_by(|&a, &b| probabilities[b].total_cmp(&probabilities[a]));
    order.truncate(k.max(1));
    let total: f64 = order.iter().map(|&i| probabilities[i]).sum();
    if total <= 0.0 {
        return Err(MetricsError::invalid(
            context,
            "the kept probabilities sum to 0",
        ));
    }
    let kept = order.iter().map(|&i| probabilities[i] / total).collect();
    Ok((order, kept))
}

/// Metrics of one agent at `k` against `ground_truth` (H points).
pub fn agent_metrics(
    trajectories: &[Vec<[f64; 2]>],
    probabilities: &[f64],
    ground_truth: &[[f64; 2]],
    k: usize,
    context: &str,
) -> Result<AgentMetrics, MetricsError> {
    if ground_truth.is_empty() {
        return Err(MetricsError::invalid(context, "empty ground truth"));
    }
    if ground_truth
        .iter()
        .any(|p| !p[0].is_finite() || !p[1].is_finite())
    {
        return Err(MetricsError::invalid(context, "ground truth contains NaN"));
    }
    validate_forecast(trajectories, probabilities, ground_truth.len(), context)?;
    let (kept, kept_probabilities) = top_k(probabilities, k, context)?;
    let last = ground_truth.len() - 1;
    let mut best: Option<(usize, f64, f64)> = None;
    let mut min_ade_best = f64::INFINITY;
    for (slot, &i) in kept.iter().enumerate() {
        let trajectory = &trajectories[i];
        let fde = l2(trajectory[last], ground_truth[last]);
        let ade = ade(trajectory, ground_truth);
        min_ade_best = min_ade_best.min(ade);
        if best.is_none_or(|(_, f, _)| fde < f) {
            best = Some((slot, fde, ade));
        }
    }
    let (slot, min_fde, min_ade) = best.expect("at least one kept trajectory");
    let probability = kept_probabilities[slot];
    Ok(AgentMetrics {
        min_ade,
        min_fde,
        miss: min_fde > MISS_THRESHOLD_M,
        brier_min_fde: min_fde + (1.0 - probability).powi(2),
        min_ade_best,
        p_min_fde: min_fde + (-probability.ln()).min(-LOW_PROBABILITY.ln()),
        probability,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Property: the order in which modes are listed never changes a metric (seeded
    /// loop; probabilities distinct, so the top-k choice is unambiguous).
    #[test]
    fn permuting_modes_leaves_metrics_unchanged() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..300 {
            let (modes, steps) = (6, 10);
            let trajectories: Vec<Vec<[f64; 2]>> = (0..modes)
                .map(|_| {
                    (0..steps)
                        .map(|_| [next() * 20.0, next() * 20.0 - 10.0])
                        .collect()
                })
                .collect();
            let raw: Vec<f64> = (0..modes).map(|i| next() + i as f64 * 1e-3).collect();
            let total: f64 = raw.iter().sum();
            let probabilities: Vec<f64> = raw.iter().map(|p| p / total).collect();
            let truth: Vec<[f64; 2]> = (0..steps)
                .map(|_| [next() * 20.0, next() * 4.0 - 2.0])
                .collect();
            let mut order: Vec<usize> = (0..modes).collect();
            for i in (1..modes).rev() {
                order.swap(i, (next() * (i + 1) as f64) as usize % (i + 1));
            }
            let permuted_t: Vec<Vec<[f64; 2]>> =
                order.iter().map(|&i| trajectories[i].clone()).collect();
            let permuted_p: Vec<f64> = order.iter().map(|&i| probabilities[i]).collect();
            for k in [1, 6] {
                let a = agent_metrics(&trajectories, &probabilities, &truth, k, "a").unwrap();
                let b = agent_metrics(&permuted_t, &permuted_p, &truth, k, "b").unwrap();
                for (name, x, y) in [
                    ("minADE", a.min_ade, b.min_ade),
                    ("minFDE", a.min_fde, b.min_fde),
                    ("brier", a.brier_min_fde, b.brier_min_fde),
                    ("minADE(best)", a.min_ade_best, b.min_ade_best),
                ] {
                    assert!(
                        (x - y).abs() < 1e-12,
                        "case {case}, k {k}, {name}: {x} vs {y} ({order:?})"
                    );
                }
                assert_eq!(a.miss, b.miss);
            }
        }
    }

    fn straight(end_x: f64, steps: usize) -> Vec<[f64; 2]> {
        (1..=steps)
            .map(|i| [end_x * i as f64 / steps as f64, 0.0])
            .collect()
    }

    #[test]
    fn single_mode_hand_computed() {
        let gt = straight(10.0, 4);
        let pred = vec![vec![[2.5, 1.0], [5.0, 1.0], [7.5, 1.0], [10.0, 3.0]]];
        let m = agent_metrics(&pred, &[1.0], &gt, 6, "t").unwrap();
        assert_eq!(m.min_fde, 3.0);
        assert_eq!(m.min_ade, (1.0 + 1.0 + 1.0 + 3.0) / 4.0);
        assert!(m.miss);
        assert_eq!(m.brier_min_fde, 3.0);
    }

    #[test]
    fn fde_tie_takes_the_more_probable() {
        let gt = straight(10.0, 2);
        // Both end 1 m from the goal; the second has a worse ADE.
        let a = vec![[5.0, 0.0], [10.0, 1.0]];
        let b = vec![[5.0, 4.0], [10.0, -1.0]];
        let m = agent_metrics(&[b.clone(), a.clone()], &[0.3, 0.7], &gt, 6, "t").unwrap();
        // Sorted: a (0.7) then b (0.3); first on the tie = a.
        assert_eq!(m.min_fde, 1.0);
        assert_eq!(m.min_ade, 0.5);
        assert!((m.brier_min_fde - (1.0 + 0.09)).abs() < 1e-12);
        assert!((m.p_min_fde - (1.0 - 0.7f64.ln())).abs() < 1e-12);
        assert!(!m.miss);
    }

    #[test]
    fn unnormalised_and_k1() {
        let gt = straight(10.0, 2);
        let near = vec![[5.0, 0.0], [10.0, 0.5]];
        let far = vec![[5.0, 0.0], [20.0, 0.0]];
        let m = agent_metrics(&[far.clone(), near.clone()], &[0.2, 0.2], &gt, 6, "t").unwrap();
        // Renormalised to 0.5 each; j* = near.
        assert!((m.brier_min_fde - (0.5 + 0.25)).abs() < 1e-12);
        let m1 = agent_metrics(&[far.clone(), near], &[0.6, 0.4], &gt, 1, "t").unwrap();
        assert_eq!(m1.min_fde, 10.0);
        assert_eq!(m1.probability, 1.0);
        assert_eq!(m1.brier_min_fde, 10.0);
        assert_eq!(m1.p_min_fde, 10.0);
        // An improbable j* costs at most −ln 0.05 (argoverse-api).
        let mut many = vec![far.clone(); 30];
        many.push(vec![[5.0, 0.0], [10.0, 0.0]]);
        let mut p = vec![0.99 / 30.0; 30];
        p.push(0.01);
        let m = agent_metrics(&many, &p, &gt, 31, "t").unwrap();
        assert_eq!(m.min_fde, 0.0);
        assert!((m.p_min_fde + LOW_PROBABILITY.ln()).abs() < 1e-12);
    }

    #[test]
    fn k_larger_than_modes_keeps_all() {
        let gt = straight(4.0, 2);
        let m = agent_metrics(&[straight(4.0, 2)], &[1.0], &gt, 6, "t").unwrap();
        assert_eq!(m.min_fde, 0.0);
        assert_eq!(m.brier_min_fde, 0.0);
    }

    #[test]
    fn second_difference_of_a_line_a_curve_and_a_zigzag() {
        assert_eq!(mean_second_difference(&straight(10.0, 5)), Some(0.0));
        let accelerating: Vec<[f64; 2]> = (0..5).map(|t| [(t * t) as f64, 0.0]).collect();
        assert_eq!(mean_second_difference(&accelerating), Some(2.0));
        let zigzag: Vec<[f64; 2]> = (0..5).map(|t| [t as f64, (t % 2) as f64]).collect();
        assert_eq!(mean_second_difference(&zigzag), Some(2.0));
        assert_eq!(mean_second_difference(&straight(1.0, 2)), None);
    }

    #[test]
    fn miss_is_strict() {
        let gt = straight(4.0, 1);
        let m = agent_metrics(&[vec![[6.0, 0.0]]], &[1.0], &gt, 6, "t").unwrap();
        assert_eq!(m.min_fde, 2.0);
        assert!(!m.miss);
    }

    #[test]
    fn invalid_inputs_are_rejected() {
        let gt = straight(4.0, 2);
        let t = straight(4.0, 2);
        let err = agent_metrics(std::slice::from_ref(&t), &[1.5], &gt, 6, "scene a").unwrap_err();
        assert!(err.to_string().contains("scene a") && err.to_string().contains("outside [0, 1]"));
        assert!(agent_metrics(std::slice::from_ref(&t), &[f64::NAN], &gt, 6, "x").is_err());
        assert!(
            agent_metrics(&[vec![[f64::NAN, 0.0], [1.0, 0.0]]], &[1.0], &gt, 6, "x")
                .unwrap_err()
                .to_string()
                .contains("NaN")
        );
        assert!(agent_metrics(&[t.clone(), t.clone()], &[1.0], &gt, 6, "x").is_err());
        assert!(agent_metrics(&[vec![[0.0, 0.0]]], &[1.0], &gt, 6, "x").is_err());
        assert!(agent_metrics(&[t], &[0.0], &gt, 6, "x").is_err());
    }
}
