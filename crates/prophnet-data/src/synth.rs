//! Synthetic AV2 scenarios, written in the exact on-disk format of the dataset
//! (`scenario_<id>.parquet` with the AV2 columns and dtypes, and
//! `log_map_archive_<id>.json`), so the whole pipeline runs and is tested without
//! the real dataset.
//!
//! Maps are procedural: 3- and 4-way intersections (alone or two chained along one
//! road) with straight, left- and right-turn connector lanes, and multi-lane straight
//! or curved roads. Lanes carry boundaries with the mark types of the real maps
//! (yellow centre lines solid, dashed or one-sided, white lane lines), neighbours,
//! successors and predecessors; roads may have a bike lane at the kerb (with its own
//! intersection connectors) and a bus lane as the outer lane; crosswalks and drivable
//! areas are included. Vehicles follow routes through the lane graph, pick a random
//! successor at intersections, change lanes as real route switches (the path blends
//! onto the neighbour lane's route and continues on its successors), and control
//! their speed with the intelligent driver model: car following, stopping at the stop
//! line of an all-way-stop intersection for a while, yielding to pedestrians on
//! crosswalks, plus a random change of desired speed (speeding up / braking), so the
//! future is genuinely multimodal. Headings and velocities are those of the path
//! actually driven. Pedestrians (on sidewalks and crosswalks), cyclists (on bike
//! lanes), motorcyclists, buses, parked vehicles and static objects present at t0,
//! tracks that appear, disappear or have gaps, and tracking noise (white plus a
//! slowly drifting part) are added. The focal track is usually a vehicle, sometimes a
//! pedestrian, cyclist or motorcyclist. Every scene has one focal track and several
//! scored tracks. Deterministic by seed.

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
const BIKE_LANE_WIDTH: f64 = 1.8;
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
    /// Position noise (standard deviation, metres), independent per step.
    pub position_noise: f64,
    /// Slowly drifting position error of a track (standard deviation, metres; an
    /// AR(1) process with correlation 0.98 per step, as a tracker's box drifts). With
    /// the defaults the ground truth's mean |second difference| is close to the real
    /// AV2 scenes' (see the test `tracks_are_as_smooth_as_real_ones`).
    pub drift_noise: f64,
    /// Velocity noise (standard deviation, m/s).
    pub velocity_noise: f64,
    /// Heading noise (standard deviation, radians).
    pub heading_noise: f64,
    /// Shares of focal agents that are pedestrians, cyclists and motorcyclists (the
    /// rest are vehicles).
    pub focal_pedestrian: f64,
    pub focal_cyclist: f64,
    pub focal_motorcyclist: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            background_vehicles: 8,
            scored_tracks: 3,
            pedestrians: 4,
            position_noise: 0.003,
            drift_noise: 0.05,
            velocity_noise: 0.05,
            heading_noise: 0.02,
            focal_pedestrian: 0.07,
            focal_cyclist: 0.07,
            focal_motorcyclist: 0.04,
        }
    }
}

