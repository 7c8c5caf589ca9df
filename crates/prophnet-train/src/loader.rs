//! Data loading overlapped with compute: a loader thread reads scenes (from the
//! sample cache, featurizing on a miss) in parallel chunks, applies the element
//! dropping, mirroring and rotation augmentations, batches, and hands batches over a bounded queue.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use candle_core::Device;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::{AgentSample, Batch};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::error::TrainError;
use crate::parallel::shard_range;

/// Settings of one epoch's loader.
#[derive(Debug, Clone)]
pub struct EpochPlan {
    pub epoch: usize,
    pub batch_size: usize,
    pub drop_prob: f64,
    /// Probability of mirroring each sample (y → −y).
    pub mirror_prob: f64,
    /// Share of static non-focal targets kept (see [`is_static_extra_target`]).
    pub static_target_keep: f64,
    /// Largest rotation of a sample, degrees (uniform in ±; 0 = off).
    pub rotation_jitter_deg: f64,
    pub seed: u64,
    /// Batches to skip at the start (resume in the middle of an epoch).
    pub skip_batches: usize,
    pub chunk: usize,
    pub queue_depth: usize,
    /// Data-parallel replicas: (rank, world size). `batch_size` is then the global
    /// batch; this loader collates rank's share of each ([`shard_range`]), after the
    /// augmentations, which every rank applies alike to the whole global batch. A
    /// global batch smaller than the world size is skipped by every rank.
    pub shard: Option<(usize, usize)>,
}

/// One batch from the loader: its index in the epoch, the samples this replica
/// trains on, and the size of the global batch they are part of (= the batch's own
/// size without data parallelism).
pub struct LoadedBatch {
    pub index: usize,
    pub batch: Batch,
    pub global_samples: usize,
    /// Which samples the global batch holds, hashed to 20 bits (exact in f32): every
    /// replica must train on the same global batch, which the gradient all-reduce
    /// checks ([`crate::step::GradientSync::signature`]).
    pub signature: u32,
}

/// The 20-bit fingerprint of a global batch's samples (scenario and track of each).
pub fn batch_signature(samples: &[AgentSample]) -> u32 {
    let mut text = String::new();
    for sample in samples {
        text.push_str(&sample.meta.scenario_id);
        text.push('|');
        text.push_str(&sample.meta.track_id);
        text.push(';');
    }
    (prophnet_data::config::fnv1a(text.as_bytes()) & 0xF_FFFF) as u32
}

/// The scene order of an epoch: a permutation seeded by (seed, epoch).
pub fn epoch_order(scenes: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scenes).collect();
    let mut rng = StdRng::seed_from_u64(seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    order.shuffle(&mut rng);
    order
}

/// Drops each neighbour and polyline with probability `p` (never all polylines).
pub fn drop_elements(sample: &mut AgentSample, p: f64, rng: &mut StdRng) {
    if p <= 0.0 {
        return;
    }
    let keep_neighbors: Vec<bool> = (0..sample.num_neighbors())
        .map(|_| !rng.random_bool(p))
        .collect();
    let mut keep_polylines: Vec<bool> = (0..sample.num_polylines())
        .map(|_| !rng.random_bool(p))
        .collect();
    if !keep_polylines.iter().any(|k| *k) {
        if let Some(first) = keep_polylines.first_mut() {
            *first = true;
        }
    }
    sample.retain_elements(&keep_neighbors, &keep_polylines);
}

/// A target that is not the focal track and moves less than 1 m in its whole
/// observed history and future (a parked car): easy, and common (about half of the
/// extra AV1 training targets).
pub fn is_static_extra_target(sample: &AgentSample) -> bool {
    if sample.meta.category == prophnet_data::ObjectCategory::Focal {
        return false;
    }
    let far = |x: f32, y: f32| x * x + y * y >= 1.0;
    let history_moves = sample
        .history
        .chunks(6)
        .zip(&sample.history_mask)
        .any(|(s, m)| *m == 1 && far(s[0], s[1]));
    let future_moves = sample
        .future
        .chunks(2)
        .zip(&sample.future_mask)
        .any(|(p, m)| *m == 1 && far(p[0], p[1]));
    !history_moves && !future_moves
}

