//! Featurization settings: the one place where the sizes shared by the data crate and
//! the model (T, H, B_max, L_max, P, feature widths) are defined.

use serde::{Deserialize, Serialize};

/// Per-step features of an agent state: x, y, vx, vy, sin θ, cos θ.
pub const AGENT_FEATURES: usize = 6;
/// Number of polyline kinds: centerline, left boundary, right boundary, crosswalk edge.
pub const NUM_POLYLINE_KINDS: usize = 4;
/// Lane types: VEHICLE, BIKE, BUS, none (crosswalks).
pub const NUM_LANE_TYPES: usize = 4;
/// Lane mark types of AV2 (see [`crate::map::mark_type_index`]).
pub const NUM_MARK_TYPES: usize = 16;
/// Object types: the ten of AV2 and AV1's `others` (see [`crate::scenario::ObjectType`]).
pub const NUM_OBJECT_TYPES: usize = 11;
/// Object types of models made before AV1 support (their embedding has 10 rows).
pub const NUM_AV2_OBJECT_TYPES: usize = 10;

/// Which dataset a model or a featurization is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Dataset {
    /// Argoverse 2: scenario parquet + map JSON, T = 50, H = 60, 10 Hz.
    #[default]
    Av2,
    /// Argoverse 1: one CSV per sequence, no map here, T = 20, H = 30, 10 Hz.
    Av1,
}

impl Dataset {
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Av2 => "av2",
            Dataset::Av1 => "av1",
        }
    }
    /// `av2` / `av1`.
    pub fn parse(text: &str) -> Option<Self> {
        match text.to_ascii_lowercase().as_str() {
            "av2" | "argoverse2" => Some(Dataset::Av2),
            "av1" | "argoverse1" | "argoverse" => Some(Dataset::Av1),
            _ => None,
        }
    }
    /// The benchmark's history T and horizon H.
    pub fn history_and_horizon(self) -> (usize, usize) {
        match self {
            Dataset::Av2 => (50, 60),
            Dataset::Av1 => (20, 30),
        }
    }
}

/// Settings of agent-centric featurization (SPEC "Agent-centric samples").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureConfig {
    /// The dataset the samples come from (configs without it are AV2's).
    pub dataset: Dataset,
    /// History length T: the last T timesteps up to the scenario's current step t0
    /// (its last observed timestep, 49 in AV2), i.e. t0−T+1..=t0.
    pub history_steps: usize,
    /// Prediction horizon H (timesteps t0+1..=t0+H).
    pub future_steps: usize,
    /// Maximum number of neighbours B_max.
    pub max_neighbors: usize,
    /// Neighbour radius R_agent in metres (distance at t0).
    pub agent_radius: f64,
    /// Maximum number of polylines L_max; 0 = map-free (AV1 here: no HD maps), the
    /// AcSR then holds the target and its neighbours only.
    pub max_polylines: usize,
    /// Map radius R_map in metres (closest polyline point to the target at t0).
    pub map_radius: f64,
    /// Segments per polyline P (each polyline is resampled to P + 1 points).
    pub segments_per_polyline: usize,
    /// Append sin α and cos α to the 7 segment features of the paper.
    pub segment_sincos: bool,
    /// Training: also make a sample for every scored track observed at t0.
    pub include_scored_targets: bool,
    /// AV2 features only: accept AV1 sequences too, placed on AV2's timeline
    /// ([`crate::av1::in_av2_timeline`]: 2 s of history, 3 s of future, the rest
    /// masked; no map). Training sets it on its train split to learn real motion from
    /// AV1 (`--av1-in-av2-timeline`); a model's saved config never has it, so
    /// prediction still refuses an AV1 scene for an AV2 model. Left out of the JSON
    /// when off, so configs and cache keys without it are unchanged.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub av1_in_av2_timeline: bool,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            dataset: Dataset::Av2,
            history_steps: 50,
            future_steps: 60,
            max_neighbors: 32,
            agent_radius: 50.0,
            max_polylines: 128,
            map_radius: 50.0,
            segments_per_polyline: 10,
            segment_sincos: true,
            include_scored_targets: false,
            av1_in_av2_timeline: false,
        }
    }
}

impl FeatureConfig {
    /// Featurization for a dataset with the paper's sizes: AV2 as [`Default`]; AV1
    /// with T = 20, H = 30 and no map.
    pub fn for_dataset(dataset: Dataset) -> Self {
        let (history_steps, future_steps) = dataset.history_and_horizon();
        let mut config = Self {
            dataset,
            history_steps,
            future_steps,
            ..Self::default()
        };
        if dataset == Dataset::Av1 {
            config.max_polylines = 0;
        }
        config
    }
    /// Whether samples carry no road graph.
    pub fn map_free(&self) -> bool {
        self.max_polylines == 0
    }
    /// Width of a segment feature vector (7, or 9 with sin/cos of α).
    pub fn segment_features(&self) -> usize {
        if self.segment_sincos {
            9
        } else {
            7
        }
    }
    /// A stable 64-bit fingerprint of the settings (FNV-1a over the JSON form), used
    /// to key caches.
    pub fn fingerprint(&self) -> u64 {
        let json = serde_json::to_string(self).unwrap_or_default();
        fnv1a(json.as_bytes())
    }
}

/// FNV-1a 64-bit hash.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in bytes {
        hash ^= u64::from(*byte);
        hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
    hash
}