/// A lane of the procedural map with its graph links.
#[derive(Debug, Clone)]
struct Lane {
    id: i64,
    points: Vec<[f64; 2]>,
    width: f64,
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
#[derive(Debug, Clone)]
struct SynthMap {
    lanes: BTreeMap<i64, Lane>,
    /// Crosswalks: two edges across the road, [edge1 a, edge1 b, edge2 a, edge2 b].
    crossings: Vec<[[f64; 2]; 4]>,
    areas: Vec<Vec<[f64; 2]>>,
    /// Lanes on which a vehicle may start.
    entry_lanes: Vec<i64>,
    /// Bike lanes on which a cyclist may start.
    bike_entry_lanes: Vec<i64>,
    /// Sidewalk polylines for pedestrians.
    sidewalks: Vec<Vec<[f64; 2]>>,
    /// Kerb lines just outside the outer lane, where vehicles park.
    kerbs: Vec<Vec<[f64; 2]>>,
    /// Whether the intersections are all-way stops (vehicles stop at the line).
    stop_controlled: bool,
    /// Speeds of the focal and scored vehicles at the start (m/s): faster on roads
    /// between intersections.
    speed_range: (f64, f64),
}

impl Default for SynthMap {
    fn default() -> Self {
        Self {
            lanes: BTreeMap::new(),
            crossings: Vec::new(),
            areas: Vec::new(),
            entry_lanes: Vec::new(),
            bike_entry_lanes: Vec::new(),
            sidewalks: Vec::new(),
            kerbs: Vec::new(),
            stop_controlled: false,
            speed_range: (5.0, 12.0),
        }
    }
}

/// How one road is painted and divided.
#[derive(Debug, Clone, Copy)]
struct RoadStyle {
    /// Mark of the centre line, seen from the forward direction.
    center_mark: &'static str,
    /// A bike lane at the kerb, right of the outer vehicle lane.
    bike_lane: bool,
    /// The outer vehicle lane is a bus lane (multi-lane roads only).
    bus_lane: bool,
    /// Half the width of a median between the two directions (0 = undivided).
    median: f64,
    /// The piece after which the outer vehicle lane ends, merging into its left
    /// neighbour (a lane drop; multi-lane roads without a bike lane only).
    merge_piece: Option<usize>,
}

impl RoadStyle {
    /// The real maps' centre lines: mostly double solid yellow, also dashed yellow
    /// and the one-sided (dash-solid / solid-dash) passing-zone lines.
    fn random(rng: &mut StdRng, lanes: usize) -> Self {
        let center_mark = match rng.random_range(0..10) {
            0..=4 => "DOUBLE_SOLID_YELLOW",
            5..=6 => "DASHED_YELLOW",
            7..=8 => "DASH_SOLID_YELLOW",
            _ => "SOLID_DASH_YELLOW",
        };
        Self {
            center_mark,
            bike_lane: rng.random_bool(0.5),
            bus_lane: lanes >= 2 && rng.random_bool(0.25),
            median: if rng.random_bool(0.3) {
                rng.random_range(1.0..3.0)
            } else {
                0.0
            },
            merge_piece: None,
        }
    }
    /// The same road seen from the other direction: one-sided marks swap sides.
    fn reversed(self) -> Self {
        let center_mark = match self.center_mark {
            "DASH_SOLID_YELLOW" => "SOLID_DASH_YELLOW",
            "SOLID_DASH_YELLOW" => "DASH_SOLID_YELLOW",
            other => other,
        };
        Self {
            center_mark,
            ..self
        }
    }
    /// Width from the centre line to the outer edge of the kerb-side lane.
    fn half_width(&self, lanes: usize) -> f64 {
        self.median + lanes as f64 * LANE_WIDTH + if self.bike_lane { BIKE_LANE_WIDTH } else { 0.0 }
    }
}

/// The lanes of one direction of a road, per piece (in travel order).
struct DirectionalRoad {
    /// Vehicle lanes, innermost first.
    vehicle: Vec<Vec<i64>>,
    /// The bike lane per piece (empty without one).
    bike: Vec<i64>,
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

/// Distance from `p` to the segment a–b (the segment seen from `p`:
/// [`crate::geometry::closest_point_to_origin`]).
fn distance_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let relative = |q: [f64; 2]| [q[0] - p[0], q[1] - p[1]];
    let c = crate::geometry::closest_point_to_origin(relative(a), relative(b));
    c[0].hypot(c[1])
}

/// The walking line of a crosswalk (between the middles of its two edges' ends).
fn crossing_axis(c: &[[f64; 2]; 4]) -> ([f64; 2], [f64; 2]) {
    let mid = |p: [f64; 2], q: [f64; 2]| [(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0];
    (mid(c[0], c[2]), mid(c[1], c[3]))
}

struct IdSource(i64);
impl IdSource {
    fn next(&mut self) -> i64 {
        self.0 += 1;
        self.0
    }
}

/// Lane ids at the far end of one intersection arm (for chaining two intersections).
struct ArmEnds {
    /// First piece of the incoming lanes (vehicle lanes innermost first, then bike).
    incoming_start: Vec<i64>,
    /// Last piece of the outgoing lanes (same order).
    outgoing_end: Vec<i64>,
}

impl SynthMap {
    #[allow(clippy::too_many_arguments)]
    fn new_lane(
        &mut self,
        ids: &mut IdSource,
        points: Vec<[f64; 2]>,
        width: f64,
        lane_type: &'static str,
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
                width,
                lane_type,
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

    /// Builds the lanes of one direction of a road: `lanes` parallel vehicle lanes
    /// along the centre polyline (direction of travel) and the style's bike lane,
    /// each split into `pieces` linked pieces.
    fn directional_road(
        &mut self,
        ids: &mut IdSource,
        center: &[[f64; 2]],
        lanes: usize,
        pieces: usize,
        style: RoadStyle,
    ) -> DirectionalRoad {
        let mut vehicle = vec![Vec::new(); pieces];
        let mut bike = Vec::new();
        let n = center.len();
        let total = lanes + usize::from(style.bike_lane);
        let merge_piece = style
            .merge_piece
            .filter(|m| lanes >= 2 && !style.bike_lane && m + 1 < pieces);
        for lane in 0..total {
            let is_bike = lane == lanes;
            let (offset, width) = if is_bike {
                (
                    style.median + lanes as f64 * LANE_WIDTH + BIKE_LANE_WIDTH / 2.0,
                    BIKE_LANE_WIDTH,
                )
            } else {
                (style.median + (lane as f64 + 0.5) * LANE_WIDTH, LANE_WIDTH)
            };
            let centerline = offset_polyline(center, offset);
            // A dropped outer lane: its last piece tapers onto the left neighbour.
            let merge = merge_piece.filter(|_| !is_bike && lane + 1 == lanes);
            let neighbour_line = offset_polyline(center, offset - LANE_WIDTH);
            let lane_type = if is_bike {
                "BIKE"
            } else if style.bus_lane && lane + 1 == lanes {
                "BUS"
            } else {
                "VEHICLE"
            };
            let left_mark = if lane == 0 {
                style.center_mark
            } else if is_bike || (style.bus_lane && lane + 1 == lanes) {
                "SOLID_WHITE"
            } else {
                "DASHED_WHITE"
            };
            let right_mark = if is_bike {
                "NONE"
            } else if lane + 1 == lanes || (style.bus_lane && lane + 2 == lanes) {
                "SOLID_WHITE"
            } else {
                "DASHED_WHITE"
            };
            let mut previous: Option<i64> = None;
            for (piece, row) in vehicle.iter_mut().enumerate() {
                if merge.is_some_and(|m| piece > m) {
                    break;
                }
                let start = piece * (n - 1) / pieces;
                let end = (piece + 1) * (n - 1) / pieces;
                let points = if merge == Some(piece) {
                    (start..=end)
                        .map(|i| {
                            let t = (i - start) as f64 / (end - start).max(1) as f64;
                            let w = 3.0 * t * t - 2.0 * t * t * t;
                            let (a, b) = (centerline[i], neighbour_line[i]);
                            [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])]
                        })
                        .collect()
                } else {
                    centerline[start..=end].to_vec()
                };
                let id = self.new_lane(ids, points, width, lane_type, left_mark, right_mark, false);
                if let Some(p) = previous {
                    self.link(p, id);
                }
                previous = Some(id);
                if is_bike {
                    bike.push(id);
                } else {
                    row.push(id);
                }
            }
        }
        for row in &vehicle {
            for pair in row.windows(2) {
                self.neighbors(pair[0], pair[1]);
            }
        }
        // The merge: the tapered piece continues as the neighbour's next piece.
        if let Some(m) = merge_piece {
            let (from, to) = (vehicle[m][lanes - 1], vehicle[m + 1][lanes - 2]);
            self.link(from, to);
        }
        DirectionalRoad { vehicle, bike }
    }

    /// An intersection with arms at the given angles (3 or 4) and lengths, `lanes`
    /// per direction. Returns the map and each arm's far-end lanes.
    fn intersection(
        ids: &mut IdSource,
        origin: [f64; 2],
        arms: &[(f64, f64)],
        lanes: usize,
        style: RoadStyle,
    ) -> (Self, Vec<ArmEnds>) {
        let mut map = SynthMap::default();
        let inner = 7.0 + style.half_width(lanes);
        let mut incoming_roads: Vec<DirectionalRoad> = Vec::new();
        let mut outgoing_roads: Vec<DirectionalRoad> = Vec::new();
        let mut ends = Vec::new();
        for &(angle, arm_length) in arms {
            let u = unit(angle);
            let far = add(origin, scale(u, inner + arm_length));
            let near = add(origin, scale(u, inner));
            let incoming_center = line(far, near, 2.0);
            let outgoing_center = line(near, far, 2.0);
            let incoming = map.directional_road(ids, &incoming_center, lanes, 2, style);
            let outgoing = map.directional_road(ids, &outgoing_center, lanes, 2, style.reversed());
            map.entry_lanes
                .extend(incoming.vehicle.iter().flatten().copied());
            map.bike_entry_lanes.extend(incoming.bike.iter().copied());
            let mut incoming_start = incoming.vehicle[0].clone();
            incoming_start.extend(incoming.bike.first().copied());
            let mut outgoing_end = outgoing.vehicle[1].clone();
            outgoing_end.extend(outgoing.bike.last().copied());
            ends.push(ArmEnds {
                incoming_start,
                outgoing_end,
            });
            // Crosswalk across the arm just outside the intersection.
            let half = style.half_width(lanes) + 1.0;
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
            let width = style.half_width(lanes) + 0.5;
            map.areas.push(vec![
                add(near, scale(r, -width)),
                add(far, scale(r, -width)),
                add(far, scale(r, width)),
                add(near, scale(r, width)),
            ]);
            // Sidewalks on both sides; kerbs where vehicles park.
            let side = width + 2.5;
            map.sidewalks
                .push(vec![add(near, scale(r, side)), add(far, scale(r, side))]);
            map.sidewalks
                .push(vec![add(far, scale(r, -side)), add(near, scale(r, -side))]);
            let kerb = width + 0.6;
            map.kerbs.push(vec![
                add(far, scale(r, -kerb)),
                add(add(origin, scale(u, inner + 8.0)), scale(r, -kerb)),
            ]);
            incoming_roads.push(incoming);
            outgoing_roads.push(outgoing);
        }
        let box_half = inner;
        map.areas.push(vec![
            add(origin, [-box_half, -box_half]),
            add(origin, [box_half, -box_half]),
            add(origin, [box_half, box_half]),
            add(origin, [-box_half, box_half]),
        ]);
        // Connectors: straight (same lane index), left (innermost), right (outermost);
        // bike lanes straight and right.
        for (a, &(angle_a, _)) in arms.iter().enumerate() {
            let travel_in = angle_a + std::f64::consts::PI;
            for (b, &(angle_b, _)) in arms.iter().enumerate() {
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
                let mut connectors: Vec<(i64, i64, f64, &'static str)> = pairs
                    .into_iter()
                    .map(|(from_lane, to_lane)| {
                        let from = incoming_roads[a].vehicle[1][from_lane];
                        let to = outgoing_roads[b].vehicle[0][to_lane];
                        let lane_type = map.lanes[&from].lane_type;
                        (from, to, LANE_WIDTH, lane_type)
                    })
                    .collect();
                if turn < 0.5 {
                    if let (Some(&from), Some(&to)) = (
                        incoming_roads[a].bike.last(),
                        outgoing_roads[b].bike.first(),
                    ) {
                        connectors.push((from, to, BIKE_LANE_WIDTH, "BIKE"));
                    }
                }
                for (from, to, width, lane_type) in connectors {
                    let start = *map.lanes[&from].points.last().expect("lane has points");
                    let end = map.lanes[&to].points[0];
                    let points = hermite(start, unit(travel_in), end, unit(angle_b), 12);
                    let id = map.new_lane(ids, points, width, lane_type, "NONE", "NONE", true);
                    map.link(from, id);
                    map.link(id, to);
                }
            }
        }
        (map, ends)
    }

    /// Moves every element of `other` into this map.
    fn absorb(&mut self, other: SynthMap) {
        self.lanes.extend(other.lanes);
        self.crossings.extend(other.crossings);
        self.areas.extend(other.areas);
        self.entry_lanes.extend(other.entry_lanes);
        self.bike_entry_lanes.extend(other.bike_entry_lanes);
        self.sidewalks.extend(other.sidewalks);
        self.kerbs.extend(other.kerbs);
    }

    /// Two intersections chained along one road: arm 0 of the first and the arm
    /// facing back of the second meet half-way, and their lanes are linked there.
    fn chained_intersections(
        rng: &mut StdRng,
        ids: &mut IdSource,
        origin: [f64; 2],
        rotation: f64,
        lanes: usize,
        style: RoadStyle,
    ) -> Self {
        use std::f64::consts::{FRAC_PI_2, PI};
        let link_length = rng.random_range(25.0..45.0);
        let inner = 7.0 + style.half_width(lanes);
        let arm_count = |rng: &mut StdRng| if rng.random_bool(0.5) { 4 } else { 3 };
        let first_arms: Vec<(f64, f64)> = (0..arm_count(rng))
            .map(|i| {
                (
                    rotation + i as f64 * FRAC_PI_2,
                    if i == 0 { link_length } else { 80.0 },
                )
            })
            .collect();
        let (mut map, first_ends) = Self::intersection(ids, origin, &first_arms, lanes, style);
        let second_origin = add(origin, scale(unit(rotation), 2.0 * (inner + link_length)));
        // The second intersection's arm back towards the first is its arm 0; with
        // three arms the other two point sideways (a T facing either way).
        let back = rotation + PI;
        let side = if rng.random_bool(0.5) {
            FRAC_PI_2
        } else {
            -FRAC_PI_2
        };
        let second_arms: Vec<(f64, f64)> = if rng.random_bool(0.5) {
            (0..4)
                .map(|i| {
                    (
                        back + i as f64 * FRAC_PI_2,
                        if i == 0 { link_length } else { 80.0 },
                    )
                })
                .collect()
        } else {
            vec![(back, link_length), (back + side, 80.0), (back + PI, 80.0)]
        };
        let (second, second_ends) =
            Self::intersection(ids, second_origin, &second_arms, lanes, style);
        map.absorb(second);
        for (from, to) in first_ends[0]
            .outgoing_end
            .iter()
            .zip(&second_ends[0].incoming_start)
            .chain(
                second_ends[0]
                    .outgoing_end
                    .iter()
                    .zip(&first_ends[0].incoming_start),
            )
        {
            map.link(*from, *to);
        }
        map
    }

    /// A straight or curved road with `lanes` per direction.
    fn road(
        rng: &mut StdRng,
        ids: &mut IdSource,
        origin: [f64; 2],
        lanes: usize,
        style: RoadStyle,
    ) -> Self {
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
        // A lane drop in one direction on some multi-lane roads.
        let dropped = RoadStyle {
            merge_piece: (!style.bike_lane && rng.random_bool(0.35)).then_some(2),
            ..style
        };
        let forward = map.directional_road(ids, &center, lanes, 5, dropped);
        let backward = map.directional_road(ids, &reverse, lanes, 5, style.reversed());
        map.speed_range = (8.0, 18.0);
        for road in [&forward, &backward] {
            map.entry_lanes
                .extend(road.vehicle.iter().take(3).flatten().copied());
            map.bike_entry_lanes
                .extend(road.bike.iter().take(3).copied());
        }
        let width = style.half_width(lanes) + 0.5;
        let left = offset_polyline(&center, -width);
        let right = offset_polyline(&center, width);
        let mut area: Vec<[f64; 2]> = left.clone();
        area.extend(right.iter().rev());
        map.areas.push(area);
        map.sidewalks.push(offset_polyline(&center, width + 2.5));
        map.sidewalks.push(offset_polyline(&reverse, width + 2.5));
        map.kerbs.push(offset_polyline(&center, width + 0.6));
        map.kerbs.push(offset_polyline(&reverse, width + 0.6));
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
            let half = lane.width / 2.0;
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
    /// Arc length at which each lane of the route starts, with the lane.
    lane_starts: Vec<(f64, i64)>,
}

impl Route {
    fn new(points: Vec<[f64; 2]>) -> Self {
        let mut cumulative = vec![0.0];
        for w in points.windows(2) {
            let last = *cumulative.last().unwrap_or(&0.0);
            cumulative.push(last + crate::geometry::distance(w[0], w[1]));
        }
        Self {
            points,
            cumulative,
            lane_starts: Vec::new(),
        }
    }
    fn length(&self) -> f64 {
        *self.cumulative.last().unwrap_or(&0.0)
    }
    /// Position and heading at arc length `s`.
    fn pose(&self, s: f64) -> ([f64; 2], f64) {
        let s = s.clamp(0.0, self.length());
        let i = match self.cumulative.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let (a, b) = (self.points[i], self.points[i + 1]);
        let span = (self.cumulative[i + 1] - self.cumulative[i]).max(1e-9);
        let t = ((s - self.cumulative[i]) / span).clamp(0.0, 1.0);
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        (
            [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])],
            heading,
        )
    }
    /// Arc length of the first route point within `radius` of the segment a–b.
    fn first_near(&self, a: [f64; 2], b: [f64; 2], radius: f64) -> Option<f64> {
        self.points
            .iter()
            .zip(&self.cumulative)
            .find(|(p, _)| distance_to_segment(**p, a, b) < radius)
            .map(|(_, s)| *s)
    }
}

/// Random route from a lane: follows random successors for at least `min_length` m.
fn random_route(map: &SynthMap, start: i64, min_length: f64, rng: &mut StdRng) -> Route {
    let mut lane_starts = vec![(0.0, start)];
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
        lane_starts.push((length, current));
        length += crate::geometry::polyline_length(next);
        points.extend_from_slice(&next[1..]);
    }
    let mut route = Route::new(points);
    route.lane_starts = lane_starts;
    route
}

