//! Typed AV2 scenarios: tracks with per-timestep states, object types and
//! categories, independent of how they were read.

use serde::{Deserialize, Serialize};

/// Coordinates beyond this (metres, map frame) are corrupt, not a city: both
/// datasets' readers refuse them.
pub const MAX_COORDINATE: f64 = 1.0e6;

/// Object types, in the order of their embedding index: the ten of AV2, then
/// `others`, the one class AV1 gives every road user that is not the AV.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum ObjectType {
    Vehicle,
    Pedestrian,
    Motorcyclist,
    Cyclist,
    Bus,
    Static,
    Background,
    Construction,
    RiderlessBicycle,
    Unknown,
    /// AV1's `OTHERS` (and its `AGENT`, whose class AV1 does not give).
    Others,
}

impl ObjectType {
    pub const ALL: [ObjectType; 11] = [
        ObjectType::Vehicle,
        ObjectType::Pedestrian,
        ObjectType::Motorcyclist,
        ObjectType::Cyclist,
        ObjectType::Bus,
        ObjectType::Static,
        ObjectType::Background,
        ObjectType::Construction,
        ObjectType::RiderlessBicycle,
        ObjectType::Unknown,
        ObjectType::Others,
    ];
    /// Parses the AV2 string form (`vehicle`, `riderless_bicycle`, ...).
    pub fn parse(text: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|t| t.as_str() == text)
    }
    pub fn as_str(self) -> &'static str {
        match self {
            ObjectType::Vehicle => "vehicle",
            ObjectType::Pedestrian => "pedestrian",
            ObjectType::Motorcyclist => "motorcyclist",
            ObjectType::Cyclist => "cyclist",
            ObjectType::Bus => "bus",
            ObjectType::Static => "static",
            ObjectType::Background => "background",
            ObjectType::Construction => "construction",
            ObjectType::RiderlessBicycle => "riderless_bicycle",
            ObjectType::Unknown => "unknown",
            ObjectType::Others => "others",
        }
    }
    /// Embedding index (0..NUM_OBJECT_TYPES).
    pub fn index(self) -> usize {
        Self::ALL.iter().position(|t| *t == self).unwrap_or(9)
    }
    /// Whether the type moves on its own (not static/background/construction).
    pub fn is_dynamic(self) -> bool {
        !matches!(
            self,
            ObjectType::Static | ObjectType::Background | ObjectType::Construction
        )
    }
}

/// AV2 object category: 0 fragment, 1 unscored, 2 scored, 3 focal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ObjectCategory {
    Fragment,
    Unscored,
    Scored,
    Focal,
}

impl ObjectCategory {
    pub fn from_code(code: i64) -> Option<Self> {
        Some(match code {
            0 => ObjectCategory::Fragment,
            1 => ObjectCategory::Unscored,
            2 => ObjectCategory::Scored,
            3 => ObjectCategory::Focal,
            _ => return None,
        })
    }
    pub fn code(self) -> i64 {
        match self {
            ObjectCategory::Fragment => 0,
            ObjectCategory::Unscored => 1,
            ObjectCategory::Scored => 2,
            ObjectCategory::Focal => 3,
        }
    }
}

/// One observed state of a track at a timestep (map frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackState {
    pub timestep: usize,
    pub observed: bool,
    pub position: [f64; 2],
    pub heading: f64,
    pub velocity: [f64; 2],
}

/// A track: its states sorted by timestep (timesteps may be missing).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Track {
    pub track_id: String,
    pub object_type: ObjectType,
    pub category: ObjectCategory,
    pub states: Vec<TrackState>,
}

impl Track {
    /// The state at `timestep`, if the track has one.
    pub fn state_at(&self, timestep: usize) -> Option<&TrackState> {
        self.states
            .binary_search_by_key(&timestep, |s| s.timestep)
            .ok()
            .map(|i| &self.states[i])
    }

    /// The positions at the `horizon` steps after `t0` (the ground truth of a
    /// forecast); `None` when any of them is missing (a test-split scene).
    pub fn positions_after(&self, t0: usize, horizon: usize) -> Option<Vec<[f64; 2]>> {
        (t0 + 1..=t0 + horizon)
            .map(|t| self.state_at(t).map(|s| s.position))
            .collect()
    }
}

/// A whole AV2 scenario. The optional fields are columns that not every writer
/// produces (`map_id`, `slice_id` only in the av2-api test file; the others are in
/// every dataset file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    pub scenario_id: String,
    pub city: Option<String>,
    pub focal_track_id: String,
    pub map_id: Option<u64>,
    pub slice_id: Option<String>,
    pub start_timestamp: Option<f64>,
    pub end_timestamp: Option<f64>,
    /// Timesteps the scenario spans (110 in AV2, also on the test split, whose files
    /// hold only the first 50).
    pub num_timestamps: Option<usize>,
    pub tracks: Vec<Track>,
    /// What the reader repaired (e.g. a neighbour's row with a non-finite value,
    /// dropped); empty for a clean file. Not part of the data.
    #[serde(skip)]
    pub warnings: Vec<String>,
}

impl Scenario {
    pub fn track(&self, track_id: &str) -> Option<&Track> {
        self.tracks.iter().find(|t| t.track_id == track_id)
    }
    pub fn focal_track(&self) -> Option<&Track> {
        self.track(&self.focal_track_id)
    }
    /// The current step t0: the last timestep with an observed row (49 in AV2, 19 in
    /// AV1). `None` when no row is observed.
    pub fn current_step(&self) -> Option<usize> {
        self.tracks
            .iter()
            .flat_map(|t| t.states.iter())
            .filter(|s| s.observed)
            .map(|s| s.timestep)
            .max()
    }
    /// Steps after t0 the scenario spans (`num_timestamps − t0 − 1`, else the last
    /// timestep in the file − t0): 60 in AV2, on the test split too.
    pub fn future_capacity(&self, current_step: usize) -> usize {
        let last = self
            .tracks
            .iter()
            .filter_map(|t| t.states.last())
            .map(|s| s.timestep)
            .max()
            .unwrap_or(0);
        let span = self.num_timestamps.unwrap_or(last + 1).max(last + 1);
        span.saturating_sub(current_step + 1)
    }
    /// Whether any track has a state after `last_history_step` (false on the test split).
    pub fn has_future(&self, last_history_step: usize) -> bool {
        self.tracks.iter().any(|t| {
            t.states
                .last()
                .is_some_and(|s| s.timestep > last_history_step)
        })
    }
    /// Number of tracks of each object type.
    pub fn object_type_counts(&self) -> std::collections::BTreeMap<&'static str, usize> {
        let mut counts = std::collections::BTreeMap::new();
        for track in &self.tracks {
            *counts.entry(track.object_type.as_str()).or_insert(0) += 1;
        }
        counts
    }
}
