//! One training step, free of global state: forward, loss, backward, clip, Adam.
//! As a replica of a data-parallel group it all-reduces the gradients first.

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
    /// Wall-clock seconds of the step's stages.
    pub times: StepTimes,
}

/// Seconds per stage of one training step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepTimes {
    /// Forward pass and loss.
    pub forward: f64,
    /// Backward pass (candle autograd) and the gradient norm.
    pub backward: f64,
    /// The Adam update.
    pub optimizer: f64,
}

/// A data-parallel replica's part in a step: the gradients are summed over the
/// group, weighted by `weight` = this replica's share of the global batch's samples.
#[derive(Clone, Copy)]
pub struct GradientSync<'a> {
    pub collective: &'a dyn crate::parallel::Collective,
    pub weight: f64,
    /// The global batch's fingerprint ([`crate::loader::batch_signature`]), summed in
    /// the same all-reduce: replicas that loaded different global batches (a scene
    /// that failed to load on one of them) stop together instead of applying a
    /// wrong update or falling out of step.
    pub signature: u32,
}

/// Runs one optimizer step on `batch`.
pub fn train_step(
    model: &ProphNet,
    optimizer: &mut Adam,
    batch: &Batch,
    lr: f64,
    grad_clip: f64,
) -> Result<StepStats> {
    train_step_synced(model, optimizer, batch, lr, grad_clip, None)
}

/// [`train_step`] as one replica of a data-parallel group (`sync`), or alone
/// (`None`). In a group, the loss values reported are the global batch's, and every
/// replica applies the same update.
pub fn train_step_synced(
    model: &ProphNet,
    optimizer: &mut Adam,
    batch: &Batch,
    lr: f64,
    grad_clip: f64,
    sync: Option<GradientSync>,
) -> Result<StepStats> {
    match sync {
        // On the rayon pool's first thread (`prophnet_model::cpu::on_compute_pool`):
        // the step's serial ops then run on a thread that takes part in every split.
        None => prophnet_model::cpu::on_compute_pool(batch.history.device(), || {
            step_on_this_thread(model, optimizer, batch, lr, grad_clip, None)
        }),
        // A replica waits for the others in the all-reduce: that wait must not hold a
        // pool thread (the others' steps may need it), so its step stays where it is.
        Some(sync) => step_on_this_thread(model, optimizer, batch, lr, grad_clip, Some(sync)),
    }
}

/// The step itself, on the calling thread.
fn step_on_this_thread(
    model: &ProphNet,
    optimizer: &mut Adam,
    batch: &Batch,
    lr: f64,
    grad_clip: f64,
    sync: Option<GradientSync>,
) -> Result<StepStats> {
    let clock = std::time::Instant::now();
    let output = model.forward_t(batch, true)?;
    let loss = prophnet_loss(&output, batch, &model.config)?;
    let forward = clock.elapsed().as_secs_f64();
    let mut grads = loss.total.backward()?;
    let mut values = loss.values()?;
    if let Some(sync) = sync {
        let (reduced, signatures) = crate::parallel::all_reduce_gradients(
            sync.collective,
            optimizer.vars(),
            &mut grads,
            sync.weight,
            &values,
            sync.signature as f32,
        )?;
        let world = sync.collective.world_size() as f32;
        if signatures != world * sync.signature as f32 {
            candle_core::bail!(
                "the data-parallel replicas disagree on this step's global batch (rank {} has another one: a scene that failed to load on some replicas only); every replica stops here without updating the weights — the run folder keeps its last checkpoint: fix the data and --resume",
                sync.collective.rank()
            );
        }
        values.copy_from_slice(&reduced);
    }
    let grad_norm = optimizer.grad_norm(&grads)?;
    let backward = clock.elapsed().as_secs_f64() - forward;
    let scale = if grad_clip > 0.0 && grad_norm > grad_clip {
        grad_clip / grad_norm
    } else {
        1.0
    };
    let [total, regression, classification, endpoint] = values;
    // Nothing non-finite reaches the weights: neither the loss nor any gradient.
    if !total.is_finite() {
        candle_core::bail!("the loss became {total}");
    }
    if !grad_norm.is_finite() {
        candle_core::bail!(
            "the gradient norm became {grad_norm} (loss {total}); the weights were not updated"
        );
    }
    let before_update = clock.elapsed().as_secs_f64();
    optimizer.step(&grads, lr, scale)?;
    let times = StepTimes {
        forward,
        backward,
        optimizer: clock.elapsed().as_secs_f64() - before_update,
    };
    Ok(StepStats {
        loss: total,
        regression,
        classification,
        endpoint,
        grad_norm,
        lr,
        times,
    })
}