/// A simulated road user that follows a route (vehicle, bus, motorcycle, bicycle).
struct Vehicle {
    route: Route,
    /// Lane change: the neighbour lane's route, start step and duration (steps).
    lane_change: Option<(Route, usize, usize)>,
    s: f64,
    speed: f64,
    desired_speed: f64,
    /// (step, new desired speed): a random change of plan.
    speed_change: Option<(usize, f64)>,
    object_type: ObjectType,
    /// Where the path meets each crosswalk: (crossing index, arc length of its near edge).
    crossings: Vec<(usize, f64)>,
    /// The stop line of an all-way stop ahead (arc length), until the stop is done.
    stop_line: Option<f64>,
    /// Steps to wait at the stop line, and when the vehicle came to a halt there.
    stop_wait: usize,
    stopped_at: Option<usize>,
    /// True positions per step (the path actually driven).
    positions: Vec<[f64; 2]>,
    /// The path's heading per step (used when standing still).
    path_headings: Vec<f64>,
}

impl Vehicle {
    /// Blend weight of the lane change at `step` (0 = own lane, 1 = neighbour).
    fn change_weight(&self, step: usize) -> f64 {
        match &self.lane_change {
            Some((_, start, duration)) if step > *start => {
                let t = ((step - start) as f64 / *duration as f64).min(1.0);
                3.0 * t * t - 2.0 * t * t * t
            }
            _ => 0.0,
        }
    }
    /// The route that holds the vehicle once its lane change (if any) is done.
    fn final_route(&self) -> &Route {
        self.lane_change
            .as_ref()
            .map(|(route, _, _)| route)
            .unwrap_or(&self.route)
    }
    /// Position and heading at the current arc length and `step`.
    fn pose(&self, step: usize) -> ([f64; 2], f64) {
        let (p, h) = self.route.pose(self.s);
        let w = self.change_weight(step);
        match &self.lane_change {
            Some((other, _, _)) if w > 0.0 => {
                let (q, g) = other.pose(self.s);
                let blended = [p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])];
                let heading = h + w * crate::geometry::wrap_angle(g - h);
                (blended, heading)
            }
            _ => (p, h),
        }
    }
}

