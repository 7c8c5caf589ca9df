//! Batching agent samples into candle tensors with named fields (the `tensors`
//! feature). Neighbours and polylines are padded ([`crate::padded`]) to the largest
//! count in the batch (at least 1), or to the config's limits; padding is masked,
//! never read as data.

use candle_core::{DType, Device, Tensor};

use crate::config::{FeatureConfig, AGENT_FEATURES};
use crate::error::Result;
use crate::features::{AgentSample, SampleMeta};
use crate::padded::PaddedSamples;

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
        let padded = PaddedSamples::new(samples, config, neighbors, polylines)?;
        let (a, t, b, l) = (
            padded.agents,
            config.history_steps,
            padded.neighbors,
            padded.polylines,
        );
        let (h, p, f) = (
            config.future_steps,
            config.segments_per_polyline,
            config.segment_features(),
        );
        let tensor = |data: Vec<f32>, shape: &[usize]| Tensor::from_vec(data, shape, device);
        let index = |data: Vec<u32>, shape: &[usize]| Tensor::from_vec(data, shape, device);
        Ok(Self {
            history: tensor(padded.history, &[a, t, AGENT_FEATURES])?,
            history_mask: tensor(padded.history_mask, &[a, t])?,
            neighbors: tensor(padded.neighbor_states, &[a, b, t, AGENT_FEATURES])?,
            neighbor_mask: tensor(padded.neighbor_mask, &[a, b, t])?,
            neighbor_valid: tensor(padded.neighbor_valid, &[a, b])?,
            neighbor_types: index(padded.neighbor_types, &[a, b])?,
            polylines: tensor(padded.polyline_segments, &[a, l, p, f])?,
            polyline_valid: tensor(padded.polyline_valid, &[a, l])?,
            polyline_kinds: index(padded.polyline_kinds, &[a, l])?,
            polyline_lane_types: index(padded.polyline_lane_types, &[a, l])?,
            polyline_marks: index(padded.polyline_marks, &[a, l])?,
            polyline_intersections: index(padded.polyline_intersections, &[a, l])?,
            future: tensor(padded.future, &[a, h, 2])?,
            future_mask: tensor(padded.future_mask, &[a, h])?,
            target_types: index(padded.target_types, &[a])?,
            meta: padded.meta,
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
