//! Agent samples padded into flat, row-major arrays of fixed shapes — the data of a
//! [`crate::Batch`] without candle (what the Python featurizer hands to an ONNX
//! runtime). Missing neighbours, polylines and steps are zero with a zero mask.

use crate::config::{FeatureConfig, AGENT_FEATURES};
use crate::error::{DataError, Result};
use crate::features::{AgentSample, SampleMeta};

/// A agents padded to B neighbours and L polylines; shapes in the field docs (T, H,
/// P, F from the feature config). Masks are 1 valid / 0 padding; indices u32.
#[derive(Debug, Clone, PartialEq)]
pub struct PaddedSamples {
    /// A
    pub agents: usize,
    /// B
    pub neighbors: usize,
    /// L
    pub polylines: usize,
    /// (A, T, 6)
    pub history: Vec<f32>,
    /// (A, T)
    pub history_mask: Vec<f32>,
    /// (A, B, T, 6)
    pub neighbor_states: Vec<f32>,
    /// (A, B, T)
    pub neighbor_mask: Vec<f32>,
    /// (A, B)
    pub neighbor_valid: Vec<f32>,
    /// (A, B)
    pub neighbor_types: Vec<u32>,
    /// (A, L, P, F)
    pub polyline_segments: Vec<f32>,
    /// (A, L)
    pub polyline_valid: Vec<f32>,
    /// (A, L)
    pub polyline_kinds: Vec<u32>,
    /// (A, L)
    pub polyline_lane_types: Vec<u32>,
    /// (A, L)
    pub polyline_marks: Vec<u32>,
    /// (A, L)
    pub polyline_intersections: Vec<u32>,
    /// (A, H, 2)
    pub future: Vec<f32>,
    /// (A, H)
    pub future_mask: Vec<f32>,
    /// (A)
    pub target_types: Vec<u32>,
    /// One entry per agent.
    pub meta: Vec<SampleMeta>,
}

impl PaddedSamples {
    /// Samples padded to the config's limits, B = `max_neighbors` and L =
    /// `max_polylines` (at least 1 each): the fixed shapes of an exported model.
    pub fn to_limits(samples: &[AgentSample], config: &FeatureConfig) -> Result<Self> {
        Self::new(samples, config, config.max_neighbors, config.max_polylines)
    }

    /// Fails when a sample holds more than `neighbors` neighbours or `polylines`
    /// polylines.
    fn check_limits(samples: &[AgentSample], neighbors: usize, polylines: usize) -> Result<()> {
        for s in samples {
            if s.num_neighbors() > neighbors || s.num_polylines() > polylines {
                return Err(DataError::Other(format!(
                    "sample {}/{} has {} neighbours and {} polylines, more than the {neighbors} and {polylines} it is padded to",
                    s.meta.scenario_id,
                    s.meta.track_id,
                    s.num_neighbors(),
                    s.num_polylines(),
                )));
            }
        }
        Ok(())
    }

    /// Samples padded to `neighbors` neighbours and `polylines` polylines (each at
    /// least 1, and at least what every sample has).
    pub fn new(
        samples: &[AgentSample],
        config: &FeatureConfig,
        neighbors: usize,
        polylines: usize,
    ) -> Result<Self> {
        if samples.is_empty() {
            return Err(DataError::Other("cannot batch zero samples".into()));
        }
        Self::check_limits(samples, neighbors.max(1), polylines.max(1))?;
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
        let mut neighbor_states = vec![0f32; a * b * t * AGENT_FEATURES];
        let mut neighbor_mask = vec![0f32; a * b * t];
        let mut neighbor_valid = vec![0f32; a * b];
        let mut neighbor_types = vec![0u32; a * b];
        let mut polyline_segments = vec![0f32; a * l * p * f];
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
            neighbor_states[base..base + s.neighbors.len()].copy_from_slice(&s.neighbors);
            let base = i * b * t;
            for (j, m) in s.neighbor_mask.iter().enumerate() {
                neighbor_mask[base + j] = f32::from(*m);
            }
            for j in 0..n {
                neighbor_valid[i * b + j] = 1.0;
                neighbor_types[i * b + j] = u32::from(s.neighbor_types[j]);
            }
            let base = i * l * p * f;
            polyline_segments[base..base + s.polylines.len()].copy_from_slice(&s.polylines);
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
        Ok(Self {
            agents: a,
            neighbors: b,
            polylines: l,
            history,
            history_mask,
            neighbor_states,
            neighbor_mask,
            neighbor_valid,
            neighbor_types,
            polyline_segments,
            polyline_valid,
            polyline_kinds: kinds,
            polyline_lane_types: lanes,
            polyline_marks: marks,
            polyline_intersections: inters,
            future,
            future_mask,
            target_types: samples
                .iter()
                .map(|s| s.meta.object_type.index() as u32)
                .collect(),
            meta: samples.iter().map(|s| s.meta.clone()).collect(),
        })
    }
}
