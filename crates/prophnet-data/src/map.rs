//! The AV2 local vector map (`log_map_archive_<id>.json`) as typed structs.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// A map point; AV2 stores x, y, z in metres (map frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapPoint {
    pub x: f64,
    pub y: f64,
    #[serde(default)]
    pub z: f64,
}

impl MapPoint {
    pub fn xy(&self) -> [f64; 2] {
        [self.x, self.y]
    }
}

/// One lane segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneSegment {
    pub id: i64,
    /// The motion-forecasting maps store it; the sensor dataset's maps do not, and
    /// it is then derived from the boundaries on reading ([`midpoint_line`]).
    #[serde(default)]
    pub centerline: Vec<MapPoint>,
    pub left_lane_boundary: Vec<MapPoint>,
    pub right_lane_boundary: Vec<MapPoint>,
    pub lane_type: String,
    pub left_lane_mark_type: String,
    pub right_lane_mark_type: String,
    pub is_intersection: bool,
    #[serde(default)]
    pub predecessors: Vec<i64>,
    #[serde(default)]
    pub successors: Vec<i64>,
    #[serde(default)]
    pub left_neighbor_id: Option<i64>,
    #[serde(default)]
    pub right_neighbor_id: Option<i64>,
}

/// A pedestrian crossing, given by its two long edges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PedestrianCrossing {
    pub id: i64,
    pub edge1: Vec<MapPoint>,
    pub edge2: Vec<MapPoint>,
}

/// A drivable area polygon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DrivableArea {
    pub id: i64,
    pub area_boundary: Vec<MapPoint>,
}

/// The whole local map. Keys are the ids as strings, as in the AV2 files; the maps
/// are ordered so that iteration (and featurization) is deterministic.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ArgoverseMap {
    pub lane_segments: BTreeMap<String, LaneSegment>,
    #[serde(default)]
    pub pedestrian_crossings: BTreeMap<String, PedestrianCrossing>,
    #[serde(default)]
    pub drivable_areas: BTreeMap<String, DrivableArea>,
}

impl ArgoverseMap {
    /// Reads and validates a `log_map_archive_*.json` file.
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        Self::from_json_str(&text, path)
    }

    /// Parses map JSON; `path` only names the source in errors.
    pub fn from_json_str(text: &str, path: &Path) -> Result<Self> {
        let mut map: ArgoverseMap = serde_json::from_str(text).map_err(|e| DataError::MapJson {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        for (key, lane) in &mut map.lane_segments {
            if lane.centerline.is_empty() {
                if lane.left_lane_boundary.len() < 2 || lane.right_lane_boundary.len() < 2 {
                    return Err(DataError::MapJson {
                        path: path.to_path_buf(),
                        message: format!(
                            "lane segment {key} has no centerline and no two boundaries to derive one from"
                        ),
                    });
                }
                lane.centerline =
                    midpoint_line(&lane.left_lane_boundary, &lane.right_lane_boundary);
            }
        }
        for (key, lane) in &map.lane_segments {
            let all = lane
                .centerline
                .iter()
                .chain(&lane.left_lane_boundary)
                .chain(&lane.right_lane_boundary);
            if all
                .into_iter()
                .any(|p| !p.x.is_finite() || !p.y.is_finite())
            {
                return Err(DataError::MapJson {
                    path: path.to_path_buf(),
                    message: format!("lane segment {key} has a non-finite coordinate"),
                });
            }
        }
        Ok(map)
    }

    /// Writes the map in the AV2 JSON layout.
    pub fn to_json_string(&self) -> String {
        serde_json::to_string(self).expect("map serializes")
    }
}

/// The centerline of a lane given only its boundaries (the sensor dataset's maps), as
/// the av2 API derives it: both boundaries resampled to the same number of points
/// evenly spaced by arc length (at least 10, one per 3 m on long lanes), averaged.
pub fn midpoint_line(left: &[MapPoint], right: &[MapPoint]) -> Vec<MapPoint> {
    let xy = |points: &[MapPoint]| points.iter().map(MapPoint::xy).collect::<Vec<_>>();
    let (left_xy, right_xy) = (xy(left), xy(right));
    let length =
        crate::geometry::polyline_length(&left_xy).max(crate::geometry::polyline_length(&right_xy));
    let segments = ((length / 3.0).ceil() as usize).max(9);
    let left_points = crate::geometry::resample_polyline(&left_xy, segments);
    let right_points = crate::geometry::resample_polyline(&right_xy, segments);
    let mean_z =
        left.iter().chain(right).map(|p| p.z).sum::<f64>() / (left.len() + right.len()) as f64;
    left_points
        .iter()
        .zip(&right_points)
        .map(|(l, r)| MapPoint {
            x: (l[0] + r[0]) / 2.0,
            y: (l[1] + r[1]) / 2.0,
            z: mean_z,
        })
        .collect()
}

/// Lane-type embedding index: VEHICLE, BIKE, BUS; 3 = none (crosswalk) or other.
pub fn lane_type_index(lane_type: &str) -> usize {
    match lane_type {
        "VEHICLE" => 0,
        "BIKE" => 1,
        "BUS" => 2,
        _ => 3,
    }
}

/// AV2 lane mark types, in embedding order.
pub const MARK_TYPES: [&str; 16] = [
    "NONE",
    "UNKNOWN",
    "DASH_SOLID_YELLOW",
    "DASH_SOLID_WHITE",
    "DASHED_WHITE",
    "DASHED_YELLOW",
    "DOUBLE_SOLID_YELLOW",
    "DOUBLE_SOLID_WHITE",
    "DOUBLE_DASH_YELLOW",
    "DOUBLE_DASH_WHITE",
    "SOLID_YELLOW",
    "SOLID_WHITE",
    "SOLID_DASH_WHITE",
    "SOLID_DASH_YELLOW",
    "SOLID_BLUE",
    "OTHER",
];

/// Mark-type embedding index; unknown strings map to the last slot.
pub fn mark_type_index(mark: &str) -> usize {
    MARK_TYPES
        .iter()
        .position(|m| *m == mark)
        .unwrap_or(MARK_TYPES.len() - 1)
}
