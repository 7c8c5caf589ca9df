//! Synthetic AV2 scenarios, written in the exact on-disk format of the dataset
//! (`scenario_<id>.parquet` with the AV2 columns and dtypes, and
//! `log_map_archive_<id>.json`), so the whole pipeline runs and is tested without
//! the real dataset.
//!
//! Maps are procedural: 3- and 4-way intersections with straight, left- and
//! right-turn connector lanes, and multi-lane straight or curved roads; lanes carry
//! boundaries with mark types, neighbours, successors and predecessors; crosswalks
//! and drivable areas are included. Vehicles follow routes through the lane graph,
//! pick a random successor at intersections (straight / left / right), change lanes
//! on multi-lane roads, and control their speed with the intelligent driver model
//! (car following) plus a random change of desired speed (speeding up / braking), so
//! the future is genuinely multimodal. Pedestrians, cyclists, parked and static
//! objects, sensor-like noise and tracks that appear and disappear are added. Every
//! scene has one focal track and several scored tracks. Deterministic by seed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

use crate::atomic::write_atomic;
use crate::error::{DataError, Result};
use crate::map::{ArgoverseMap, DrivableArea, LaneSegment, MapPoint, PedestrianCrossing};
use crate::parquet_io::write_scenario_parquet;
use crate::scenario::{ObjectCategory, ObjectType, Scenario, Track, TrackState};

const LANE_WIDTH: f64 = 3.6;
const DT: f64 = 0.1;
const STEPS: usize = 110;
const OBSERVED_STEPS: usize = 50;
/// Bumper-to-bumper length subtracted from a leader's centre distance (metres).
const VEHICLE_LENGTH: f64 = 4.5;

/// Settings of the generator.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Number of extra (unscored) vehicles besides the focal and scored ones.
    pub background_vehicles: usize,
    /// Scored tracks per scene (besides the focal track).
    pub scored_tracks: usize,
    pub pedestrians: usize,
    /// Position noise (standard deviation, metres).
    pub position_noise: f64,
    /// Heading noise (standard deviation, radians).
    pub heading_noise: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            background_vehicles: 8,
            scored_tracks: 3,
            pedestrians: 3,
            position_noise: 0.05,
            heading_noise: 0.02,
        }
    }
}

/// A lane of the procedural map with its graph links.
#[derive(Debug, Clone)]
struct Lane {
    id: i64,
    points: Vec<[f64; 2]>,
    lane_type: &'static str,
    left_mark: &'static str,
    right_mark: &'static str,
    is_intersection: bool,
    successors: Vec<i64>,
    predecessors: Vec<i64>,
    left_neighbor: Option<i64>,
    right_neighbor: Option<i64>,
}

/// The procedural map before conversion to the AV2 layout.
#[derive(Debug, Clone, Default)]
struct SynthMap {
    lanes: BTreeMap<i64, Lane>,
    crossings: Vec<[[f64; 2]; 4]>,
    areas: Vec<Vec<[f64; 2]>>,
    /// Lanes on which a vehicle may start, with the distance available before the
    /// lane's end (used to place vehicles).
    entry_lanes: Vec<i64>,
    /// Sidewalk lines for pedestrians.
    sidewalks: Vec<[[f64; 2]; 2]>,
}

fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}
fn scale(a: [f64; 2], k: f64) -> [f64; 2] {
    [a[0] * k, a[1] * k]
}
fn unit(angle: f64) -> [f64; 2] {
    [angle.cos(), angle.sin()]
}
/// The right-hand normal of a direction.
fn right_of(d: [f64; 2]) -> [f64; 2] {
    [d[1], -d[0]]
}

fn line(a: [f64; 2], b: [f64; 2], spacing: f64) -> Vec<[f64; 2]> {
    let length = crate::geometry::distance(a, b);
    let n = ((length / spacing).ceil() as usize).max(1);
    (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
        })
        .collect()
}

/// A cubic Hermite curve from `a` (direction `da`) to `b` (direction `db`).
fn hermite(a: [f64; 2], da: [f64; 2], b: [f64; 2], db: [f64; 2], points: usize) -> Vec<[f64; 2]> {
    let chord = crate::geometry::distance(a, b);
    let (ta, tb) = (scale(da, chord), scale(db, chord));
    (0..=points)
        .map(|i| {
            let t = i as f64 / points as f64;
            let (t2, t3) = (t * t, t * t * t);
            let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
            let h10 = t3 - 2.0 * t2 + t;
            let h01 = -2.0 * t3 + 3.0 * t2;
            let h11 = t3 - t2;
            [
                h00 * a[0] + h10 * ta[0] + h01 * b[0] + h11 * tb[0],
                h00 * a[1] + h10 * ta[1] + h01 * b[1] + h11 * tb[1],
            ]
        })
        .collect()
}