/// A running epoch loader.
pub struct EpochLoader {
    pub batches: Receiver<Result<LoadedBatch, TrainError>>,
    handle: Option<JoinHandle<()>>,
}

impl Drop for EpochLoader {
    fn drop(&mut self) {
        // Closing the receiver makes the producer's next send fail; then join it.
        let (_tx, rx) = sync_channel(1);
        self.batches = rx;
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}

/// Starts the loader thread for one epoch. Batches arrive in order; the last batch
/// of an epoch may be smaller.
pub fn spawn_epoch(dataset: Arc<SplitDataset>, plan: EpochPlan) -> EpochLoader {
    let (sender, receiver) = sync_channel(plan.queue_depth.max(1));
    let handle = std::thread::spawn(move || {
        let order = epoch_order(dataset.len(), plan.seed, plan.epoch);
        let features = dataset.config.clone();
        let mut pending: Vec<AgentSample> = Vec::with_capacity(plan.batch_size * 2);
        let mut batch_index = 0usize;
        let emit = |samples: Vec<AgentSample>, index: usize| -> bool {
            if index < plan.skip_batches {
                return true;
            }
            let mut rng = StdRng::seed_from_u64(
                plan.seed ^ ((plan.epoch as u64) << 32) ^ index as u64 ^ 0xA5A5,
            );
            let mut samples = samples;
            for s in &mut samples {
                drop_elements(s, plan.drop_prob, &mut rng);
                if plan.mirror_prob > 0.0 && rng.random_bool(plan.mirror_prob.min(1.0)) {
                    s.mirror();
                }
                if plan.rotation_jitter_deg > 0.0 {
                    let max = plan.rotation_jitter_deg.to_radians();
                    s.rotate(rng.random_range(-max..=max) as f32);
                }
            }
            let global_samples = samples.len();
            let signature = batch_signature(&samples);
            let mine = match plan.shard {
                Some((_, world)) if global_samples < world => return true,
                Some((rank, world)) => &samples[shard_range(global_samples, rank, world)],
                None => &samples[..],
            };
            let batch = Batch::collate(mine, &features, &Device::Cpu).map_err(TrainError::from);
            let loaded = batch.map(|batch| LoadedBatch {
                index,
                batch,
                global_samples,
                signature,
            });
            sender.send(loaded).is_ok()
        };
        for chunk in order.chunks(plan.chunk.max(1)) {
            // A scene that fails now (its cache entry corrupt and its file gone or
            // broken since the cache was built) is skipped with a warning: one file
            // never ends a long run. The cache build already reported bad scenes.
            let loaded: Vec<Vec<AgentSample>> = chunk
                .par_iter()
                .filter_map(|&i| match dataset.load_scene(i) {
                    Ok((samples, _)) => Some(samples),
                    Err(error) => {
                        eprintln!(
                            "warning: epoch {}: skipped a scene: {error}",
                            plan.epoch + 1
                        );
                        None
                    }
                })
                .collect();
            // Samples of a chunk of scenes are shuffled together (seeded): a batch
            // then mixes many scenes instead of a few scenes' neighbouring agents.
            // Seeded by the batch index at the chunk's start: the same on a resume.
            let chunk_index = batch_index as u64;
            let mut rng = StdRng::seed_from_u64(
                plan.seed
                    ^ ((plan.epoch as u64) << 40)
                    ^ chunk_index.wrapping_mul(0x9E37_79B9)
                    ^ 0x5EED,
            );
            for samples in loaded {
                for sample in samples.into_iter().filter(AgentSample::has_future) {
                    if plan.static_target_keep < 1.0
                        && is_static_extra_target(&sample)
                        && !rng.random_bool(plan.static_target_keep.max(0.0))
                    {
                        continue;
                    }
                    pending.push(sample);
                }
            }
            pending.shuffle(&mut rng);
            while pending.len() >= plan.batch_size {
                let rest = pending.split_off(plan.batch_size);
                let full = std::mem::replace(&mut pending, rest);
                if !emit(full, batch_index) {
                    return;
                }
                batch_index += 1;
            }
        }
        if !pending.is_empty() {
            emit(std::mem::take(&mut pending), batch_index);
        }
    });
    EpochLoader {
        batches: receiver,
        handle: Some(handle),
    }
}
