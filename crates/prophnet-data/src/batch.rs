//! Batching agent samples into candle tensors with named fields. Neighbours and
//! polylines are padded to the largest count in the batch (at least 1); padding is
//! masked, never read as data.

use candle_core::{DType, Device, Tensor};

use crate::config::{FeatureConfig, AGENT_FEATURES};
use crate::error::{DataError, Result};
use crate::features::{AgentSample, SampleMeta};

/// A batch of A target agents. Masks are f32 (1 valid, 0 padding); categorical
/// attributes are u32 indices.
#[derive(Debug, Clone)]
pub struct Batch {
    /// (A, T, 6)
    pub history: Tensor,
    /// (A, T)
    pub history_mask: Tensor,
    /// (A, B, T, 6)
    pub neighbors: Tensor,
    /// (A, B, T)
    pub neighbor_mask: Tensor,
    /// (A, B): 1 for a real neighbour.
    pub neighbor_valid: Tensor,
    /// (A, B) object-type indices.
    pub neighbor_types: Tensor,
    /// (A, L, P, F)
    pub polylines: Tensor,
    /// (A, L): 1 for a real polyline.
    pub polyline_valid: Tensor,
    /// (A, L)
    pub polyline_kinds: Tensor,
    /// (A, L)
    pub polyline_lane_types: Tensor,
    /// (A, L)
    pub polyline_marks: Tensor,
    /// (A, L)
    pub polyline_intersections: Tensor,
    /// (A, H, 2)
    pub future: Tensor,
    /// (A, H)
    pub future_mask: Tensor,
    /// (A) object-type index of each target agent.
    pub target_types: Tensor,
    /// One entry per agent, in batch order.
    pub meta: Vec<SampleMeta>,
}

impl Batch {
    pub fn num_agents(&self) -> usize {
        self.meta.len()
    }

    /// Collates samples (all featurized with `config`) on `device`, padded to the
    /// most neighbours and polylines any of them has.
    pub fn collate(
        samples: &[AgentSample],
        config: &FeatureConfig,
        device: &Device,
    ) -> Result<Self> {
        let b = samples.iter().map(AgentSample::num_neighbors).max();
        let l = samples.iter().map(AgentSample::num_polylines).max();
        Self::collate_to(samples, config, device, b.unwrap_or(0), l.unwrap_or(0))
    }

    /// Collates samples padded to the config's limits, B = `max_neighbors` and L =
    /// `max_polylines` (at least 1 each): the fixed shapes of an exported model's
    /// inputs. The forecasts equal [`Batch::collate`]'s (padding is masked).
    pub fn collate_padded(
        samples: &[AgentSample],
        config: &FeatureConfig,
        device: &Device,
    ) -> Result<Self> {
        for s in samples {
            if s.num_neighbors() > config.max_neighbors || s.num_polylines() > config.max_polylines
            {
                return Err(DataError::Other(format!(
                    "sample {}/{} has {} neighbours and {} polylines, more than the config's {} and {}",
                    s.meta.scenario_id,
                    s.meta.track_id,
                    s.num_neighbors(),
                    s.num_polylines(),
                    config.max_neighbors,
                    config.max_polylines
                )));
            }
        }
        Self::collate_to(
            samples,
            config,
            device,
            config.max_neighbors,
            config.max_polylines,
        )
    }