/// Offsets a polyline sideways (positive = to the right of travel).
fn offset_polyline(points: &[[f64; 2]], offset: f64) -> Vec<[f64; 2]> {
    (0..points.len())
        .map(|i| {
            let a = points[i.saturating_sub(1)];
            let b = points[(i + 1).min(points.len() - 1)];
            let d = [b[0] - a[0], b[1] - a[1]];
            let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
            let r = right_of([d[0] / n, d[1] / n]);
            add(points[i], scale(r, offset))
        })
        .collect()
}

struct IdSource(i64);
impl IdSource {
    fn next(&mut self) -> i64 {
        self.0 += 1;
        self.0
    }
}

impl SynthMap {
    fn new_lane(
        &mut self,
        ids: &mut IdSource,
        points: Vec<[f64; 2]>,
        left_mark: &'static str,
        right_mark: &'static str,
        is_intersection: bool,
    ) -> i64 {
        let id = ids.next();
        self.lanes.insert(
            id,
            Lane {
                id,
                points,
                lane_type: "VEHICLE",
                left_mark,
                right_mark,
                is_intersection,
                successors: vec![],
                predecessors: vec![],
                left_neighbor: None,
                right_neighbor: None,
            },
        );
        id
    }

    fn link(&mut self, from: i64, to: i64) {
        if let Some(lane) = self.lanes.get_mut(&from) {
            lane.successors.push(to);
        }
        if let Some(lane) = self.lanes.get_mut(&to) {
            lane.predecessors.push(from);
        }
    }

    fn neighbors(&mut self, left: i64, right: i64) {
        if let Some(lane) = self.lanes.get_mut(&left) {
            lane.right_neighbor = Some(right);
        }
        if let Some(lane) = self.lanes.get_mut(&right) {
            lane.left_neighbor = Some(left);
        }
    }

    /// Builds the lanes of one direction of a road: `lanes` parallel lanes along the
    /// centre polyline (direction of travel), each split into pieces of `piece`
    /// points. Returns the lane ids per piece, innermost lane first.
    fn directional_road(
        &mut self,
        ids: &mut IdSource,
        center: &[[f64; 2]],
        lanes: usize,
        pieces: usize,
        lane_type: &'static str,
    ) -> Vec<Vec<i64>> {
        let mut grid = vec![Vec::new(); pieces];
        let n = center.len();
        for lane in 0..lanes {
            let centerline = offset_polyline(center, (lane as f64 + 0.5) * LANE_WIDTH);
            let left_mark = if lane == 0 {
                "DOUBLE_SOLID_YELLOW"
            } else {
                "DASHED_WHITE"
            };
            let right_mark = if lane + 1 == lanes {
                "SOLID_WHITE"
            } else {
                "DASHED_WHITE"
            };
            let mut previous: Option<i64> = None;
            for (piece, row) in grid.iter_mut().enumerate() {
                let start = piece * (n - 1) / pieces;
                let end = (piece + 1) * (n - 1) / pieces;
                let id = self.new_lane(
                    ids,
                    centerline[start..=end].to_vec(),
                    left_mark,
                    right_mark,
                    false,
                );
                if let Some(lane) = self.lanes.get_mut(&id) {
                    lane.lane_type = lane_type;
                }
                if let Some(p) = previous {
                    self.link(p, id);
                }
                previous = Some(id);
                row.push(id);
            }
        }
        for row in &grid {
            for pair in row.windows(2) {
                self.neighbors(pair[0], pair[1]);
            }
        }
        grid
    }

