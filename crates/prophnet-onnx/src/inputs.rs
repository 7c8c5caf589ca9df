//! A batch as the exported graph's inputs ([`crate::input_specs`] order), and random
//! batches at the exported shapes (tests, latency measurements).

use candle_core::{DType, Device, Result, Tensor};
use prophnet_data::config::{NUM_LANE_TYPES, NUM_MARK_TYPES, NUM_POLYLINE_KINDS};
use prophnet_data::Batch;
use prophnet_model::ModelConfig;

/// The graph inputs of `batch` (collated with `Batch::collate_padded`, so that B and
/// L are the config's limits), in [`crate::input_specs`] order; the index tensors
/// are u32 here and int64 in the graph.
pub fn batch_inputs(batch: &Batch, config: &ModelConfig) -> Vec<Tensor> {
    let mut tensors = vec![
        batch.history.clone(),
        batch.history_mask.clone(),
        batch.neighbors.clone(),
        batch.neighbor_mask.clone(),
        batch.neighbor_valid.clone(),
        batch.neighbor_types.clone(),
        batch.target_types.clone(),
    ];
    if !config.features.map_free() {
        tensors.extend([
            batch.polylines.clone(),
            batch.polyline_valid.clone(),
            batch.polyline_kinds.clone(),
            batch.polyline_lane_types.clone(),
            batch.polyline_marks.clone(),
            batch.polyline_intersections.clone(),
        ]);
    }
    tensors
}

/// A batch of `agents` with random features at the config's padded shapes: early
/// history steps missing (t0 always observed), absent neighbours and polylines,
/// every index kind. `meta` is empty.
pub fn random_batch(config: &ModelConfig, agents: usize, device: &Device) -> Result<Batch> {
    let f = &config.features;
    let (t, b, h) = (f.history_steps, f.max_neighbors.max(1), f.future_steps);
    let (l, p, w) = (
        f.max_polylines.max(1),
        f.segments_per_polyline,
        f.segment_features(),
    );
    let randn = |shape: &[usize]| Tensor::randn(0f32, 3.0, shape, device);
    let mask = |shape: &[usize], keep: f64| -> Result<Tensor> {
        Tensor::rand(0f32, 1.0, shape, device)?
            .lt(keep)?
            .to_dtype(DType::F32)
    };
    let indices = |shape: &[usize], count: usize| -> Result<Tensor> {
        Tensor::rand(0f32, count as f32 - 1e-3, shape, device)?
            .floor()?
            .to_dtype(DType::U32)
    };
    // History: the last step (t0) always observed, some earlier ones missing.
    let mut history_mask = mask(&[agents, t], 0.8)?.to_vec2::<f32>()?;
    history_mask.iter_mut().for_each(|row| row[t - 1] = 1.0);
    let neighbor_valid = mask(&[agents, b], 0.6)?;
    let neighbor_mask =
        mask(&[agents, b, t], 0.85)?.broadcast_mul(&neighbor_valid.unsqueeze(2)?)?;
    Ok(Batch {
        history: randn(&[agents, t, 6])?,
        history_mask: Tensor::new(history_mask, device)?,
        neighbors: randn(&[agents, b, t, 6])?,
        neighbor_mask,
        neighbor_valid,
        neighbor_types: indices(&[agents, b], config.num_object_types)?,
        polylines: randn(&[agents, l, p, w])?,
        polyline_valid: mask(&[agents, l], 0.7)?,
        polyline_kinds: indices(&[agents, l], NUM_POLYLINE_KINDS)?,
        polyline_lane_types: indices(&[agents, l], NUM_LANE_TYPES)?,
        polyline_marks: indices(&[agents, l], NUM_MARK_TYPES)?,
        polyline_intersections: indices(&[agents, l], 2)?,
        future: Tensor::zeros((agents, h, 2), DType::F32, device)?,
        future_mask: Tensor::zeros((agents, h), DType::F32, device)?,
        target_types: indices(&[agents], config.num_object_types)?,
        meta: Vec::new(),
    })
}