    /// Collates samples padded to `neighbors` neighbours and `polylines` polylines
    /// (each at least 1 and at least what every sample has).
    fn collate_to(
        samples: &[AgentSample],
        config: &FeatureConfig,
        device: &Device,
        neighbors: usize,
        polylines: usize,
    ) -> Result<Self> {
        if samples.is_empty() {
            return Err(DataError::Other("cannot batch zero samples".into()));
        }
        let a = samples.len();
        let t = config.history_steps;
        let h = config.future_steps;
        let p = config.segments_per_polyline;
        let f = config.segment_features();
        let b = neighbors.max(1);
        let l = polylines.max(1);
        for s in samples {
            s.check_consistent().map_err(DataError::Other)?;
            let consistent = s.history.len() == t * AGENT_FEATURES
                && s.history_mask.len() == t
                && s.future.len() == h * 2
                && s.polylines.len() == s.num_polylines() * p * f
                && s.future_mask.len() == h
                && s.neighbors.len() == s.num_neighbors() * t * AGENT_FEATURES;
            if !consistent {
                return Err(DataError::Other(format!(
                    "sample {}/{} does not match the feature config (T={t}, H={h}, P={p}, F={f})",
                    s.meta.scenario_id, s.meta.track_id
                )));
            }
        }
        let mut history = Vec::with_capacity(a * t * AGENT_FEATURES);
        let mut history_mask = Vec::with_capacity(a * t);
        let mut neighbors = vec![0f32; a * b * t * AGENT_FEATURES];
        let mut neighbor_mask = vec![0f32; a * b * t];
        let mut neighbor_valid = vec![0f32; a * b];
        let mut neighbor_types = vec![0u32; a * b];
        let mut polylines = vec![0f32; a * l * p * f];
        let mut polyline_valid = vec![0f32; a * l];
        let mut kinds = vec![0u32; a * l];
        let mut lanes = vec![0u32; a * l];
        let mut marks = vec![0u32; a * l];
        let mut inters = vec![0u32; a * l];
        let mut future = Vec::with_capacity(a * h * 2);
        let mut future_mask = Vec::with_capacity(a * h);
        for (i, s) in samples.iter().enumerate() {
            history.extend_from_slice(&s.history);
            history_mask.extend(s.history_mask.iter().map(|m| f32::from(*m)));
            let n = s.num_neighbors();
            let base = i * b * t * AGENT_FEATURES;
            neighbors[base..base + s.neighbors.len()].copy_from_slice(&s.neighbors);
            let base = i * b * t;
            for (j, m) in s.neighbor_mask.iter().enumerate() {
                neighbor_mask[base + j] = f32::from(*m);
            }
            for j in 0..n {
                neighbor_valid[i * b + j] = 1.0;
                neighbor_types[i * b + j] = u32::from(s.neighbor_types[j]);
            }
            let base = i * l * p * f;
            polylines[base..base + s.polylines.len()].copy_from_slice(&s.polylines);
            for j in 0..s.num_polylines() {
                polyline_valid[i * l + j] = 1.0;
                kinds[i * l + j] = u32::from(s.polyline_kinds[j]);
                lanes[i * l + j] = u32::from(s.polyline_lane_types[j]);
                marks[i * l + j] = u32::from(s.polyline_marks[j]);
                inters[i * l + j] = u32::from(s.polyline_intersections[j]);
            }
            future.extend_from_slice(&s.future);
            future_mask.extend(s.future_mask.iter().map(|m| f32::from(*m)));
        }
        let tensor = |data: Vec<f32>, shape: &[usize]| Tensor::from_vec(data, shape, device);
        let index = |data: Vec<u32>, shape: &[usize]| Tensor::from_vec(data, shape, device);
        Ok(Self {
            history: tensor(history, &[a, t, AGENT_FEATURES])?,
            history_mask: tensor(history_mask, &[a, t])?,
            neighbors: tensor(neighbors, &[a, b, t, AGENT_FEATURES])?,
            neighbor_mask: tensor(neighbor_mask, &[a, b, t])?,
            neighbor_valid: tensor(neighbor_valid, &[a, b])?,
            neighbor_types: index(neighbor_types, &[a, b])?,
            polylines: tensor(polylines, &[a, l, p, f])?,
            polyline_valid: tensor(polyline_valid, &[a, l])?,
            polyline_kinds: index(kinds, &[a, l])?,
            polyline_lane_types: index(lanes, &[a, l])?,
            polyline_marks: index(marks, &[a, l])?,
            polyline_intersections: index(inters, &[a, l])?,
            future: tensor(future, &[a, h, 2])?,
            future_mask: tensor(future_mask, &[a, h])?,
            target_types: index(
                samples
                    .iter()
                    .map(|s| s.meta.object_type.index() as u32)
                    .collect(),
                &[a],
            )?,
            meta: samples.iter().map(|s| s.meta.clone()).collect(),
        })
    }

    /// Moves every tensor to `device`.
    pub fn to_device(&self, device: &Device) -> Result<Self> {
        let move_to = |t: &Tensor| t.to_device(device);
        self.map_tensors(&move_to, &move_to)
    }

    /// The float fields (features, masks, future) in `dtype` (half-precision
    /// inference); the index fields stay u32.
    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        self.map_tensors(&|t| t.to_dtype(dtype), &|t| Ok(t.clone()))
    }

    /// A batch of the same samples with `float` applied to every float field and
    /// `index` to every index field.
    fn map_tensors(
        &self,
        float: &dyn Fn(&Tensor) -> candle_core::Result<Tensor>,
        index: &dyn Fn(&Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<Self> {
        Ok(Self {
            history: float(&self.history)?,
            history_mask: float(&self.history_mask)?,
            neighbors: float(&self.neighbors)?,
            neighbor_mask: float(&self.neighbor_mask)?,
            neighbor_valid: float(&self.neighbor_valid)?,
            neighbor_types: index(&self.neighbor_types)?,
            polylines: float(&self.polylines)?,
            polyline_valid: float(&self.polyline_valid)?,
            polyline_kinds: index(&self.polyline_kinds)?,
            polyline_lane_types: index(&self.polyline_lane_types)?,
            polyline_marks: index(&self.polyline_marks)?,
            polyline_intersections: index(&self.polyline_intersections)?,
            future: float(&self.future)?,
            future_mask: float(&self.future_mask)?,
            target_types: index(&self.target_types)?,
            meta: self.meta.clone(),
        })
    }

    /// Dtype of the float fields.
    pub fn dtype(&self) -> DType {
        self.history.dtype()
    }
}