    /// An intersection with arms at the given angles (3 or 4), `lanes` per direction.
    fn intersection(
        rng: &mut StdRng,
        ids: &mut IdSource,
        origin: [f64; 2],
        arm_angles: &[f64],
        lanes: usize,
    ) -> Self {
        let mut map = SynthMap::default();
        let inner = 7.0 + lanes as f64 * LANE_WIDTH;
        let arm_length = 100.0;
        // Per arm: incoming lanes (towards the centre) and outgoing ones.
        let mut incoming_ends: Vec<Vec<i64>> = Vec::new();
        let mut outgoing_starts: Vec<Vec<i64>> = Vec::new();
        for &angle in arm_angles {
            let u = unit(angle);
            let far = add(origin, scale(u, inner + arm_length));
            let near = add(origin, scale(u, inner));
            let incoming_center = line(far, near, 2.0);
            let outgoing_center = line(near, far, 2.0);
            let incoming = map.directional_road(ids, &incoming_center, lanes, 2, "VEHICLE");
            let outgoing = map.directional_road(ids, &outgoing_center, lanes, 2, "VEHICLE");
            map.entry_lanes.extend(incoming[0].iter().copied());
            map.entry_lanes.extend(incoming[1].iter().copied());
            incoming_ends.push(incoming[1].clone());
            outgoing_starts.push(outgoing[0].clone());
            // Crosswalk across the arm just outside the intersection.
            let half = lanes as f64 * LANE_WIDTH + 1.0;
            let r = right_of(u);
            let a = add(origin, scale(u, inner - 1.0));
            let b = add(origin, scale(u, inner - 4.0));
            map.crossings.push([
                add(a, scale(r, -half)),
                add(a, scale(r, half)),
                add(b, scale(r, -half)),
                add(b, scale(r, half)),
            ]);
            // Drivable area of the arm.
            let width = lanes as f64 * LANE_WIDTH + 0.5;
            map.areas.push(vec![
                add(near, scale(r, -width)),
                add(far, scale(r, -width)),
                add(far, scale(r, width)),
                add(near, scale(r, width)),
            ]);
            // Sidewalks on both sides.
            let side = width + 2.5;
            map.sidewalks
                .push([add(near, scale(r, side)), add(far, scale(r, side))]);
            map.sidewalks
                .push([add(far, scale(r, -side)), add(near, scale(r, -side))]);
        }
        let box_half = inner;
        map.areas.push(vec![
            add(origin, [-box_half, -box_half]),
            add(origin, [box_half, -box_half]),
            add(origin, [box_half, box_half]),
            add(origin, [-box_half, box_half]),
        ]);
        // Connectors: straight (same lane index), left (innermost), right (outermost).
        for (a, &angle_a) in arm_angles.iter().enumerate() {
            let travel_in = angle_a + std::f64::consts::PI;
            for (b, &angle_b) in arm_angles.iter().enumerate() {
                if a == b {
                    continue;
                }
                let turn = crate::geometry::wrap_angle(angle_b - travel_in);
                let pairs: Vec<(usize, usize)> = if turn.abs() < 0.5 {
                    (0..lanes).map(|i| (i, i)).collect()
                } else if turn > 0.0 {
                    vec![(0, 0)]
                } else {
                    vec![(lanes - 1, lanes - 1)]
                };
                for (from_lane, to_lane) in pairs {
                    let from = incoming_ends[a][from_lane];
                    let to = outgoing_starts[b][to_lane];
                    let start = *map.lanes[&from].points.last().expect("lane has points");
                    let end = map.lanes[&to].points[0];
                    let points = hermite(start, unit(travel_in), end, unit(angle_b), 12);
                    let id = map.new_lane(ids, points, "NONE", "NONE", true);
                    map.link(from, id);
                    map.link(id, to);
                }
            }
        }
        let _ = rng;
        map
    }

    /// A straight or curved road with `lanes` per direction and a bike lane option.
    fn road(rng: &mut StdRng, ids: &mut IdSource, origin: [f64; 2], lanes: usize) -> Self {
        let mut map = SynthMap::default();
        let angle: f64 = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let curvature: f64 = if rng.random_bool(0.5) {
            rng.random_range(-1.0 / 120.0..1.0 / 120.0)
        } else {
            0.0
        };
        let length = 300.0;
        let n = 150;
        let mut center = Vec::with_capacity(n + 1);
        let mut heading = angle;
        let mut p = add(origin, scale(unit(angle), -length / 2.0));
        for _ in 0..=n {
            center.push(p);
            p = add(p, scale(unit(heading), length / n as f64));
            heading += curvature * length / n as f64;
        }
        let reverse: Vec<[f64; 2]> = center.iter().rev().copied().collect();
        let forward = map.directional_road(ids, &center, lanes, 5, "VEHICLE");
        let backward = map.directional_road(ids, &reverse, lanes, 5, "VEHICLE");
        for row in forward.iter().chain(backward.iter()).take(3) {
            map.entry_lanes.extend(row.iter().copied());
        }
        map.entry_lanes
            .extend(backward.iter().take(2).flatten().copied());
        let width = lanes as f64 * LANE_WIDTH + 0.5;
        let left = offset_polyline(&center, -width);
        let right = offset_polyline(&center, width);
        let mut area: Vec<[f64; 2]> = left.clone();
        area.extend(right.iter().rev());
        map.areas.push(area);
        map.sidewalks.push([
            offset_polyline(&center, width + 2.5)[0],
            offset_polyline(&center, width + 2.5)[n],
        ]);
        map.sidewalks.push([left[n], left[0]]);
        // A mid-block crosswalk.
        let mid = center[n / 2];
        let d = unit(angle + curvature * length / 2.0);
        let r = right_of(d);
        map.crossings.push([
            add(mid, scale(r, -width)),
            add(mid, scale(r, width)),
            add(add(mid, scale(d, 3.0)), scale(r, -width)),
            add(add(mid, scale(d, 3.0)), scale(r, width)),
        ]);
        map
    }

