//! Training losses (SPEC "Network"): per hydra head, the mode whose endpoint is
//! nearest the ground truth is positive (hard assignment); the negative
//! log-likelihood of the ground truth under that mode (masked mean over known
//! future steps) plus the cross-entropy of the mode logits. Total = sum over heads
//! plus the smooth-L1 anchor endpoint loss on the closest of the K endpoints. The
//! mode cross-entropy and the anchor term count only samples known at the horizon.
//! The cross-entropy's target is that nearest mode, or with `ModeTarget::Soft` a
//! softmax over the modes' endpoint distances (no gradient through the target).
//! Samples without any known future (test split) get zero weight.

use candle_core::{DType, Result, Tensor, D};
use candle_nn::ops::log_softmax;
use prophnet_data::Batch;

use crate::config::{ModeTarget, ModelConfig, OutputDistribution};
use crate::model::ModelOutput;

/// Loss parts, each a scalar tensor, so training can log them separately.
#[derive(Debug, Clone)]
pub struct LossParts {
    pub total: Tensor,
    /// NLL of the positive mode, summed over heads.
    pub regression: Tensor,
    /// Mode cross-entropy, summed over heads.
    pub classification: Tensor,
    /// Anchor endpoint smooth-L1.
    pub endpoint: Tensor,
}

impl LossParts {
    /// (total, regression, classification, endpoint) as f32.
    pub fn values(&self) -> Result<[f32; 4]> {
        Ok([
            self.total.to_scalar::<f32>()?,
            self.regression.to_scalar::<f32>()?,
            self.classification.to_scalar::<f32>()?,
            self.endpoint.to_scalar::<f32>()?,
        ])
    }
}

/// One-hot (…, n) f32 from u32 indices (…, 1).
fn one_hot(indices: &Tensor, n: usize) -> Result<Tensor> {
    let range = Tensor::arange(0u32, n as u32, indices.device())?;
    let mut shape = vec![1; indices.rank() - 1];
    shape.push(n);
    indices
        .broadcast_eq(&range.reshape(shape)?)?
        .to_dtype(DType::F32)
}

/// Smooth L1 with β = 1, element-wise.
fn smooth_l1(x: &Tensor) -> Result<Tensor> {
    let abs = x.abs()?;
    let quadratic = abs.clamp(0f32, 1f32)?;
    (quadratic.sqr()? * 0.5)? + (abs - quadratic)?
}

/// Smoothly bounded log-scale: 3·tanh(raw / 3) ∈ (−3, 3), so σ ∈ (0.05, 20) m and
/// the gradient never vanishes the way a hard clamp's does.
pub fn bounded_log_scale(raw: &Tensor) -> Result<Tensor> {
    (raw / 3.0)?.tanh()? * 3.0
}

/// Per-step negative log-likelihood (A, N, M, H) of `target` (A, H, 2).
pub fn step_nll(
    means: &Tensor,
    scales: &Tensor,
    target: &Tensor,
    distribution: OutputDistribution,
) -> Result<Tensor> {
    let (a, _n, _m, h, _two) = means.dims5()?;
    let diff = target.reshape((a, 1, 1, h, 2))?.broadcast_sub(means)?;
    let dx = diff.narrow(4, 0, 1)?.squeeze(4)?;
    let dy = diff.narrow(4, 1, 1)?.squeeze(4)?;
    match distribution {
        OutputDistribution::Gaussian => {
            let log_sx = bounded_log_scale(&scales.narrow(4, 0, 1)?.squeeze(4)?)?;
            let log_sy = bounded_log_scale(&scales.narrow(4, 1, 1)?.squeeze(4)?)?;
            let rho = (scales.narrow(4, 2, 1)?.squeeze(4)?.tanh()? * 0.9)?;
            let zx = (dx / log_sx.exp()?)?;
            let zy = (dy / log_sy.exp()?)?;
            let one_minus = (rho.sqr()?.neg()? + 1.0)?;
            let quad = ((zx.sqr()? + zy.sqr()?)? - ((zx * zy)? * rho)? * 2.0)?;
            let quad = (quad / &one_minus)?;
            let log_det = ((log_sx + log_sy)? + (one_minus.log()? * 0.5)?)?;
            ((quad * 0.5)? + log_det)? + (2.0 * std::f64::consts::PI).ln()
        }
        OutputDistribution::Laplace => {
            let log_bx = bounded_log_scale(&scales.narrow(4, 0, 1)?.squeeze(4)?)?;
            let log_by = bounded_log_scale(&scales.narrow(4, 1, 1)?.squeeze(4)?)?;
            let x = (dx.abs()? / log_bx.exp()?)?;
            let y = (dy.abs()? / log_by.exp()?)?;
            ((x + y)? + (log_bx + log_by)?)? + 2.0 * 2f64.ln()
        }
    }
}

