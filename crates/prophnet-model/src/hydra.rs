//! Hydra prediction heads: N heads, each with its own fixed random subset of M of
//! the K AiP rows (drawn once from a seed at model creation and saved with the
//! weights), mapping each embedding to a trajectory distribution and a mode logit.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::dense::{dense, dense_no_bias, Dense};
use crate::norm::{layer_norm, LayerNorm};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::config::ModelConfig;

/// N subsets of M distinct indices out of K, each sorted, drawn from `seed` so that
/// together they cover every one of the K AiP rows (each row reaches a head and is
/// trained): a random permutation of the K rows is dealt to the heads in turn, and
/// each head is then filled up to M with random rows it does not hold yet. This
/// needs N·M ≥ K ([`ModelConfig::validate`] checks it); with N = 1 (ProphNet-S) that
/// means K = M.
pub fn draw_subsets(k: usize, m: usize, n: usize, seed: u64) -> Vec<Vec<u32>> {
    use rand::seq::SliceRandom;
    let mut rng = StdRng::seed_from_u64(seed);
    let mut rows: Vec<usize> = (0..k).collect();
    rows.shuffle(&mut rng);
    let mut subsets: Vec<Vec<u32>> = vec![Vec::with_capacity(m); n.max(1)];
    for (i, row) in rows.into_iter().enumerate() {
        let head = i % subsets.len();
        if subsets[head].len() < m {
            subsets[head].push(row as u32);
        }
    }
    for subset in &mut subsets {
        let missing = m.saturating_sub(subset.len());
        let mut others: Vec<u32> = (0..k as u32).filter(|r| !subset.contains(r)).collect();
        others.shuffle(&mut rng);
        subset.extend(others.into_iter().take(missing));
        subset.sort_unstable();
    }
    subsets.truncate(n);
    subsets
}

