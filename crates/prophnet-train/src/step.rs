//! One training step, free of global state: forward, loss, backward, clip, Adam.
//! A data-parallel wrapper can call it per replica and all-reduce the gradients.

use candle_core::Result;
use prophnet_data::Batch;
use prophnet_model::{prophnet_loss, ProphNet};

use crate::optimizer::Adam;

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub loss: f32,
    pub regression: f32,
    pub classification: f32,
    pub endpoint: f32,
    pub grad_norm: f64,
    pub lr: f64,
}

/// Runs one optimizer step on `batch`.
pub fn train_step(
    model: &ProphNet,
    optimizer: &mut Adam,
    batch: &Batch,
    lr: f64,
    grad_clip: f64,
) -> Result<StepStats> {
    let output = model.forward_t(batch, true)?;
    let loss = prophnet_loss(&output, batch, &model.config)?;
    let grads = loss.total.backward()?;
    let grad_norm = optimizer.grad_norm(&grads)?;
    let scale = if grad_clip > 0.0 && grad_norm > grad_clip {
        grad_clip / grad_norm
    } else {
        1.0
    };
    let [total, regression, classification, endpoint] = loss.values()?;
    // Nothing non-finite reaches the weights: neither the loss nor any gradient.
    if !total.is_finite() {
        candle_core::bail!("the loss became {total}");
    }
    if !grad_norm.is_finite() {
        candle_core::bail!(
            "the gradient norm became {grad_norm} (loss {total}); the weights were not updated"
        );
    }
    optimizer.step(&grads, lr, scale)?;
    Ok(StepStats {
        loss: total,
        regression,
        classification,
        endpoint,
        grad_norm,
        lr,
    })
}