    fn to_av2(&self) -> ArgoverseMap {
        let point = |p: &[f64; 2]| MapPoint {
            x: round2(p[0]),
            y: round2(p[1]),
            z: 0.0,
        };
        let mut lane_segments = BTreeMap::new();
        for lane in self.lanes.values() {
            let half = LANE_WIDTH / 2.0;
            lane_segments.insert(
                lane.id.to_string(),
                LaneSegment {
                    id: lane.id,
                    centerline: lane.points.iter().map(point).collect(),
                    left_lane_boundary: offset_polyline(&lane.points, -half)
                        .iter()
                        .map(point)
                        .collect(),
                    right_lane_boundary: offset_polyline(&lane.points, half)
                        .iter()
                        .map(point)
                        .collect(),
                    lane_type: lane.lane_type.to_string(),
                    left_lane_mark_type: lane.left_mark.to_string(),
                    right_lane_mark_type: lane.right_mark.to_string(),
                    is_intersection: lane.is_intersection,
                    predecessors: lane.predecessors.clone(),
                    successors: lane.successors.clone(),
                    left_neighbor_id: lane.left_neighbor,
                    right_neighbor_id: lane.right_neighbor,
                },
            );
        }
        let base = self.lanes.keys().max().copied().unwrap_or(0) + 1000;
        let pedestrian_crossings = self
            .crossings
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let id = base + i as i64;
                (
                    id.to_string(),
                    PedestrianCrossing {
                        id,
                        edge1: vec![point(&c[0]), point(&c[1])],
                        edge2: vec![point(&c[2]), point(&c[3])],
                    },
                )
            })
            .collect();
        let drivable_areas = self
            .areas
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let id = base + 500 + i as i64;
                (
                    id.to_string(),
                    DrivableArea {
                        id,
                        area_boundary: a.iter().map(point).collect(),
                    },
                )
            })
            .collect();
        ArgoverseMap {
            lane_segments,
            pedestrian_crossings,
            drivable_areas,
        }
    }
}

fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// A path through the lane graph with arc-length lookup.
#[derive(Debug, Clone)]
struct Route {
    points: Vec<[f64; 2]>,
    cumulative: Vec<f64>,
}

impl Route {
    fn new(points: Vec<[f64; 2]>) -> Self {
        let mut cumulative = vec![0.0];
        for w in points.windows(2) {
            let last = *cumulative.last().unwrap_or(&0.0);
            cumulative.push(last + crate::geometry::distance(w[0], w[1]));
        }
        Self { points, cumulative }
    }
    fn length(&self) -> f64 {
        *self.cumulative.last().unwrap_or(&0.0)
    }
    /// Position and heading at arc length `s`, shifted `lateral` metres to the left.
    fn pose(&self, s: f64, lateral: f64) -> ([f64; 2], f64) {
        let s = s.clamp(0.0, self.length());
        let i = match self.cumulative.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let (a, b) = (self.points[i], self.points[i + 1]);
        let span = (self.cumulative[i + 1] - self.cumulative[i]).max(1e-9);
        let t = ((s - self.cumulative[i]) / span).clamp(0.0, 1.0);
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
        (add(p, scale(right_of(unit(heading)), -lateral)), heading)
    }
}

/// Random route from a lane: follows random successors for at least `min_length` m.
fn random_route(
    map: &SynthMap,
    start: i64,
    min_length: f64,
    rng: &mut StdRng,
) -> (Route, Vec<i64>) {
    let mut lanes = vec![start];
    let mut points = map.lanes[&start].points.clone();
    let mut length = crate::geometry::polyline_length(&points);
    let mut current = start;
    while length < min_length {
        let successors = &map.lanes[&current].successors;
        if successors.is_empty() {
            break;
        }
        current = successors[rng.random_range(0..successors.len())];
        let next = &map.lanes[&current].points;
        length += crate::geometry::polyline_length(next);
        points.extend_from_slice(&next[1..]);
        lanes.push(current);
    }
    (Route::new(points), lanes)
}