/// The H × C smooth-trajectory basis: Bernstein polynomials b_{j,C}(τ), j = 1..=C, of
/// degree C at τ = t / H for the future steps t = 1..=H. Every column is 0 at τ = 0
/// (the agent's position at t0), so C control points per axis give a degree-C curve
/// through the origin.
pub fn bernstein_basis(horizon: usize, control_points: usize) -> Vec<f32> {
    let degree = control_points;
    let binomial = |n: usize, k: usize| -> f64 {
        (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
    };
    let mut basis = Vec::with_capacity(horizon * control_points);
    for t in 1..=horizon {
        let tau = t as f64 / horizon as f64;
        for j in 1..=degree {
            let value =
                binomial(degree, j) * tau.powi(j as i32) * (1.0 - tau).powi((degree - j) as i32);
            basis.push(value as f32);
        }
    }
    basis
}

/// One head: a shared per-mode MLP to H × (2 + scale params) (or C control points ×
/// 2 + H × scale params with a smooth basis) and a logit.
#[derive(Debug, Clone)]
pub struct PredictionHead {
    norm: LayerNorm,
    hidden: Dense,
    trajectory: Dense,
    logit_hidden: Dense,
    logit: Dense,
    /// (M) indices into the K AiP rows.
    subset: Tensor,
    horizon: usize,
    values_per_step: usize,
    output_scale: f64,
    /// (H, C) smooth basis, when the config asks for one.
    basis: Option<Tensor>,
}

/// Raw outputs of all heads.
#[derive(Debug, Clone)]
pub struct HydraOutput {
    /// (A, N, M, H, 2) trajectory means (agent frame).
    pub means: Tensor,
    /// (A, N, M, H, P) raw scale parameters (Gaussian: log σx, log σy, atanh-ish ρ;
    /// Laplace: log bx, log by).
    pub scales: Tensor,
    /// (A, N, M) mode logits.
    pub logits: Tensor,
}

#[derive(Debug, Clone)]
pub struct HydraHeads {
    pub heads: Vec<PredictionHead>,
    pub subsets: Vec<Vec<u32>>,
}

impl HydraHeads {
    /// `subsets`: the N index subsets (from [`draw_subsets`] or a checkpoint).
    pub fn new(cfg: &ModelConfig, subsets: Vec<Vec<u32>>, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_model;
        let h = cfg.features.future_steps;
        let values_per_step = cfg.output_distribution.values_per_step();
        let c = cfg.trajectory_basis;
        let outputs = if c == 0 {
            h * values_per_step
        } else {
            c * 2 + h * (values_per_step - 2)
        };
        let basis = if c == 0 {
            None
        } else {
            Some(
                Tensor::from_vec(bernstein_basis(h, c), (h, c), vb.device())?
                    .to_dtype(vb.dtype())?,
            )
        };
        let heads = subsets
            .iter()
            .enumerate()
            .map(|(i, subset)| {
                let vb = vb.pp(format!("heads.{i}"));
                Ok(PredictionHead {
                    norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
                    hidden: dense(d, d, vb.pp("hidden"))?,
                    trajectory: dense(d, outputs, vb.pp("trajectory"))?,
                    logit_hidden: dense(d, d, vb.pp("logit_hidden"))?,
                    logit: dense_no_bias(d, 1, vb.pp("logit"))?,
                    subset: Tensor::new(subset.as_slice(), vb.device())?,
                    horizon: h,
                    values_per_step,
                    output_scale: cfg.output_scale,
                    basis: basis.clone(),
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self { heads, subsets })
    }

    /// `aip`: E_AiP (A, K, D) → outputs of every head.
    pub fn forward(&self, aip: &Tensor, train: bool) -> Result<HydraOutput> {
        let (a, _k, _d) = aip.dims3()?;
        let mut means = Vec::with_capacity(self.heads.len());
        let mut scales = Vec::with_capacity(self.heads.len());
        let mut logits = Vec::with_capacity(self.heads.len());
        for head in &self.heads {
            let rows = head
                .norm
                .forward_t(&aip.index_select(&head.subset, 1)?, train)?;
            let m = head.subset.dims1()?;
            let hidden = crate::cpu::gelu(&head.hidden.forward_t(&rows, train)?)?;
            let out = head.trajectory.forward_t(&hidden, train)?;
            let scale_values = head.values_per_step - 2;
            match &head.basis {
                None => {
                    let out = out.reshape((a, m, head.horizon, head.values_per_step))?;
                    means.push((out.narrow(3, 0, 2)? * head.output_scale)?);
                    scales.push(out.narrow(3, 2, scale_values)?);
                }
                Some(basis) => {
                    // (A, M, C·2) control points → (A·M, C, 2) → basis (H, C) → (A, M, H, 2).
                    let c = basis.dim(1)?;
                    let control = out.narrow(2, 0, c * 2)?.reshape((a * m, c, 2))?;
                    let positions = basis.broadcast_matmul(&control.contiguous()?)?.reshape((
                        a,
                        m,
                        head.horizon,
                        2,
                    ))?;
                    means.push((positions * head.output_scale)?);
                    scales.push(
                        out.narrow(2, c * 2, head.horizon * scale_values)?
                            .reshape((a, m, head.horizon, scale_values))?,
                    );
                }
            }
            let logit_hidden = crate::cpu::gelu(&head.logit_hidden.forward_t(&rows, train)?)?;
            let logit = head.logit.forward_t(&logit_hidden, train)?;
            logits.push(logit.reshape((a, m))?);
        }
        Ok(HydraOutput {
            means: Tensor::stack(&means, 1)?,
            scales: Tensor::stack(&scales, 1)?,
            logits: Tensor::stack(&logits, 1)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::{bernstein_basis, draw_subsets};

    #[test]
    fn bernstein_basis_starts_at_the_agent_and_reproduces_a_straight_line() {
        let (h, c) = (30, 5);
        let basis = bernstein_basis(h, c);
        assert_eq!(basis.len(), h * c);
        // Control points j/C · L on a line give the line itself: x(τ) = τ·L.
        for t in 0..h {
            let x: f32 = (0..c)
                .map(|j| basis[t * c + j] * (j + 1) as f32 / c as f32 * 12.0)
                .sum();
            let expected = (t + 1) as f32 / h as f32 * 12.0;
            assert!((x - expected).abs() < 1e-4, "step {t}: {x} vs {expected}");
        }
        // Partition of unity with the left-out b_0: Σ_j b_j(τ) = 1 − (1 − τ)^C.
        let tau = 1.0f32 / h as f32;
        let sum: f32 = basis[..c].iter().sum();
        assert!((sum - (1.0 - (1.0 - tau).powi(c as i32))).abs() < 1e-5);
    }

    #[test]
    fn subsets_cover_every_proposal() {
        // Seed 2023 with independent draws left rows 4 and 11 of 12 without a head.
        for seed in (0..200).chain([2023]) {
            let subsets = draw_subsets(12, 6, 3, seed);
            assert_eq!(subsets, draw_subsets(12, 6, 3, seed), "deterministic");
            assert_eq!(subsets.len(), 3);
            for subset in &subsets {
                assert_eq!(subset.len(), 6);
                assert!(subset.windows(2).all(|w| w[0] < w[1]), "sorted, distinct");
                assert!(subset.iter().all(|r| *r < 12));
            }
            for row in 0..12u32 {
                assert!(
                    subsets.iter().any(|s| s.contains(&row)),
                    "seed {seed}: row {row} reaches no head in {subsets:?}"
                );
            }
        }
        // ProphNet-S (N = 1) with K = M uses every row; the tiny preset's 4/2/2 too.
        assert_eq!(draw_subsets(6, 6, 1, 7), vec![vec![0, 1, 2, 3, 4, 5]]);
        let tiny = draw_subsets(4, 2, 2, 1);
        let mut all: Vec<u32> = tiny.concat();
        all.sort_unstable();
        assert_eq!(all, vec![0, 1, 2, 3]);
    }
}
