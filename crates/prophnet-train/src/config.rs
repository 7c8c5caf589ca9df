//! Training settings, saved as `train_config.json` in the run folder.

use serde::{Deserialize, Serialize};

/// Learning-rate schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum LrSchedule {
    /// The paper: `lr` until `drop_epoch`, then `lr · factor` (2e-4 → 2e-5 after 50 of 60).
    Step { drop_epoch: usize, factor: f64 },
    /// Cosine decay from `lr` to `min_lr` over all steps.
    Cosine { min_lr: f64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Target agents per batch.
    pub batch_size: usize,
    pub lr: f64,
    pub schedule: LrSchedule,
    /// Linear warm-up steps (0 = none).
    pub warmup_steps: usize,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f64,
    /// Probability of dropping each relation / road element (augmentation).
    pub element_drop_prob: f64,
    /// Probability of mirroring a sample across the agent's x axis (augmentation;
    /// meant for map-free data: a mirrored AV2 map drives on the left). 0 = off.
    pub mirror_prob: f64,
    /// Share of static extra targets (not focal, moving < 1 m over T + H) kept each
    /// epoch; 1 = all (they are easy and, on AV1, about half of the extra targets).
    pub static_target_keep: f64,
    /// Rotation augmentation: each sample is turned about the target by an angle drawn
    /// uniformly from ±this many degrees (a heading estimated from positions is off by
    /// a few degrees; see `AgentSample::rotate`). 0 = off.
    pub rotation_jitter_deg: f64,
    /// Exponential moving average of the weights (Polyak averaging): after every step
    /// `ema = d·ema + (1 − d)·weights`, with d = min(decay, (1 + step)/(10 + step)).
    /// Validation, `best/` and the returned metrics use the averaged weights; the run
    /// folder's checkpoint keeps the live ones (and the average, for resume). 0 = off.
    pub ema_decay: f64,
    /// Real motion from AV1 in an AV2 run: the train split may hold AV1 sequence CSVs
    /// beside the AV2 scenes (e.g. a sub-folder of them); they are placed on AV2's
    /// timeline (`prophnet_data::av1::in_av2_timeline`: 2 s of history, 3 s of
    /// future, the rest masked; no map) and trained on with the same loss, the anchor
    /// endpoint term left out for them (their 6 s endpoint is unknown).
    pub av1_in_av2_timeline: bool,
    /// Seed of shuffling and augmentation.
    pub seed: u64,
    /// Fine-tuning: a new run starts from the weights of this model folder (its
    /// architecture must match; the feature config may differ, e.g. the targets).
    /// Ignored when a run resumes.
    pub init_from: Option<std::path::PathBuf>,
    /// Stop after this many optimizer steps in total (None = all epochs).
    pub max_steps: Option<usize>,
    /// Stop (with a checkpoint) once training has run this long, in seconds.
    pub max_seconds: Option<f64>,
    /// Checkpoint every this many steps (and at every epoch end).
    pub checkpoint_every: usize,
    /// Scenes loaded in parallel per chunk by the loader thread.
    pub loader_chunk: usize,
    /// Batches buffered between the loader thread and the step loop.
    pub queue_depth: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 60,
            batch_size: 64,
            lr: 2e-4,
            schedule: LrSchedule::Step {
                drop_epoch: 50,
                factor: 0.1,
            },
            warmup_steps: 0,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            grad_clip: 5.0,
            element_drop_prob: 0.1,
            mirror_prob: 0.0,
            static_target_keep: 1.0,
            rotation_jitter_deg: 0.0,
            ema_decay: 0.0,
            av1_in_av2_timeline: false,
            seed: 0,
            init_from: None,
            max_steps: None,
            max_seconds: None,
            checkpoint_every: 200,
            loader_chunk: 64,
            queue_depth: 4,
        }
    }
}

impl TrainConfig {
    /// Learning rate at (0-based) `step` of `epoch`, with `steps_per_epoch`.
    pub fn lr_at(&self, step: usize, epoch: usize, steps_per_epoch: usize) -> f64 {
        let base = match &self.schedule {
            LrSchedule::Step { drop_epoch, factor } => {
                if epoch >= *drop_epoch {
                    self.lr * factor
                } else {
                    self.lr
                }
            }
            LrSchedule::Cosine { min_lr } => {
                let total = (self.epochs * steps_per_epoch.max(1)).max(1) as f64;
                let progress = (step as f64 / total).min(1.0);
                min_lr + 0.5 * (self.lr - min_lr) * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        };
        if self.warmup_steps > 0 && step < self.warmup_steps {
            base * (step + 1) as f64 / self.warmup_steps as f64
        } else {
            base
        }
    }
}
