//! Streaming dataset-level metrics: update per agent, compute means, reset.

use std::collections::BTreeMap;

use crate::agent::{agent_metrics, mean_second_difference, AgentMetrics};
use crate::error::MetricsError;

/// Dataset means at one k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MetricsAtK {
    pub min_ade: f64,
    pub min_fde: f64,
    pub miss_rate: f64,
    pub brier_min_fde: f64,
    pub min_ade_best: f64,
    /// AV1's p-minFDE (FDE(j*) + min(−ln p_j*, −ln 0.05)).
    pub p_min_fde: f64,
}

/// Means at every requested k, and the number of agents.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DatasetMetrics {
    pub by_k: BTreeMap<usize, MetricsAtK>,
    pub count: usize,
    /// Mean second difference (m/step², see [`mean_second_difference`]) of the most
    /// probable trajectory, and of the ground truth: how smooth the forecasts are
    /// against real motion.
    pub top1_second_difference: f64,
    pub truth_second_difference: f64,
}

impl DatasetMetrics {
    /// The flat object of `prophnet-cli evaluate --json`: `minADE_k`, `minFDE_k`,
    /// `MR_k`, `brier_minFDE_k`, `minADE_k_bestADE`, `p_minFDE_k` for each k, and `count`.
    pub fn to_flat(&self) -> BTreeMap<String, f64> {
        let mut out = BTreeMap::new();
        for (k, m) in &self.by_k {
            out.insert(format!("minADE_{k}"), m.min_ade);
            out.insert(format!("minFDE_{k}"), m.min_fde);
            out.insert(format!("MR_{k}"), m.miss_rate);
            out.insert(format!("brier_minFDE_{k}"), m.brier_min_fde);
            out.insert(format!("minADE_{k}_bestADE"), m.min_ade_best);
            out.insert(format!("p_minFDE_{k}"), m.p_min_fde);
        }
        out.insert("count".into(), self.count as f64);
        out.insert("second_diff_top1".into(), self.top1_second_difference);
        out.insert("second_diff_truth".into(), self.truth_second_difference);
        out
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    ade: f64,
    fde: f64,
    misses: f64,
    brier: f64,
    ade_best: f64,
    p_fde: f64,
}

/// Accumulates per-agent metrics for a set of k values (default 1 and 6).
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    ks: Vec<usize>,
    sums: Vec<Sums>,
    count: usize,
    second_difference_sums: [f64; 2],
}

impl Default for MetricsAccumulator {
    fn default() -> Self {
        Self::new(&[1, 6])
    }
}

impl MetricsAccumulator {
    pub fn new(ks: &[usize]) -> Self {
        Self {
            ks: ks.to_vec(),
            sums: vec![Sums::default(); ks.len()],
            count: 0,
            second_difference_sums: [0.0; 2],
        }
    }

    /// Adds one agent's forecast; returns its metrics per k (in the order of `ks`).
    pub fn update(
        &mut self,
        trajectories: &[Vec<[f64; 2]>],
        probabilities: &[f64],
        ground_truth: &[[f64; 2]],
        context: &str,
    ) -> Result<Vec<AgentMetrics>, MetricsError> {
        let per_k = self
            .ks
            .iter()
            .map(|&k| agent_metrics(trajectories, probabilities, ground_truth, k, context))
            .collect::<Result<Vec<_>, _>>()?;
        for (sums, m) in self.sums.iter_mut().zip(&per_k) {
            sums.ade += m.min_ade;
            sums.fde += m.min_fde;
            sums.misses += f64::from(u8::from(m.miss));
            sums.brier += m.brier_min_fde;
            sums.ade_best += m.min_ade_best;
            sums.p_fde += m.p_min_fde;
        }
        // The most probable trajectory (the first on a tie, as top-k keeps it).
        let top1 = (0..probabilities.len())
            .reduce(|best, i| {
                if probabilities[i] > probabilities[best] {
                    i
                } else {
                    best
                }
            })
            .unwrap_or(0);
        self.second_difference_sums[0] +=
            mean_second_difference(&trajectories[top1]).unwrap_or(0.0);
        self.second_difference_sums[1] += mean_second_difference(ground_truth).unwrap_or(0.0);
        self.count += 1;
        Ok(per_k)
    }

    /// Means so far (zeros when empty).
    pub fn compute(&self) -> DatasetMetrics {
        let n = self.count.max(1) as f64;
        let by_k = self
            .ks
            .iter()
            .zip(&self.sums)
            .map(|(&k, s)| {
                (
                    k,
                    MetricsAtK {
                        min_ade: s.ade / n,
                        min_fde: s.fde / n,
                        miss_rate: s.misses / n,
                        brier_min_fde: s.brier / n,
                        min_ade_best: s.ade_best / n,
                        p_min_fde: s.p_fde / n,
                    },
                )
            })
            .collect();
        DatasetMetrics {
            by_k,
            count: self.count,
            top1_second_difference: self.second_difference_sums[0] / n,
            truth_second_difference: self.second_difference_sums[1] / n,
        }
    }

    pub fn reset(&mut self) {
        self.sums.iter_mut().for_each(|s| *s = Sums::default());
        self.count = 0;
        self.second_difference_sums = [0.0; 2];
    }

    pub fn count(&self) -> usize {
        self.count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_over_agents() {
        let mut acc = MetricsAccumulator::new(&[1, 6]);
        let gt = vec![[1.0, 0.0], [2.0, 0.0]];
        acc.update(&[vec![[1.0, 0.0], [2.0, 0.0]]], &[1.0], &gt, "a")
            .unwrap();
        acc.update(&[vec![[1.0, 0.0], [6.0, 0.0]]], &[1.0], &gt, "b")
            .unwrap();
        let m = acc.compute();
        assert_eq!(m.count, 2);
        assert_eq!(m.by_k[&6].min_fde, 2.0);
        assert_eq!(m.by_k[&6].miss_rate, 0.5);
        assert_eq!(m.by_k[&1].min_ade, 1.0);
        acc.reset();
        assert_eq!(acc.compute().count, 0);
    }
}