/// A simulated vehicle.
struct Vehicle {
    route: Route,
    s: f64,
    speed: f64,
    desired_speed: f64,
    /// (step, new desired speed): a random change of plan.
    speed_change: Option<(usize, f64)>,
    /// Lane change: (start step, duration steps, lateral target).
    lane_change: Option<(usize, usize, f64)>,
    object_type: ObjectType,
    poses: Vec<([f64; 2], f64, f64)>,
}

impl Vehicle {
    fn lateral(&self, step: usize) -> f64 {
        match self.lane_change {
            Some((start, duration, target)) if step > start => {
                let t = ((step - start) as f64 / duration as f64).min(1.0);
                target * (3.0 * t * t - 2.0 * t * t * t)
            }
            _ => 0.0,
        }
    }
}

/// Simulates vehicles with IDM car following over `STEPS` steps.
fn simulate(vehicles: &mut [Vehicle]) {
    for step in 0..STEPS {
        let snapshot: Vec<([f64; 2], f64, f64)> = vehicles
            .iter()
            .map(|v| {
                let (p, h) = v.route.pose(v.s, v.lateral(step));
                (p, h, v.speed)
            })
            .collect();
        for (i, v) in vehicles.iter_mut().enumerate() {
            let (p, h, _) = snapshot[i];
            v.poses.push((p, h, v.speed));
            if let Some((at, speed)) = v.speed_change {
                if step == at {
                    v.desired_speed = speed;
                }
            }
            // Leader: nearest vehicle ahead within a lane-wide corridor.
            let (gap, leader_speed) =
                leader(&snapshot, i, p, h).unwrap_or((f64::INFINITY, v.speed));
            let (a_max, b_comf, s0, headway): (f64, f64, f64, f64) = (1.5, 2.0, 2.0, 1.2);
            let free = 1.0 - (v.speed / v.desired_speed.max(0.1)).powi(4);
            let interaction = if gap.is_finite() {
                let s_star = s0
                    + v.speed * headway
                    + v.speed * (v.speed - leader_speed) / (2.0 * (a_max * b_comf).sqrt());
                (s_star.max(0.0) / gap.max(0.5)).powi(2)
            } else {
                0.0
            };
            let accel = (a_max * (free - interaction)).clamp(-6.0, a_max);
            v.speed = (v.speed + accel * DT).max(0.0);
            v.s += v.speed * DT;
        }
    }
}

fn uuid_like(rng: &mut StdRng) -> String {
    let hex: Vec<char> = (0..32)
        .map(|_| char::from_digit(rng.random_range(0..16), 16).unwrap_or('0'))
        .collect();
    let s: String = hex.into_iter().collect();
    format!(
        "{}-{}-{}-{}-{}",
        &s[0..8],
        &s[8..12],
        &s[12..16],
        &s[16..20],
        &s[20..32]
    )
}

/// One generated scene.
pub struct SynthScene {
    pub scenario: Scenario,
    pub map: ArgoverseMap,
}