/// Computes the loss of `output` against the batch's ground-truth future.
pub fn prophnet_loss(
    output: &ModelOutput,
    batch: &Batch,
    config: &ModelConfig,
) -> Result<LossParts> {
    let (a, _n, m, h, _two) = output.means.dims5()?;
    let (_a, k, _two) = output.anchor_endpoints.dims3()?;
    let mask = &batch.future_mask; // (A, H)
    let future = &batch.future; // (A, H, 2)
                                // Endpoint = last known future step: argmax of mask · (1..H).
    let steps = Tensor::arange(1f32, h as f32 + 1.0, mask.device())?;
    let last = mask
        .broadcast_mul(&steps.unsqueeze(0)?)?
        .argmax_keepdim(1)?; // (A, 1)
    let endpoint_hot = one_hot(&last, h)?; // (A, H)
    let gt_end = future.broadcast_mul(&endpoint_hot.unsqueeze(2)?)?.sum(1)?; // (A, 2)
    let known_steps = mask.sum(1)?; // (A)
    let weight = known_steps.clamp(0f32, 1f32)?; // 1 if any known future step
    let weight_sum = weight.sum_all()?.clamp(1f32, f32::MAX)?;

    // Hard assignment per head by endpoint distance.
    let pred_end = output
        .means
        .broadcast_mul(&endpoint_hot.reshape((a, 1, 1, h, 1))?)?
        .sum(3)?; // (A, N, M, 2)
    let end_dist = pred_end
        .broadcast_sub(&gt_end.reshape((a, 1, 1, 2))?)?
        .sqr()?
        .sum(D::Minus1)?;
    let positive = one_hot(&end_dist.argmin_keepdim(2)?, m)?; // (A, N, M)

    let nll = step_nll(
        &output.means,
        &output.scales,
        future,
        config.output_distribution,
    )?;
    let nll = nll.broadcast_mul(&mask.reshape((a, 1, 1, h))?)?.sum(3)?; // (A, N, M)
    let nll = nll.broadcast_div(&known_steps.clamp(1f32, f32::MAX)?.reshape((a, 1, 1))?)?;
    let regression_per = (nll * &positive)?.sum(2)?; // (A, N)
    let mode_target = match config.mode_target {
        ModeTarget::Nearest => positive.clone(),
        ModeTarget::Soft { temperature } => {
            if !(temperature > 0.0 && temperature.is_finite()) {
                candle_core::bail!("mode_target soft: temperature must be > 0, got {temperature}");
            }
            let distance = end_dist.detach().sqrt()?; // (A, N, M) metres
            candle_nn::ops::softmax(&(distance * (-1.0 / temperature))?, 2)?
        }
    };
    let ce_per = (log_softmax(&output.logits, 2)? * &mode_target)?
        .sum(2)?
        .neg()?; // (A, N)
                 // Samples known at the horizon (the last future step): only they rank the modes
                 // and supervise the anchors, which are about the whole horizon. A sample known
                 // over part of it (an AV1 sequence on AV2's timeline: 3 s of 6) trains the
                 // regression of its known steps only — ranked by its 3 s point, a mode with a
                 // good start and an unsupervised end would be learnt as the most probable.
    let endpoint_weight = mask.narrow(1, h - 1, 1)?.squeeze(1)?; // (A)
    let endpoint_weight_sum = endpoint_weight.sum_all()?.clamp(1f32, f32::MAX)?;
    let per_sample =
        |x: &Tensor| -> Result<Tensor> { x.sum(1)?.mul(&weight)?.sum_all()?.div(&weight_sum) };
    let regression = per_sample(&regression_per)?;
    let classification = ce_per
        .sum(1)?
        .mul(&endpoint_weight)?
        .sum_all()?
        .div(&endpoint_weight_sum)?;

    // Anchor endpoints: smooth-L1 to the closest of the K predictions.
    let anchor_dist = output
        .anchor_endpoints
        .broadcast_sub(&gt_end.unsqueeze(1)?)?
        .sqr()?
        .sum(D::Minus1)?; // (A, K)
    let closest = one_hot(&anchor_dist.argmin_keepdim(1)?, k)?; // (A, K)
    let chosen = output
        .anchor_endpoints
        .broadcast_mul(&closest.unsqueeze(2)?)?
        .sum(1)?; // (A, 2)
    let endpoint = smooth_l1(&(chosen - &gt_end)?)?
        .sum(1)?
        .mul(&endpoint_weight)?
        .sum_all()?
        .div(&endpoint_weight_sum)?;

    let total = ((&regression + &classification)? + &endpoint)?;
    Ok(LossParts {
        total,
        regression,
        classification,
        endpoint,
    })
}
