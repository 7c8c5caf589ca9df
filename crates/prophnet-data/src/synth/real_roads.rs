//! Traffic on real maps: a real AV2 lane graph (a scenario's map or a larger
//! sensor-log map) as the generator's [`SynthMap`], with the same traffic as the
//! procedural world ([`super::populate`]) under [`TrafficRules::real_roads`]: routes
//! along the real successors (references to lanes outside the file dropped, so no
//! route runs through a missing lane), lane changes only to existing neighbours
//! across dashed marks, curve speed limits, yielding where paths cross or merge
//! inside an intersection and at the real crosswalks, pedestrians on those
//! crosswalks and along the outer lanes, cyclists on the bike lanes, parked and
//! static objects at the kerbs. Each scene starts around a random point of the map
//! and its map is cropped around the tracks that matter, as AV2's are.
//!
//! Scenes simulated on a real map are licensed data, like the map: write them
//! outside the repository.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::geometry::offset_polyline;
use super::roads::{Lane, SynthMap};
use super::traffic::{SignalPlan, TrafficRules};
use super::{populate, scene, SynthConfig, SynthScene, STEPS};
use crate::error::{DataError, Result};
use crate::map::ArgoverseMap;
use crate::scenario::ObjectCategory;

/// Distance (m) around a scene's start point within which vehicles start.
const START_RADIUS: f64 = 45.0;
/// Distance (m) around the start point within which crosswalks, sidewalks and
/// kerbs are used.
const SURROUNDINGS_RADIUS: f64 = 60.0;
/// Start points tried per scene before the map is declared too small.
const START_ATTEMPTS: usize = 40;

/// A real road network to simulate traffic on.
#[derive(Debug, Clone)]
pub struct RoadNetwork {
    /// The map file it was read from.
    pub source: PathBuf,
    /// The city (`pittsburgh`, `miami`, …): written into each scene.
    pub city: String,
    map: ArgoverseMap,
    graph: SynthMap,
    /// Vehicle and bus lanes outside intersections with a successor: where traffic starts.
    starts: Vec<i64>,
}

/// The city of a map file named like the sensor dataset's
/// (`log_map_archive_<log>____<CITY>_city_<n>.json`), if it is named so.
pub fn city_from_map_name(path: &Path) -> Option<&'static str> {
    let name = path.file_name()?.to_str()?;
    let code = name.split("____").nth(1)?.split("_city").next()?;
    Some(match code {
        "PIT" => "pittsburgh",
        "MIA" => "miami",
        "ATX" | "AUS" => "austin",
        "WDC" => "washington-dc",
        "PAO" => "palo-alto",
        "DTW" => "dearborn",
        _ => return None,
    })
}

/// A lane type or mark of a real map as the generator's static name (unknown
/// values read as `UNKNOWN`, which forbids lane changes across them).
fn known_name(value: &str) -> &'static str {
    const LANE_TYPES: [&str; 4] = ["VEHICLE", "BIKE", "BUS", "NON_VEHICLE"];
    LANE_TYPES
        .iter()
        .chain(
            crate::map::MARK_TYPES
                .iter()
                .filter(|mark| **mark != "OTHER"),
        )
        .find(|known| **known == value)
        .copied()
        .unwrap_or("UNKNOWN")
}