/// Generates the scene of a given seed.
pub fn generate_scene(seed: u64, config: &SynthConfig) -> SynthScene {
    let mut rng = StdRng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED);
    let mut ids = IdSource(rng.random_range(100_000_000..400_000_000));
    let origin = [
        rng.random_range(-3000.0..3000.0),
        rng.random_range(-3000.0..3000.0),
    ];
    let rotation: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let lanes = rng.random_range(1..=2);
    let kind = rng.random_range(0..10);
    let map = if kind < 5 {
        let angles: Vec<f64> = (0..4)
            .map(|i| rotation + i as f64 * std::f64::consts::FRAC_PI_2)
            .collect();
        SynthMap::intersection(&mut rng, &mut ids, origin, &angles, lanes)
    } else if kind < 8 {
        let angles: Vec<f64> = (0..3)
            .map(|i| rotation + i as f64 * std::f64::consts::FRAC_PI_2)
            .collect();
        SynthMap::intersection(&mut rng, &mut ids, origin, &angles, lanes)
    } else {
        let road_lanes = rng.random_range(2..=3);
        SynthMap::road(&mut rng, &mut ids, origin, road_lanes)
    };
    let pos_noise = Normal::new(0.0, config.position_noise.max(1e-9)).expect("valid noise");
    let heading_noise = Normal::new(0.0, config.heading_noise.max(1e-9)).expect("valid noise");

    // Vehicles: focal and scored first (full 110 steps), then background ones.
    let total = 1 + config.scored_tracks + config.background_vehicles;
    let mut vehicles: Vec<Vehicle> = Vec::with_capacity(total);
    let mut attempts = 0;
    while vehicles.len() < total && attempts < total * 20 {
        attempts += 1;
        let important = vehicles.len() <= config.scored_tracks;
        let start = map.entry_lanes[rng.random_range(0..map.entry_lanes.len())];
        let speed: f64 = if important {
            rng.random_range(5.0..12.0)
        } else {
            rng.random_range(2.0..13.0)
        };
        let (route, route_lanes) = random_route(&map, start, 40.0 + speed * 12.0, &mut rng);
        let first_len = crate::geometry::polyline_length(&map.lanes[&start].points);
        let s = rng.random_range(0.0..first_len.max(1.0) * 0.9);
        let (p, _) = route.pose(s, 0.0);
        // Keep a safe distance from vehicles already placed.
        let clash = vehicles.iter().any(|v| {
            let (q, _) = v.route.pose(v.s, 0.0);
            crate::geometry::distance(p, q) < 9.0
        });
        if clash || (important && route.length() - s < speed * 11.5 + 5.0) {
            continue;
        }
        let object_type = if !important && rng.random_bool(0.1) {
            ObjectType::Bus
        } else if !important && rng.random_bool(0.08) {
            ObjectType::Cyclist
        } else {
            ObjectType::Vehicle
        };
        let desired = if object_type == ObjectType::Cyclist {
            rng.random_range(3.0..6.0)
        } else {
            (speed + rng.random_range(-1.0..3.0)).max(2.0)
        };
        let speed_change = if rng.random_bool(0.35) {
            let at = rng.random_range(30..80);
            let new_speed = if rng.random_bool(0.5) {
                desired * rng.random_range(0.0..0.5)
            } else {
                desired * rng.random_range(1.2..1.6)
            };
            Some((at, new_speed))
        } else {
            None
        };
        // Lane change onto an existing neighbour of the starting lane.
        let lane = &map.lanes[&start];
        let lane_change = if !lane.is_intersection && rng.random_bool(0.3) && route_lanes.len() <= 3
        {
            let options: Vec<f64> = [
                (lane.left_neighbor, LANE_WIDTH),
                (lane.right_neighbor, -LANE_WIDTH),
            ]
            .iter()
            .filter_map(|(n, d)| n.map(|_| *d))
            .collect();
            (!options.is_empty()).then(|| {
                (
                    rng.random_range(20..70),
                    rng.random_range(25..45),
                    options[rng.random_range(0..options.len())],
                )
            })
        } else {
            None
        };
        vehicles.push(Vehicle {
            route,
            s,
            speed,
            desired_speed: desired,
            speed_change,
            lane_change,
            object_type,
            poses: Vec::with_capacity(STEPS),
        });
    }
    simulate(&mut vehicles);

    let mut tracks = Vec::new();
    let mut next_track = rng.random_range(10_000..200_000);
    let mut make_id = || {
        next_track += 1;
        next_track.to_string()
    };
    let focal_id = make_id();
    for (i, v) in vehicles.iter().enumerate() {
        let important = i <= config.scored_tracks;
        let (first, last) = if important || rng.random_bool(0.6) {
            (0, STEPS - 1)
        } else if rng.random_bool(0.5) {
            (rng.random_range(0..40), STEPS - 1)
        } else {
            (0, rng.random_range(55..STEPS))
        };
        let category = if i == 0 {
            ObjectCategory::Focal
        } else if important {
            ObjectCategory::Scored
        } else if first == 0 && last == STEPS - 1 {
            ObjectCategory::Unscored
        } else {
            ObjectCategory::Fragment
        };
        let track_id = if i == 0 { focal_id.clone() } else { make_id() };
        let states = (first..=last)
            .map(|step| {
                let (p, h, speed) = v.poses[step];
                let noisy_heading = h + heading_noise.sample(&mut rng);
                TrackState {
                    timestep: step,
                    observed: step < OBSERVED_STEPS,
                    position: [
                        p[0] + pos_noise.sample(&mut rng),
                        p[1] + pos_noise.sample(&mut rng),
                    ],
                    heading: crate::geometry::wrap_angle(noisy_heading),
                    velocity: [
                        speed * h.cos() + pos_noise.sample(&mut rng),
                        speed * h.sin() + pos_noise.sample(&mut rng),
                    ],
                }
            })
            .collect();
        tracks.push(Track {
            track_id,
            object_type: v.object_type,
            category,
            states,
        });
    }
    // Pedestrians along sidewalks or across crosswalks.
    for _ in 0..config.pedestrians {
        let (a, b) = if !map.crossings.is_empty() && rng.random_bool(0.4) {
            let c = map.crossings[rng.random_range(0..map.crossings.len())];
            if rng.random_bool(0.5) {
                (c[0], c[1])
            } else {
                (c[1], c[0])
            }
        } else {
            let w = map.sidewalks[rng.random_range(0..map.sidewalks.len())];
            (w[0], w[1])
        };
        let route = Route::new(vec![a, b]);
        let speed = rng.random_range(0.8..1.6);
        let mut s = rng.random_range(0.0..route.length() * 0.5);
        let stops_at = rng.random_range(40..STEPS + 40);
        let states = (0..STEPS)
            .map(|step| {
                let (p, h) = route.pose(s, 0.0);
                let moving = step < stops_at && s < route.length();
                if moving {
                    s += speed * DT;
                }
                let v = if moving { speed } else { 0.0 };
                TrackState {
                    timestep: step,
                    observed: step < OBSERVED_STEPS,
                    position: [
                        p[0] + pos_noise.sample(&mut rng),
                        p[1] + pos_noise.sample(&mut rng),
                    ],
                    heading: crate::geometry::wrap_angle(h + heading_noise.sample(&mut rng) * 3.0),
                    velocity: [v * h.cos(), v * h.sin()],
                }
            })
            .collect();
        tracks.push(Track {
            track_id: make_id(),
            object_type: ObjectType::Pedestrian,
            category: ObjectCategory::Unscored,
            states,
        });
    }
    // Parked vehicles and static objects on the shoulder (observed only in the past).
    for k in 0..rng.random_range(1..4) {
        let w = map.sidewalks[rng.random_range(0..map.sidewalks.len())];
        let t: f64 = rng.random_range(0.1..0.9);
        let p = [
            w[0][0] + t * (w[1][0] - w[0][0]),
            w[0][1] + t * (w[1][1] - w[0][1]),
        ];
        let h = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
        let object_type = if k % 2 == 0 {
            ObjectType::Static
        } else {
            ObjectType::Vehicle
        };
        let steps = rng.random_range(10..OBSERVED_STEPS);
        let states = (0..steps)
            .map(|step| TrackState {
                timestep: step,
                observed: true,
                position: [
                    p[0] + pos_noise.sample(&mut rng),
                    p[1] + pos_noise.sample(&mut rng),
                ],
                heading: h,
                velocity: [0.0, 0.0],
            })
            .collect();
        tracks.push(Track {
            track_id: make_id(),
            object_type,
            category: ObjectCategory::Fragment,
            states,
        });
    }
    let scenario_id = uuid_like(&mut rng);
    let start_timestamp =
        315_970_000_000_000_000.0 + (rng.random_range(0..1_000_000_000u64) as f64) * 1e3;
    let scenario = Scenario {
        scenario_id,
        city: Some(
            [
                "austin",
                "miami",
                "pittsburgh",
                "dearborn",
                "washington-dc",
                "palo-alto",
            ][rng.random_range(0..6)]
            .to_string(),
        ),
        focal_track_id: focal_id,
        // The dataset's own files carry neither (only the av2-api test file does).
        map_id: None,
        slice_id: None,
        start_timestamp: Some(start_timestamp),
        end_timestamp: Some(start_timestamp + 10.9e9),
        num_timestamps: Some(STEPS),
        warnings: Vec::new(),
        tracks,
    };
    SynthScene {
        scenario,
        map: map.to_av2(),
    }
}

