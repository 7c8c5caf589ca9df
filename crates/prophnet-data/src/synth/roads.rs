//! The procedural road networks as lane graphs: 3- and 4-way intersections (alone or
//! chained), multi-lane straight or curved roads, with the real maps' lane types and
//! marks, bike and bus lanes, medians, lane drops, crosswalks, sidewalks and kerbs;
//! converted to the AV2 map layout by [`SynthMap::to_av2`].

use std::collections::BTreeMap;

use rand::rngs::StdRng;
use rand::Rng;

use super::geometry::*;
use super::{BIKE_LANE_WIDTH, LANE_WIDTH};
use crate::map::{ArgoverseMap, DrivableArea, LaneSegment, MapPoint, PedestrianCrossing};

/// A lane of the procedural map with its graph links.
#[derive(Debug, Clone)]
pub(super) struct Lane {
    pub(super) id: i64,
    pub(super) points: Vec<[f64; 2]>,
    pub(super) width: f64,
    pub(super) lane_type: &'static str,
    pub(super) left_mark: &'static str,
    pub(super) right_mark: &'static str,
    pub(super) is_intersection: bool,
    pub(super) successors: Vec<i64>,
    pub(super) predecessors: Vec<i64>,
    pub(super) left_neighbor: Option<i64>,
    pub(super) right_neighbor: Option<i64>,
}

/// The procedural map before conversion to the AV2 layout.
#[derive(Debug, Clone)]
pub(super) struct SynthMap {
    pub(super) lanes: BTreeMap<i64, Lane>,
    /// Crosswalks: two edges across the road, [edge1 a, edge1 b, edge2 a, edge2 b].
    pub(super) crossings: Vec<[[f64; 2]; 4]>,
    pub(super) areas: Vec<Vec<[f64; 2]>>,
    /// Lanes on which a vehicle may start.
    pub(super) entry_lanes: Vec<i64>,
    /// Bike lanes on which a cyclist may start.
    pub(super) bike_entry_lanes: Vec<i64>,
    /// Sidewalk polylines for pedestrians.
    pub(super) sidewalks: Vec<Vec<[f64; 2]>>,
    /// Kerb lines just outside the outer lane, where vehicles park.
    pub(super) kerbs: Vec<Vec<[f64; 2]>>,
    /// Whether the intersections are all-way stops (vehicles stop at the line).
    pub(super) stop_controlled: bool,
    /// The traffic signals that run its intersections, if any (real maps only).
    pub(super) signals: Option<super::traffic::SignalPlan>,
    /// Speeds of the focal and scored vehicles at the start (m/s): faster on roads
    /// between intersections.
    pub(super) speed_range: (f64, f64),
    /// How its drivers behave beyond car following.
    pub(super) rules: super::traffic::TrafficRules,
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
            signals: None,
            speed_range: (5.0, 12.0),
            rules: Default::default(),
        }
    }
}

/// How one road is painted and divided.
#[derive(Debug, Clone, Copy)]
pub(super) struct RoadStyle {
    /// Mark of the centre line, seen from the forward direction.
    pub(super) center_mark: &'static str,
    /// A bike lane at the kerb, right of the outer vehicle lane.
    pub(super) bike_lane: bool,
    /// The outer vehicle lane is a bus lane (multi-lane roads only).
    pub(super) bus_lane: bool,
    /// Half the width of a median between the two directions (0 = undivided).
    pub(super) median: f64,
    /// The piece after which the outer vehicle lane ends, merging into its left
    /// neighbour (a lane drop; multi-lane roads without a bike lane only).
    pub(super) merge_piece: Option<usize>,
}

impl RoadStyle {
    /// The real maps' centre lines: mostly double solid yellow, also dashed yellow
    /// and the one-sided (dash-solid / solid-dash) passing-zone lines.
    pub(super) fn random(rng: &mut StdRng, lanes: usize) -> Self {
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
    pub(super) fn reversed(self) -> Self {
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
    pub(super) fn half_width(&self, lanes: usize) -> f64 {
        self.median + lanes as f64 * LANE_WIDTH + if self.bike_lane { BIKE_LANE_WIDTH } else { 0.0 }
    }
}

/// The lanes of one direction of a road, per piece (in travel order).
pub(super) struct DirectionalRoad {
    /// Vehicle lanes, innermost first.
    pub(super) vehicle: Vec<Vec<i64>>,
    /// The bike lane per piece (empty without one).
    pub(super) bike: Vec<i64>,
}

pub(super) struct IdSource(pub(super) i64);

impl IdSource {
    pub(super) fn next(&mut self) -> i64 {
        self.0 += 1;
        self.0
    }
}

/// Lane ids at the far end of one intersection arm (for chaining two intersections).
pub(super) struct ArmEnds {
    /// First piece of the incoming lanes (vehicle lanes innermost first, then bike).
    pub(super) incoming_start: Vec<i64>,
    /// Last piece of the outgoing lanes (same order).
    pub(super) outgoing_end: Vec<i64>,
}

impl SynthMap {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new_lane(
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

    pub(super) fn link(&mut self, from: i64, to: i64) {
        if let Some(lane) = self.lanes.get_mut(&from) {
            lane.successors.push(to);
        }
        if let Some(lane) = self.lanes.get_mut(&to) {
            lane.predecessors.push(from);
        }
    }

    pub(super) fn neighbors(&mut self, left: i64, right: i64) {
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
    pub(super) fn directional_road(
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
    pub(super) fn intersection(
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
    pub(super) fn absorb(&mut self, other: SynthMap) {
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
    pub(super) fn chained_intersections(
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
    pub(super) fn road(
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

    pub(super) fn to_av2(&self) -> ArgoverseMap {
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

impl SynthMap {
    /// A random procedural map: a 4-way or 3-way intersection, two chained ones, or a
    /// road, at a random place and orientation; intersections are sometimes all-way stops.
    pub(super) fn procedural(rng: &mut StdRng) -> Self {
        use std::f64::consts::{FRAC_PI_2, TAU};
        let mut ids = IdSource(rng.random_range(100_000_000..400_000_000));
        let origin = [
            rng.random_range(-3000.0..3000.0),
            rng.random_range(-3000.0..3000.0),
        ];
        let rotation: f64 = rng.random_range(0.0..TAU);
        let lanes = rng.random_range(1..=2);
        let kind = rng.random_range(0..12);
        let style = RoadStyle::random(rng, lanes);
        let mut map = if kind < 5 {
            let arms: Vec<(f64, f64)> = (0..4)
                .map(|i| (rotation + i as f64 * FRAC_PI_2, 100.0))
                .collect();
            Self::intersection(&mut ids, origin, &arms, lanes, style).0
        } else if kind < 7 {
            let arms: Vec<(f64, f64)> = (0..3)
                .map(|i| (rotation + i as f64 * FRAC_PI_2, 100.0))
                .collect();
            Self::intersection(&mut ids, origin, &arms, lanes, style).0
        } else if kind < 9 {
            Self::chained_intersections(rng, &mut ids, origin, rotation, lanes, style)
        } else {
            let road_lanes = rng.random_range(2..=3);
            let style = RoadStyle::random(rng, road_lanes);
            Self::road(rng, &mut ids, origin, road_lanes, style)
        };
        map.stop_controlled = kind < 9 && rng.random_bool(0.4);
        map
    }
}