impl RoadNetwork {
    /// The network of `map` (read from `source`) in `city`; an error names the file
    /// when it has no lane to start on.
    pub fn from_map(source: &Path, city: &str, map: ArgoverseMap) -> Result<Self> {
        let mut graph = SynthMap {
            rules: TrafficRules::real_roads(),
            ..SynthMap::default()
        };
        for segment in map.lane_segments.values() {
            let points: Vec<[f64; 2]> = segment.centerline.iter().map(|p| p.xy()).collect();
            if points.len() < 2 || crate::geometry::polyline_length(&points) < 0.1 {
                continue;
            }
            let width = match (
                segment.left_lane_boundary.first(),
                segment.right_lane_boundary.first(),
            ) {
                (Some(left), Some(right)) => {
                    crate::geometry::distance(left.xy(), right.xy()).clamp(1.5, 6.0)
                }
                _ => super::LANE_WIDTH,
            };
            graph.lanes.insert(
                segment.id,
                Lane {
                    id: segment.id,
                    points,
                    width,
                    lane_type: known_name(&segment.lane_type),
                    left_mark: known_name(&segment.left_lane_mark_type),
                    right_mark: known_name(&segment.right_lane_mark_type),
                    is_intersection: segment.is_intersection,
                    successors: segment.successors.clone(),
                    predecessors: segment.predecessors.clone(),
                    left_neighbor: segment.left_neighbor_id,
                    right_neighbor: segment.right_neighbor_id,
                },
            );
        }
        // Only links to lanes this file holds: every route stays on the map.
        let present: std::collections::BTreeSet<i64> = graph.lanes.keys().copied().collect();
        for lane in graph.lanes.values_mut() {
            lane.successors.retain(|id| present.contains(id));
            lane.predecessors.retain(|id| present.contains(id));
            lane.left_neighbor = lane.left_neighbor.filter(|id| present.contains(id));
            lane.right_neighbor = lane.right_neighbor.filter(|id| present.contains(id));
        }
        // An edge's two ends (None: an empty edge).
        let ends = |edge: &[crate::map::MapPoint]| {
            edge.first().zip(edge.last()).map(|(a, b)| [a.xy(), b.xy()])
        };
        for crossing in map.pedestrian_crossings.values() {
            let (Some([a, b]), Some([c, d])) = (ends(&crossing.edge1), ends(&crossing.edge2))
            else {
                continue;
            };
            // Both edges the same way round, so that the walking axis joins their middles.
            let (c, d) = if crate::geometry::distance(a, c) <= crate::geometry::distance(a, d) {
                (c, d)
            } else {
                (d, c)
            };
            graph.crossings.push([a, b, c, d]);
        }
        graph.areas = map
            .drivable_areas
            .values()
            .map(|area| area.area_boundary.iter().map(|p| p.xy()).collect())
            .collect();
        let starts: Vec<i64> = graph
            .lanes
            .values()
            .filter(|lane| {
                matches!(lane.lane_type, "VEHICLE" | "BUS")
                    && !lane.is_intersection
                    && !lane.successors.is_empty()
            })
            .map(|lane| lane.id)
            .collect();
        if starts.is_empty() {
            return Err(DataError::MapJson {
                path: source.to_path_buf(),
                message: "no vehicle lane with a successor to simulate traffic on".into(),
            });
        }
        Ok(Self {
            source: source.to_path_buf(),
            city: city.to_string(),
            map,
            graph,
            starts,
        })
    }

    /// Reads a map JSON; its city comes from its name (sensor-log maps) or from the
    /// scenario parquet beside it (scenario maps).
    pub fn load(path: &Path) -> Result<Self> {
        let map = ArgoverseMap::from_json_file(path)?;
        let city = match city_from_map_name(path) {
            Some(city) => city.to_string(),
            None => city_of_scenario_beside(path)?,
        };
        Self::from_map(path, &city, map)
    }

    /// Every map JSON (`log_map_archive_*.json`) under `root`, in name order; an
    /// error names the first unreadable one or says that there is none.
    pub fn discover(root: &Path) -> Result<Vec<Self>> {
        let mut files = Vec::new();
        collect_map_files(root, &mut files)?;
        files.sort();
        if files.is_empty() {
            return Err(DataError::MapJson {
                path: root.to_path_buf(),
                message: "no map (`log_map_archive_*.json`) found".into(),
            });
        }
        files.iter().map(|file| Self::load(file)).collect()
    }

    /// The lane graph's bounding box: (min x, min y), (max x, max y).
    pub fn extent(&self) -> ([f64; 2], [f64; 2]) {
        let mut low = [f64::INFINITY; 2];
        let mut high = [f64::NEG_INFINITY; 2];
        for point in self.graph.lanes.values().flat_map(|lane| &lane.points) {
            for axis in 0..2 {
                low[axis] = low[axis].min(point[axis]);
                high[axis] = high[axis].max(point[axis]);
            }
        }
        (low, high)
    }