/// The vehicle that `snapshot[me]` (at `p`, heading `h`) follows: the nearest by
/// centre distance ahead within 60 m in a 1.8 m corridor; returns the bumper-to-bumper
/// gap and its speed.
fn leader(snapshot: &[([f64; 2], f64, f64)], me: usize, p: [f64; 2], h: f64) -> Option<(f64, f64)> {
    let d = unit(h);
    let mut best: Option<(f64, f64)> = None;
    for (j, (q, _, speed)) in snapshot.iter().enumerate() {
        if j == me {
            continue;
        }
        let rel = [q[0] - p[0], q[1] - p[1]];
        let ahead = rel[0] * d[0] + rel[1] * d[1];
        let side = (rel[0] * d[1] - rel[1] * d[0]).abs();
        if ahead > 0.0 && ahead < 60.0 && side < 1.8 && best.is_none_or(|(b, _)| ahead < b) {
            best = Some((ahead, *speed));
        }
    }
    best.map(|(ahead, speed)| (ahead - VEHICLE_LENGTH, speed))
}

/// Writes one scene as `<split>/<id>/scenario_<id>.parquet` + `log_map_archive_<id>.json`.
pub fn write_scene(scene: &SynthScene, split: &Path) -> Result<PathBuf> {
    let id = &scene.scenario.scenario_id;
    let folder = split.join(id);
    std::fs::create_dir_all(&folder).map_err(|e| DataError::io(&folder, e))?;
    write_scenario_parquet(
        &scene.scenario,
        &folder.join(format!("scenario_{id}.parquet")),
    )?;
    let map_path = folder.join(format!("log_map_archive_{id}.json"));
    write_atomic(&map_path, scene.map.to_json_string().as_bytes())
        .map_err(|e| DataError::io(&map_path, e))?;
    Ok(folder)
}

