//! Multi-agent (joint) metrics of the AV2 multi-agent benchmark: a scenario has
//! K "worlds", each with one trajectory per scored agent and one probability.
//! Among the k most probable worlds (renormalised), the world with the lowest mean
//! FDE over agents is chosen: avgMinFDE = its mean FDE, avgMinADE = its mean ADE,
//! actorMR = its fraction of agents with FDE > 2 m, avgBrierMinFDE = avgMinFDE +
//! (1 − p_world)².

use crate::agent::{l2, top_k, validate_forecast, MISS_THRESHOLD_M};
use crate::error::MetricsError;

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointMetrics {
    pub avg_min_ade: f64,
    pub avg_min_fde: f64,
    pub actor_miss_rate: f64,
    pub avg_brier_min_fde: f64,
}

/// `agents[a][w]`: trajectory of agent a in world w; `ground_truth[a]`: its future.
pub fn joint_metrics(
    agents: &[Vec<Vec<[f64; 2]>>],
    world_probabilities: &[f64],
    ground_truth: &[Vec<[f64; 2]>],
    k: usize,
    context: &str,
) -> Result<JointMetrics, MetricsError> {
    if agents.is_empty() || agents.len() != ground_truth.len() {
        return Err(MetricsError::invalid(
            context,
            format!(
                "{} agents predicted, {} in the ground truth",
                agents.len(),
                ground_truth.len()
            ),
        ));
    }
    for (a, worlds) in agents.iter().enumerate() {
        validate_forecast(worlds, world_probabilities, ground_truth[a].len(), context)?;
    }
    let (kept, probabilities) = top_k(world_probabilities, k, context)?;
    let n = agents.len() as f64;
    let mut best: Option<(usize, f64, f64, f64)> = None;
    for (slot, &w) in kept.iter().enumerate() {
        let (mut fde, mut ade, mut misses) = (0.0, 0.0, 0.0);
        for (a, worlds) in agents.iter().enumerate() {
            let gt = &ground_truth[a];
            let t = &worlds[w];
            let f = l2(t[gt.len() - 1], gt[gt.len() - 1]);
            fde += f;
            ade += crate::agent::ade(t, gt);
            misses += f64::from(u8::from(f > MISS_THRESHOLD_M));
        }
        let mean_fde = fde / n;
        if best.is_none_or(|(_, f, _, _)| mean_fde < f) {
            best = Some((slot, mean_fde, ade / n, misses / n));
        }
    }
    let (slot, fde, ade, mr) = best.expect("a kept world");
    Ok(JointMetrics {
        avg_min_ade: ade,
        avg_min_fde: fde,
        actor_miss_rate: mr,
        avg_brier_min_fde: fde + (1.0 - probabilities[slot]).powi(2),
    })
}

/// Means of joint metrics over scenarios.
#[derive(Debug, Clone, Default)]
pub struct JointAccumulator {
    sum: JointMetrics,
    count: usize,
}

impl JointAccumulator {
    pub fn update(&mut self, m: JointMetrics) {
        self.sum.avg_min_ade += m.avg_min_ade;
        self.sum.avg_min_fde += m.avg_min_fde;
        self.sum.actor_miss_rate += m.actor_miss_rate;
        self.sum.avg_brier_min_fde += m.avg_brier_min_fde;
        self.count += 1;
    }
    pub fn compute(&self) -> (JointMetrics, usize) {
        let n = self.count.max(1) as f64;
        (
            JointMetrics {
                avg_min_ade: self.sum.avg_min_ade / n,
                avg_min_fde: self.sum.avg_min_fde / n,
                actor_miss_rate: self.sum.actor_miss_rate / n,
                avg_brier_min_fde: self.sum.avg_brier_min_fde / n,
            },
            self.count,
        )
    }
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_world_by_mean_fde() {
        let gt = vec![vec![[0.0, 0.0], [10.0, 0.0]], vec![[0.0, 0.0], [0.0, 10.0]]];
        // World 0: agent 0 exact, agent 1 off by 4. World 1: both off by 1.
        let agents = vec![
            vec![vec![[0.0, 0.0], [10.0, 0.0]], vec![[0.0, 0.0], [11.0, 0.0]]],
            vec![vec![[0.0, 0.0], [0.0, 14.0]], vec![[0.0, 0.0], [0.0, 11.0]]],
        ];
        let m = joint_metrics(&agents, &[0.75, 0.25], &gt, 6, "s").unwrap();
        assert_eq!(m.avg_min_fde, 1.0);
        assert_eq!(m.actor_miss_rate, 0.0);
        assert!((m.avg_brier_min_fde - (1.0 + 0.75f64.powi(2))).abs() < 1e-12);
        let m1 = joint_metrics(&agents, &[0.75, 0.25], &gt, 1, "s").unwrap();
        assert_eq!(m1.avg_min_fde, 2.0);
        assert_eq!(m1.actor_miss_rate, 0.5);
    }
}