    /// Number of lane segments.
    pub fn lane_count(&self) -> usize {
        self.graph.lanes.len()
    }

    /// The scene's map: the whole lane graph, with traffic starting within
    /// [`START_RADIUS`] of `center` and crosswalks, sidewalks and kerbs around it.
    fn around(&self, center: [f64; 2], rng: &mut StdRng) -> SynthMap {
        let near = |points: &[[f64; 2]], radius: f64| {
            points
                .iter()
                .any(|p| crate::geometry::distance(*p, center) < radius)
        };
        let mut map = self.graph.clone();
        map.entry_lanes = self
            .starts
            .iter()
            .copied()
            .filter(|id| near(&self.graph.lanes[id].points, START_RADIUS))
            .collect();
        map.bike_entry_lanes = self
            .graph
            .lanes
            .values()
            .filter(|lane| {
                lane.lane_type == "BIKE"
                    && !lane.is_intersection
                    && near(&lane.points, SURROUNDINGS_RADIUS)
            })
            .map(|lane| lane.id)
            .collect();
        map.crossings.retain(|quad| near(quad, SURROUNDINGS_RADIUS));
        // Outer lanes (no right neighbour) outside intersections whose right side is
        // the edge of the drivable area: the kerb beside them (inside it), and the
        // sidewalk beyond (outside it) — not the middle of a divided road whose map
        // lacks a neighbour link.
        let drivable = |p: [f64; 2]| {
            self.graph
                .areas
                .iter()
                .any(|area| crate::geometry::point_in_polygon(p, area))
        };
        for lane in self.graph.lanes.values() {
            let outer = matches!(lane.lane_type, "VEHICLE" | "BUS")
                && !lane.is_intersection
                && lane.right_neighbor.is_none()
                && crate::geometry::polyline_length(&lane.points) > 8.0
                && near(&lane.points, SURROUNDINGS_RADIUS);
            if !outer {
                continue;
            }
            let kerb = offset_polyline(&lane.points, lane.width / 2.0 + 1.1);
            let sidewalk = offset_polyline(&lane.points, lane.width / 2.0 + 2.8);
            let middle = sidewalk.len() / 2;
            if drivable(kerb[middle]) && !drivable(sidewalk[middle]) {
                map.kerbs.push(kerb);
                map.sidewalks.push(sidewalk);
            }
        }
        map.stop_controlled = rng.random_bool(0.15);
        map.speed_range = (8.0, 19.0);
        map
    }
}

/// The city column of the scenario parquet that has the map's id.
fn city_of_scenario_beside(map: &Path) -> Result<String> {
    let id = map
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_prefix("log_map_archive_"))
        .and_then(|n| n.strip_suffix(".json"))
        .unwrap_or_default();
    let parquet = map.with_file_name(format!("scenario_{id}.parquet"));
    let unknown = || {
        DataError::MapJson {
        path: map.to_path_buf(),
        message: format!(
            "cannot tell its city: no `scenario_{id}.parquet` with a city beside it, and it is not named `log_map_archive_<log>____<CITY>_city_<n>.json`"
        ),
    }
    };
    if !parquet.is_file() {
        return Err(unknown());
    }
    crate::av2_parquet::load_scenario_parquet(&parquet)?
        .city
        .ok_or_else(unknown)
}

fn collect_map_files(folder: &Path, files: &mut Vec<PathBuf>) -> Result<()> {
    let metadata = std::fs::metadata(folder).map_err(|e| DataError::io(folder, e))?;
    if metadata.is_file() {
        files.push(folder.to_path_buf());
        return Ok(());
    }
    let entries = std::fs::read_dir(folder).map_err(|e| DataError::io(folder, e))?;
    for entry in entries {
        let path = entry.map_err(|e| DataError::io(folder, e))?.path();
        if path.is_dir() {
            collect_map_files(&path, files)?;
        } else if path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("log_map_archive_") && n.ends_with(".json"))
        {
            files.push(path);
        }
    }
    Ok(())
}