/// Generates `count` scenes with seeds `seed, seed+1, ...` into `split` in parallel;
/// `progress` is called once per finished scene.
pub fn write_split(
    split: &Path,
    count: usize,
    seed: u64,
    config: &SynthConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(split).map_err(|e| DataError::io(split, e))?;
    // polars' parquet writer uses deep stacks; give the workers room.
    let pool = rayon::ThreadPoolBuilder::new()
        .stack_size(64 << 20)
        .build()
        .map_err(|e| DataError::Other(e.to_string()))?;
    pool.install(|| {
        use rayon::prelude::*;
        (0..count)
            .into_par_iter()
            .map(|i| {
                let scene = generate_scene(seed.wrapping_add(i as u64), config);
                let folder = write_scene(&scene, split)?;
                progress();
                Ok(folder)
            })
            .collect()
    })
}

/// Writes `count` synthetic sequences in the Argoverse 1 format into `split`
/// (`<split>/<n>.csv`, sequence ids `first_id, first_id + 1, ...`, scene seeds
/// `seed, seed + 1, ...`): each is the 5 s from 3 s before to 3 s after an AV2
/// scene's t0 (steps 30..80), so that AV1's t0 (step 19) is the scene's.
pub fn write_av1_split(
    split: &Path,
    count: usize,
    seed: u64,
    first_id: u64,
    config: &SynthConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<PathBuf>> {
    use crate::av1::{write_av1_csv, AV1_CURRENT_STEP, AV1_SEQUENCE_STEPS};
    std::fs::create_dir_all(split).map_err(|e| DataError::io(split, e))?;
    let first_step = 49 - AV1_CURRENT_STEP;
    use rayon::prelude::*;
    (0..count)
        .into_par_iter()
        .map(|i| {
            let mut scene = generate_scene(seed.wrapping_add(i as u64), config);
            // AV1 timestamps are seconds (AV2's are nanoseconds).
            scene.scenario.start_timestamp = scene
                .scenario
                .start_timestamp
                .map(|ns| ns / 1e9 + first_step as f64 * 0.1);
            let path = split.join(format!("{}.csv", first_id + i as u64));
            write_av1_csv(&scene.scenario, first_step, AV1_SEQUENCE_STEPS, &path)?;
            progress();
            Ok(path)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::leader;

    #[test]
    fn the_leader_is_the_nearest_vehicle_ahead() {
        // Me at the origin facing +x; ahead at 20 m (listed first) and at 17 m: the
        // 17 m one leads (the old search compared 17 with the first one's reduced
        // gap, 15.5, and kept the farther car). Behind and beside are ignored.
        let snapshot = [
            ([0.0, 0.0], 0.0, 10.0),
            ([20.0, 0.0], 0.0, 5.0),
            ([17.0, 0.5], 0.0, 3.0),
            ([-5.0, 0.0], 0.0, 9.0),
            ([8.0, 3.0], 0.0, 1.0),
        ];
        let (gap, speed) = leader(&snapshot, 0, [0.0, 0.0], 0.0).unwrap();
        assert_eq!(speed, 3.0);
        assert!((gap - (17.0 - super::VEHICLE_LENGTH)).abs() < 1e-12);
        assert!(leader(&snapshot[..1], 0, [0.0, 0.0], 0.0).is_none());
    }
}