/// Simulates vehicles with IDM car following over `STEPS` steps; `occupied[step][c]`
/// says whether a pedestrian is on crosswalk `c` (vehicles yield to them).
fn simulate(vehicles: &mut [Vehicle], occupied: &[Vec<bool>]) {
    let (a_max, b_comf, s0, headway): (f64, f64, f64, f64) = (1.5, 2.0, 2.0, 1.2);
    for (step, occupied) in occupied.iter().enumerate().take(STEPS) {
        let snapshot: Vec<([f64; 2], f64, f64)> = vehicles
            .iter()
            .map(|v| {
                let (p, h) = v.pose(step);
                (p, h, v.speed)
            })
            .collect();
        for (i, v) in vehicles.iter_mut().enumerate() {
            let (p, h, _) = snapshot[i];
            v.positions.push(p);
            v.path_headings.push(h);
            if let Some((at, speed)) = v.speed_change {
                if step == at {
                    v.desired_speed = speed;
                }
            }
            // Leader: nearest vehicle ahead within a lane-wide corridor.
            let (mut gap, mut leader_speed) =
                leader(&snapshot, i, p, h).unwrap_or((f64::INFINITY, v.speed));
            // Obstacles at rest: the stop line, a crosswalk with a pedestrian on it
            // (only when the vehicle can still stop comfortably before it).
            let comfortable = v.speed * v.speed / (2.0 * 3.0);
            let here = v.s;
            let obstacle = |at: f64, gap: &mut f64, leader_speed: &mut f64| {
                let distance = at - here - VEHICLE_LENGTH / 2.0;
                if distance < *gap {
                    *gap = distance;
                    *leader_speed = 0.0;
                }
            };
            if let Some(line) = v.stop_line {
                obstacle(line, &mut gap, &mut leader_speed);
                // Halted at the line (IDM creeps the last metres: nearly halted
                // counts), then gone after the wait.
                let distance = line - v.s - VEHICLE_LENGTH / 2.0;
                if v.stopped_at.is_none() && v.speed < 1.0 && distance < s0 + 2.0 {
                    v.stopped_at = Some(step);
                }
                if v.stopped_at
                    .is_some_and(|since| step - since >= v.stop_wait)
                {
                    v.stop_line = None;
                }
            }
            for &(crossing, at) in &v.crossings {
                let distance = at - v.s - VEHICLE_LENGTH / 2.0;
                if occupied[crossing]
                    && distance > -1.0
                    && (distance > comfortable || v.speed < 2.0)
                {
                    obstacle(at, &mut gap, &mut leader_speed);
                }
            }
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

/// Velocity and heading per step from true positions (central differences): what
/// a tracker reports for the path actually driven. Below 0.5 m/s the heading is the
/// path's (a standing vehicle keeps facing along its lane).
fn kinematics(positions: &[[f64; 2]], path_headings: &[f64]) -> Vec<([f64; 2], f64)> {
    let n = positions.len();
    (0..n)
        .map(|t| {
            let (a, b) = (t.saturating_sub(1), (t + 1).min(n - 1));
            let dt = (b - a).max(1) as f64 * DT;
            let velocity = [
                (positions[b][0] - positions[a][0]) / dt,
                (positions[b][1] - positions[a][1]) / dt,
            ];
            let speed = velocity[0].hypot(velocity[1]);
            let heading = if speed > 0.5 {
                velocity[1].atan2(velocity[0])
            } else {
                path_headings[t]
            };
            (velocity, heading)
        })
        .collect()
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

/// Which kind of road user the focal track is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FocalKind {
    Vehicle,
    Motorcyclist,
    Cyclist,
    Pedestrian,
}

/// Per-track measurement noise: white noise plus a slowly drifting AR(1) part.
struct TrackNoise {
    white: Normal<f64>,
    drift_step: Normal<f64>,
    drift: [f64; 2],
}

impl TrackNoise {
    const CORRELATION: f64 = 0.98;
    fn new(config: &SynthConfig, rng: &mut StdRng) -> Self {
        let drift_std = config.drift_noise.max(0.0);
        let drift_step =
            (drift_std * (1.0 - Self::CORRELATION * Self::CORRELATION).sqrt()).max(1e-9);
        let start = Normal::new(0.0, drift_std.max(1e-9)).expect("valid noise");
        Self {
            white: Normal::new(0.0, config.position_noise.max(1e-9)).expect("valid noise"),
            drift_step: Normal::new(0.0, drift_step).expect("valid noise"),
            drift: [start.sample(rng), start.sample(rng)],
        }
    }
    /// The error of the next step.
    fn next(&mut self, rng: &mut StdRng) -> [f64; 2] {
        for d in &mut self.drift {
            *d = Self::CORRELATION * *d + self.drift_step.sample(rng);
        }
        [
            self.drift[0] + self.white.sample(rng),
            self.drift[1] + self.white.sample(rng),
        ]
    }
}

/// A pedestrian's walk: positions per step (true) and its walking direction.
struct Walker {
    positions: Vec<[f64; 2]>,
    headings: Vec<f64>,
    speeds: Vec<f64>,
}

fn walk(route: &Route, speed: f64, start: f64, stops_at: usize) -> Walker {
    let mut s = start;
    let mut walker = Walker {
        positions: Vec::with_capacity(STEPS),
        headings: Vec::with_capacity(STEPS),
        speeds: Vec::with_capacity(STEPS),
    };
    for step in 0..STEPS {
        let (p, h) = route.pose(s);
        let moving = step < stops_at && s < route.length();
        if moving {
            s += speed * DT;
        }
        walker.positions.push(p);
        walker.headings.push(h);
        walker.speeds.push(if moving { speed } else { 0.0 });
    }
    walker
}

/// Generates the scene of a given seed.
pub fn generate_scene(seed: u64, config: &SynthConfig) -> SynthScene {
    use std::f64::consts::{FRAC_PI_2, TAU};
    let mut rng = StdRng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED);
    let mut ids = IdSource(rng.random_range(100_000_000..400_000_000));
    let origin = [
        rng.random_range(-3000.0..3000.0),
        rng.random_range(-3000.0..3000.0),
    ];
    let rotation: f64 = rng.random_range(0.0..TAU);
    let lanes = rng.random_range(1..=2);
    let kind = rng.random_range(0..12);
    let style = RoadStyle::random(&mut rng, lanes);
    let mut map = if kind < 5 {
        let arms: Vec<(f64, f64)> = (0..4)
            .map(|i| (rotation + i as f64 * FRAC_PI_2, 100.0))
            .collect();
        SynthMap::intersection(&mut ids, origin, &arms, lanes, style).0
    } else if kind < 7 {
        let arms: Vec<(f64, f64)> = (0..3)
            .map(|i| (rotation + i as f64 * FRAC_PI_2, 100.0))
            .collect();
        SynthMap::intersection(&mut ids, origin, &arms, lanes, style).0
    } else if kind < 9 {
        SynthMap::chained_intersections(&mut rng, &mut ids, origin, rotation, lanes, style)
    } else {
        let road_lanes = rng.random_range(2..=3);
        let style = RoadStyle::random(&mut rng, road_lanes);
        SynthMap::road(&mut rng, &mut ids, origin, road_lanes, style)
    };
    map.stop_controlled = kind < 9 && rng.random_bool(0.4);
    let heading_noise = Normal::new(0.0, config.heading_noise.max(1e-9)).expect("valid noise");
    let velocity_noise = Normal::new(0.0, config.velocity_noise.max(1e-9)).expect("valid noise");
    let focal_kind = {
        let u: f64 = rng.random_range(0.0..1.0);
        let (p, c, m) = (
            config.focal_pedestrian,
            config.focal_cyclist,
            config.focal_motorcyclist,
        );
        if u < p {
            FocalKind::Pedestrian
        } else if u < p + c {
            FocalKind::Cyclist
        } else if u < p + c + m {
            FocalKind::Motorcyclist
        } else {
            FocalKind::Vehicle
        }
    };

    // Pedestrians first (vehicles yield to those on crosswalks): along sidewalks or
    // across crosswalks; the focal one (if any) walks the whole scene.
    let pedestrian_count = config.pedestrians + usize::from(focal_kind == FocalKind::Pedestrian);
    let mut walkers = Vec::with_capacity(pedestrian_count);
    for k in 0..pedestrian_count {
        let focal = focal_kind == FocalKind::Pedestrian && k == 0;
        let route = if !map.crossings.is_empty() && rng.random_bool(0.45) {
            let (a, b) = crossing_axis(&map.crossings[rng.random_range(0..map.crossings.len())]);
            // Walk up to the crosswalk along the kerb, then across.
            let (a, b) = if rng.random_bool(0.5) { (a, b) } else { (b, a) };
            let d = [b[0] - a[0], b[1] - a[1]];
            let len = d[0].hypot(d[1]).max(1e-9);
            let back = [a[0] - d[0] / len * 4.0, a[1] - d[1] / len * 4.0];
            Route::new(vec![back, a, b])
        } else {
            Route::new(map.sidewalks[rng.random_range(0..map.sidewalks.len())].clone())
        };
        let speed = rng.random_range(0.8..1.6);
        let start = rng.random_range(0.0..route.length() * if focal { 0.3 } else { 0.5 });
        let stops_at = if focal {
            rng.random_range(70..STEPS + 40)
        } else {
            rng.random_range(40..STEPS + 40)
        };
        walkers.push(walk(&route, speed, start, stops_at));
    }
    let occupied: Vec<Vec<bool>> = (0..STEPS)
        .map(|step| {
            map.crossings
                .iter()
                .map(|c| {
                    let (a, b) = crossing_axis(c);
                    walkers
                        .iter()
                        .any(|w| distance_to_segment(w.positions[step], a, b) < 1.3)
                })
                .collect()
        })
        .collect();

    // Vehicles: focal and scored first (full 110 steps), then background ones.
    let total = 1 + config.scored_tracks + config.background_vehicles;
    let mut vehicles: Vec<Vehicle> = Vec::with_capacity(total);
    let mut attempts = 0;
    while vehicles.len() < total && attempts < total * 20 {
        attempts += 1;
        let important = vehicles.len() <= config.scored_tracks;
        let is_focal = vehicles.is_empty();
        let object_type = if is_focal {
            match focal_kind {
                FocalKind::Motorcyclist => ObjectType::Motorcyclist,
                FocalKind::Cyclist => ObjectType::Cyclist,
                _ => ObjectType::Vehicle,
            }
        } else if !important && rng.random_bool(0.1) {
            ObjectType::Bus
        } else if !important && rng.random_bool(0.1) {
            ObjectType::Cyclist
        } else if !important && rng.random_bool(0.04) {
            ObjectType::Motorcyclist
        } else {
            ObjectType::Vehicle
        };
        let cyclist = object_type == ObjectType::Cyclist;
        let entries = if cyclist && !map.bike_entry_lanes.is_empty() {
            &map.bike_entry_lanes
        } else {
            &map.entry_lanes
        };
        let start = entries[rng.random_range(0..entries.len())];
        let speed: f64 = match object_type {
            ObjectType::Cyclist => rng.random_range(3.0..7.0),
            ObjectType::Motorcyclist => rng.random_range(6.0..map.speed_range.1 + 2.0),
            _ if important => rng.random_range(map.speed_range.0..map.speed_range.1),
            _ => rng.random_range(2.0..map.speed_range.1 + 1.0),
        };
        let route = random_route(&map, start, 40.0 + speed * 12.0, &mut rng);
        let first_len = crate::geometry::polyline_length(&map.lanes[&start].points);
        let s = rng.random_range(0.0..first_len.max(1.0) * 0.9);
        let (p, _) = route.pose(s);
        // Keep a safe distance from vehicles already placed.
        let clash = vehicles.iter().any(|v| {
            let (q, _) = v.route.pose(v.s);
            crate::geometry::distance(p, q) < 9.0
        });
        if clash || (important && route.length() - s < speed * 11.5 + 5.0) {
            continue;
        }
        let desired = if cyclist {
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
        // Lane change: onto a neighbour of the starting lane, finished while both
        // lanes still run side by side; afterwards the neighbour's route (and its
        // successors) is the vehicle's.
        let lane = &map.lanes[&start];
        let lane_change = if !lane.is_intersection && !cyclist && rng.random_bool(0.3) {
            let options: Vec<i64> = [lane.left_neighbor, lane.right_neighbor]
                .into_iter()
                .flatten()
                .collect();
            let side_by_side = route
                .lane_starts
                .iter()
                .find(|(_, id)| map.lanes[id].is_intersection)
                .map_or(route.length(), |(at, _)| *at);
            let begin = rng.random_range(20..70);
            let duration = rng.random_range(25..45);
            let reach = s + (begin + duration) as f64 * DT * desired.max(speed) * 1.3;
            (!options.is_empty() && reach < side_by_side).then(|| {
                let target = options[rng.random_range(0..options.len())];
                let other = random_route(&map, target, route.length(), &mut rng);
                (other, begin, duration)
            })
        } else {
            None
        };
        let mut vehicle = Vehicle {
            route,
            lane_change,
            s,
            speed,
            desired_speed: desired,
            speed_change,
            object_type,
            crossings: Vec::new(),
            stop_line: None,
            stop_wait: rng.random_range(8..25),
            stopped_at: None,
            positions: Vec::with_capacity(STEPS),
            path_headings: Vec::with_capacity(STEPS),
        };
        let path = vehicle.final_route();
        let crossings: Vec<(usize, f64)> = map
            .crossings
            .iter()
            .enumerate()
            .filter_map(|(c, quad)| {
                let (a, b) = crossing_axis(quad);
                path.first_near(a, b, 1.2).map(|at| (c, at - 2.0))
            })
            .filter(|(_, at)| *at > s)
            .collect();
        let stop_line = map
            .stop_controlled
            .then(|| {
                path.lane_starts
                    .iter()
                    .find(|(_, id)| map.lanes[id].is_intersection)
                    .map(|(at, _)| *at - 1.0)
            })
            .flatten()
            // Only a line the vehicle can still stop at.
            .filter(|line| line - s - VEHICLE_LENGTH / 2.0 > speed * speed / (2.0 * 3.0) + 1.0);
        vehicle.crossings = crossings;
        vehicle.stop_line = stop_line;
        vehicles.push(vehicle);
    }
    simulate(&mut vehicles, &occupied);

    let mut tracks = Vec::new();
    let mut next_track = rng.random_range(10_000..200_000);
    let mut make_id = || {
        next_track += 1;
        next_track.to_string()
    };
    let focal_id = make_id();
    let vehicle_is_focal = focal_kind != FocalKind::Pedestrian;
    for (i, v) in vehicles.iter().enumerate() {
        let important = i <= config.scored_tracks;
        let (first, last) = if important || rng.random_bool(0.6) {
            (0, STEPS - 1)
        } else if rng.random_bool(0.5) {
            (rng.random_range(0..40), STEPS - 1)
        } else {
            (0, rng.random_range(55..STEPS))
        };
        // Some background tracks lose the object for a few steps (occlusion).
        let gap = (!important && rng.random_bool(0.15)).then(|| {
            let from = rng.random_range(first..=last);
            from..from + rng.random_range(2..9)
        });
        let category = if i == 0 && vehicle_is_focal {
            ObjectCategory::Focal
        } else if important {
            ObjectCategory::Scored
        } else if first == 0 && last == STEPS - 1 && gap.is_none() {
            ObjectCategory::Unscored
        } else {
            ObjectCategory::Fragment
        };
        let track_id = if i == 0 && vehicle_is_focal {
            focal_id.clone()
        } else {
            make_id()
        };
        let motion = kinematics(&v.positions, &v.path_headings);
        let mut noise = TrackNoise::new(config, &mut rng);
        let mut states = Vec::with_capacity(last + 1 - first);
        let path = v.positions.iter().zip(&motion).enumerate();
        for (step, (p, &(velocity, heading))) in path.take(last + 1).skip(first) {
            let error = noise.next(&mut rng);
            if gap.as_ref().is_some_and(|g| g.contains(&step)) {
                continue;
            }
            states.push(TrackState {
                timestep: step,
                observed: step < OBSERVED_STEPS,
                position: [p[0] + error[0], p[1] + error[1]],
                heading: crate::geometry::wrap_angle(heading + heading_noise.sample(&mut rng)),
                velocity: [
                    velocity[0] + velocity_noise.sample(&mut rng),
                    velocity[1] + velocity_noise.sample(&mut rng),
                ],
            });
        }
        tracks.push(Track {
            track_id,
            object_type: v.object_type,
            category,
            states,
        });
    }
    for (k, walker) in walkers.iter().enumerate() {
        let focal = focal_kind == FocalKind::Pedestrian && k == 0;
        let mut noise = TrackNoise::new(config, &mut rng);
        let states = (0..STEPS)
            .map(|step| {
                let error = noise.next(&mut rng);
                let (p, h, v) = (
                    walker.positions[step],
                    walker.headings[step],
                    walker.speeds[step],
                );
                TrackState {
                    timestep: step,
                    observed: step < OBSERVED_STEPS,
                    position: [p[0] + error[0], p[1] + error[1]],
                    heading: crate::geometry::wrap_angle(h + heading_noise.sample(&mut rng) * 3.0),
                    velocity: [v * h.cos(), v * h.sin()],
                }
            })
            .collect();
        tracks.push(Track {
            track_id: if focal { focal_id.clone() } else { make_id() },
            object_type: ObjectType::Pedestrian,
            category: if focal {
                ObjectCategory::Focal
            } else {
                ObjectCategory::Unscored
            },
            states,
        });
    }
    // Parked vehicles at the kerb and static objects, present at t0: most over the
    // whole scene, some leaving the sensor's view after t0.
    for k in 0..rng.random_range(2..9) {
        let kerb = Route::new(map.kerbs[rng.random_range(0..map.kerbs.len())].clone());
        let (p, h) = kerb.pose(rng.random_range(0.1..0.9) * kerb.length());
        let object_type = match k % 3 {
            0 => ObjectType::Static,
            _ => ObjectType::Vehicle,
        };
        let last = if rng.random_bool(0.7) {
            STEPS - 1
        } else {
            rng.random_range(OBSERVED_STEPS..STEPS)
        };
        let first = if rng.random_bool(0.7) {
            0
        } else {
            rng.random_range(0..OBSERVED_STEPS - 5)
        };
        let mut noise = TrackNoise::new(config, &mut rng);
        let states = (first..=last)
            .map(|step| {
                let error = noise.next(&mut rng);
                TrackState {
                    timestep: step,
                    observed: step < OBSERVED_STEPS,
                    position: [p[0] + error[0], p[1] + error[1]],
                    heading: crate::geometry::wrap_angle(h + heading_noise.sample(&mut rng)),
                    velocity: [0.0, 0.0],
                }
            })
            .collect();
        tracks.push(Track {
            track_id: make_id(),
            object_type,
            category: if first == 0 && last == STEPS - 1 {
                ObjectCategory::Unscored
            } else {
                ObjectCategory::Fragment
            },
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
    use super::*;

    /// A vehicle at 10 m/s on a straight 300 m route along +x.
    fn straight_vehicle(y: f64) -> Vehicle {
        Vehicle {
            route: Route::new(line([0.0, y], [300.0, y], 2.0)),
            lane_change: None,
            s: 0.0,
            speed: 10.0,
            desired_speed: 10.0,
            speed_change: None,
            object_type: ObjectType::Vehicle,
            crossings: Vec::new(),
            stop_line: None,
            stop_wait: 15,
            stopped_at: None,
            positions: Vec::new(),
            path_headings: Vec::new(),
        }
    }

    #[test]
    fn vehicles_yield_to_pedestrians_on_crosswalks_and_stop_at_stop_lines() {
        // A crosswalk whose near edge is at 80 m: occupied the whole time, the vehicle
        // stops before it and stays; free, it drives on.
        for occupied in [true, false] {
            let mut vehicle = straight_vehicle(0.0);
            vehicle.crossings = vec![(0, 80.0)];
            simulate(
                std::slice::from_mut(&mut vehicle),
                &vec![vec![occupied]; STEPS],
            );
            let front = vehicle.s + VEHICLE_LENGTH / 2.0;
            if occupied {
                // IDM's approach creeps: slow at the end, never past the edge.
                assert!(front < 80.0 && front > 70.0, "stopped at {front}");
                assert!(vehicle.speed < 1.5, "still at {} m/s", vehicle.speed);
            } else {
                assert!(vehicle.s > 100.0, "only {} m", vehicle.s);
            }
        }
        // A stop line at 35 m: the vehicle halts before it, waits, then goes on.
        let mut vehicle = straight_vehicle(0.0);
        vehicle.stop_line = Some(35.0);
        simulate(std::slice::from_mut(&mut vehicle), &vec![vec![]; STEPS]);
        let stopped_at = vehicle.stopped_at.expect("the vehicle stopped at the line");
        let halt = vehicle.positions[stopped_at][0] + VEHICLE_LENGTH / 2.0;
        assert!(
            halt < 35.0 && halt > 28.0,
            "halted with its front at {halt}"
        );
        assert!(vehicle.stop_line.is_none(), "the stop is done");
        assert!(
            vehicle.s > 35.0 && vehicle.speed > 1.0,
            "drove on: {} m",
            vehicle.s
        );
    }

    #[test]
    fn a_lane_change_ends_on_the_neighbour_route_with_consistent_motion() {
        let mut vehicle = straight_vehicle(0.0);
        let neighbour = Route::new(line([0.0, LANE_WIDTH], [300.0, LANE_WIDTH], 2.0));
        vehicle.lane_change = Some((neighbour, 10, 30));
        simulate(std::slice::from_mut(&mut vehicle), &vec![vec![]; STEPS]);
        let last = *vehicle.positions.last().unwrap();
        assert!(
            (last[1] - LANE_WIDTH).abs() < 1e-9,
            "ends at y = {}",
            last[1]
        );
        let motion = kinematics(&vehicle.positions, &vehicle.path_headings);
        // Mid-change the vehicle moves (and faces) left of the road's direction, at
        // its speed; before and after, straight along it.
        let (velocity, heading) = motion[25];
        assert!(
            heading > 0.02 && velocity[1] > 0.2,
            "{heading} {velocity:?}"
        );
        let speed = velocity[0].hypot(velocity[1]);
        assert!((speed - 10.0).abs() < 0.2, "speed {speed}");
        for step in [5, 60] {
            assert!(
                motion[step].1.abs() < 1e-6,
                "step {step}: {}",
                motion[step].1
            );
        }
    }

    #[test]
    fn generated_scenes_have_the_features_of_the_real_world() {
        let config = SynthConfig::default();
        let mut focal_types = std::collections::BTreeSet::new();
        let mut lane_types = std::collections::BTreeSet::new();
        let mut marks = std::collections::BTreeSet::new();
        let (mut gaps, mut parked_at_t0, mut chained, mut merges) = (0, 0, 0, 0);
        let (mut velocity_error, mut heading_error, mut moving) = (0f64, 0f64, 0usize);
        for seed in 0..300 {
            let scene = generate_scene(seed, &config);
            let focal = scene.scenario.focal_track().unwrap();
            focal_types.insert(format!("{:?}", focal.object_type));
            assert_eq!(
                focal.states.len(),
                STEPS,
                "seed {seed}: the focal track is whole"
            );
            for lane in scene.map.lane_segments.values() {
                lane_types.insert(lane.lane_type.clone());
                marks.insert(lane.left_lane_mark_type.clone());
                marks.insert(lane.right_lane_mark_type.clone());
            }
            chained += usize::from(scene.map.pedestrian_crossings.len() >= 6);
            // A lane drop: a lane outside intersections that two lanes lead into.
            merges += usize::from(
                scene
                    .map
                    .lane_segments
                    .values()
                    .any(|l| !l.is_intersection && l.predecessors.len() == 2),
            );
            for track in &scene.scenario.tracks {
                gaps += usize::from(
                    track
                        .states
                        .windows(2)
                        .any(|w| w[1].timestep != w[0].timestep + 1),
                );
                let at_t0 = track.state_at(OBSERVED_STEPS - 1);
                parked_at_t0 += usize::from(
                    track.category != ObjectCategory::Focal
                        && at_t0.is_some_and(|s| s.velocity == [0.0, 0.0])
                        && track.states.len() > OBSERVED_STEPS,
                );
            }
            // Reported velocity and heading agree with the positions.
            for w in focal.states.windows(3) {
                let v = [
                    (w[2].position[0] - w[0].position[0]) / (2.0 * DT),
                    (w[2].position[1] - w[0].position[1]) / (2.0 * DT),
                ];
                let speed = v[0].hypot(v[1]);
                if speed > 2.0 && focal.object_type != ObjectType::Pedestrian {
                    let r = w[1].velocity;
                    velocity_error += (r[0] - v[0]).hypot(r[1] - v[1]);
                    heading_error +=
                        crate::geometry::wrap_angle(w[1].heading - v[1].atan2(v[0])).abs();
                    moving += 1;
                }
            }
        }
        for kind in ["Vehicle", "Pedestrian", "Cyclist", "Motorcyclist"] {
            assert!(
                focal_types.contains(kind),
                "no {kind} focal in {focal_types:?}"
            );
        }
        for kind in ["VEHICLE", "BIKE", "BUS"] {
            assert!(
                lane_types.contains(kind),
                "no {kind} lane in {lane_types:?}"
            );
        }
        // Every mark type of the real maps.
        for mark in [
            "NONE",
            "DASHED_WHITE",
            "SOLID_WHITE",
            "DOUBLE_SOLID_YELLOW",
            "DASH_SOLID_YELLOW",
            "DASHED_YELLOW",
            "SOLID_DASH_YELLOW",
        ] {
            assert!(marks.contains(mark), "no {mark} in {marks:?}");
        }
        assert!(gaps > 50, "{gaps} tracks with gaps");
        assert!(parked_at_t0 > 150, "{parked_at_t0} parked objects at t0");
        assert!(chained > 20, "{chained} chained intersections");
        assert!(merges > 5, "{merges} scenes with a lane drop");
        let (velocity_error, heading_error) = (
            velocity_error / moving as f64,
            heading_error / moving as f64,
        );
        assert!(velocity_error < 0.3, "velocity off by {velocity_error} m/s");
        assert!(heading_error < 0.06, "heading off by {heading_error} rad");
    }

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