/// The map of a scene, cropped as AV2's are: the lanes, crosswalks and drivable
/// areas within `radius` of the focal and scored tracks (their references to lanes
/// outside the crop stay, as in the dataset).
fn crop(map: &ArgoverseMap, anchors: &[[f64; 2]], radius: f64) -> ArgoverseMap {
    let keep = |points: &[crate::map::MapPoint]| {
        points.iter().any(|p| {
            anchors
                .iter()
                .any(|a| (p.x - a[0]).abs() < radius && (p.y - a[1]).abs() < radius)
        })
    };
    ArgoverseMap {
        lane_segments: map
            .lane_segments
            .iter()
            .filter(|(_, lane)| keep(&lane.centerline))
            .map(|(id, lane)| (id.clone(), lane.clone()))
            .collect(),
        pedestrian_crossings: map
            .pedestrian_crossings
            .iter()
            .filter(|(_, c)| keep(&c.edge1) || keep(&c.edge2))
            .map(|(id, c)| (id.clone(), c.clone()))
            .collect::<BTreeMap<_, _>>(),
        drivable_areas: map
            .drivable_areas
            .iter()
            .filter(|(_, area)| keep(&area.area_boundary))
            .map(|(id, area)| (id.clone(), area.clone()))
            .collect(),
    }
}

/// Generates the scene of `seed` on `network`: traffic around a random start point
/// (another one is tried when no focal track can be routed for the whole 11 s from
/// it), the map cropped around the focal and scored tracks. An error names the map
/// when none of [`START_ATTEMPTS`] start points works.
pub fn generate_on_network(
    network: &RoadNetwork,
    seed: u64,
    config: &SynthConfig,
) -> Result<SynthScene> {
    let mut rng = StdRng::seed_from_u64(seed.wrapping_mul(0xA24B_AED4_963E_E407) ^ 0x0ad5);
    for _ in 0..START_ATTEMPTS {
        let lane = &network.graph.lanes[&network.starts[rng.random_range(0..network.starts.len())]];
        let center = lane.points[rng.random_range(0..lane.points.len())];
        let mut map = network.around(center, &mut rng);
        map.rules = map.rules.with_crosswalks(config.real_map_crosswalks);
        map.rules.intersection_speed = config.real_map_intersection_speed;
        map.rules.keep_drawn_speed = config.real_map_keep_drawn_speed;
        map.rules.speed_change_share = config.real_map_speed_change_share;
        // No draw at all with no signals: those scenes stay what they were.
        if config.real_map_signals > 0.0
            && !map.stop_controlled
            && rng.random_bool(config.real_map_signals.min(1.0))
        {
            map.signals = SignalPlan::draw(&map, &mut rng);
        }
        let (focal_id, tracks) = populate(&map, config, &mut rng);
        let focal_complete = tracks
            .iter()
            .any(|t| t.track_id == focal_id && t.states.len() == STEPS);
        if !focal_complete {
            continue;
        }
        let anchors: Vec<[f64; 2]> = tracks
            .iter()
            .filter(|t| matches!(t.category, ObjectCategory::Focal | ObjectCategory::Scored))
            .flat_map(|t| t.states.iter().step_by(5).map(|s| s.position))
            .collect();
        let cropped = crop(&network.map, &anchors, config.map_crop_radius);
        return Ok(scene(
            cropped,
            Some(network.city.clone()),
            focal_id,
            tracks,
            &mut rng,
        ));
    }
    Err(DataError::MapJson {
        path: network.source.clone(),
        message: format!(
            "no focal road user could be routed for the whole {} s from {START_ATTEMPTS} start points: the map is too small or its lanes have no successors",
            STEPS / 10
        ),
    })
}

#[cfg(test)]
#[path = "real_roads_tests.rs"]
mod tests;
