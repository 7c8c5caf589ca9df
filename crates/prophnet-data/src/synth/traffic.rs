//! Vehicles on the lane graph: random routes along successors, placement with lane
//! changes, crosswalks and stop lines on the path, and the intelligent-driver-model
//! simulation (car following, stopping, yielding).

use rand::rngs::StdRng;
use rand::Rng;

use super::geometry::*;
use super::roads::SynthMap;
use super::{FocalKind, SynthConfig, DT, STEPS, VEHICLE_LENGTH};
use crate::scenario::ObjectType;

/// A path through the lane graph with arc-length lookup.
#[derive(Debug, Clone)]
pub(super) struct Route {
    pub(super) points: Vec<[f64; 2]>,
    pub(super) cumulative: Vec<f64>,
    /// Arc length at which each lane of the route starts, with the lane.
    pub(super) lane_starts: Vec<(f64, i64)>,
}

impl Route {
    pub(super) fn new(points: Vec<[f64; 2]>) -> Self {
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
    pub(super) fn length(&self) -> f64 {
        *self.cumulative.last().unwrap_or(&0.0)
    }
    /// Position and heading at arc length `s`.
    pub(super) fn pose(&self, s: f64) -> ([f64; 2], f64) {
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
    pub(super) fn first_near(&self, a: [f64; 2], b: [f64; 2], radius: f64) -> Option<f64> {
        self.points
            .iter()
            .zip(&self.cumulative)
            .find(|(p, _)| distance_to_segment(**p, a, b) < radius)
            .map(|(_, s)| *s)
    }
}

/// Random route from a lane: follows random successors for at least `min_length` m.
pub(super) fn random_route(map: &SynthMap, start: i64, min_length: f64, rng: &mut StdRng) -> Route {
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
pub(super) struct Vehicle {
    pub(super) route: Route,
    /// Lane change: the neighbour lane's route, start step and duration (steps).
    pub(super) lane_change: Option<(Route, usize, usize)>,
    pub(super) s: f64,
    pub(super) speed: f64,
    pub(super) desired_speed: f64,
    /// (step, new desired speed): a random change of plan.
    pub(super) speed_change: Option<(usize, f64)>,
    pub(super) object_type: ObjectType,
    /// Where the path meets each crosswalk: (crossing index, arc length of its near edge).
    pub(super) crossings: Vec<(usize, f64)>,
    /// The stop line of an all-way stop ahead (arc length), until the stop is done.
    pub(super) stop_line: Option<f64>,
    /// Steps to wait at the stop line, and when the vehicle came to a halt there.
    pub(super) stop_wait: usize,
    pub(super) stopped_at: Option<usize>,
    /// True positions per step (the path actually driven).
    pub(super) positions: Vec<[f64; 2]>,
    /// The path's heading per step (used when standing still).
    pub(super) path_headings: Vec<f64>,
}

impl Vehicle {
    /// Blend weight of the lane change at `step` (0 = own lane, 1 = neighbour).
    pub(super) fn change_weight(&self, step: usize) -> f64 {
        match &self.lane_change {
            Some((_, start, duration)) if step > *start => {
                let t = ((step - start) as f64 / *duration as f64).min(1.0);
                3.0 * t * t - 2.0 * t * t * t
            }
            _ => 0.0,
        }
    }
    /// The route that holds the vehicle once its lane change (if any) is done.
    pub(super) fn final_route(&self) -> &Route {
        self.lane_change
            .as_ref()
            .map(|(route, _, _)| route)
            .unwrap_or(&self.route)
    }
    /// Position and heading at the current arc length and `step`.
    pub(super) fn pose(&self, step: usize) -> ([f64; 2], f64) {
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
pub(super) fn simulate(vehicles: &mut [Vehicle], occupied: &[Vec<bool>]) {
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

/// The vehicle that `snapshot[me]` (at `p`, heading `h`) follows: the nearest by
/// centre distance ahead within 60 m in a 1.8 m corridor; returns the bumper-to-bumper
/// gap and its speed.
pub(super) fn leader(
    snapshot: &[([f64; 2], f64, f64)],
    me: usize,
    p: [f64; 2],
    h: f64,
) -> Option<(f64, f64)> {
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

/// Velocity and heading per step from true positions (central differences): what
/// a tracker reports for the path actually driven. Below 0.5 m/s the heading is the
/// path's (a standing vehicle keeps facing along its lane).
pub(super) fn kinematics(positions: &[[f64; 2]], path_headings: &[f64]) -> Vec<([f64; 2], f64)> {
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

/// The vehicles of a scene (focal and scored first, full 110 steps, then background
/// ones), each on a random route at a safe distance from the others, with its plan:
/// desired speed and a change of it, a lane change, the crosswalks and stop line ahead.
pub(super) fn place_vehicles(
    map: &SynthMap,
    config: &SynthConfig,
    focal_kind: FocalKind,
    rng: &mut StdRng,
) -> Vec<Vehicle> {
    let total = 1 + config.scored_tracks + config.background_vehicles;
    let mut vehicles: Vec<Vehicle> = Vec::with_capacity(total);
    let mut attempts = 0;
    while vehicles.len() < total && attempts < total * 20 {
        attempts += 1;
        let important = vehicles.len() <= config.scored_tracks;
        let object_type = road_user_type(vehicles.is_empty(), important, focal_kind, rng);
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
        let route = random_route(map, start, 40.0 + speed * 12.0, rng);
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
        let lane_change = plan_lane_change(map, start, &route, s, speed, desired, cyclist, rng);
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
        let (crossings, stop_line) = hazards_ahead(map, vehicle.final_route(), s, speed);
        vehicle.crossings = crossings;
        vehicle.stop_line = stop_line;
        vehicles.push(vehicle);
    }
    vehicles
}

/// The object type of the next road user placed: the focal one's from `focal_kind`,
/// scored ones are vehicles, background ones sometimes buses, cyclists or
/// motorcyclists.
fn road_user_type(
    is_focal: bool,
    important: bool,
    focal_kind: FocalKind,
    rng: &mut StdRng,
) -> ObjectType {
    if is_focal {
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
    }
}

/// A lane change onto a neighbour of the starting lane (sometimes), finished while
/// both lanes still run side by side; afterwards the neighbour's route (and its
/// successors) is the vehicle's: (route, first step, duration in steps).
fn plan_lane_change(
    map: &SynthMap,
    start: i64,
    route: &Route,
    s: f64,
    speed: f64,
    desired: f64,
    cyclist: bool,
    rng: &mut StdRng,
) -> Option<(Route, usize, usize)> {
    let lane = &map.lanes[&start];
    if lane.is_intersection || cyclist || !rng.random_bool(0.3) {
        return None;
    }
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
        let other = random_route(map, target, route.length(), rng);
        (other, begin, duration)
    })
}

/// What a vehicle at arc length `s` will meet on `path`: each crosswalk (index, arc
/// length of its near edge) and, at an all-way stop, the stop line it can still stop at.
fn hazards_ahead(
    map: &SynthMap,
    path: &Route,
    s: f64,
    speed: f64,
) -> (Vec<(usize, f64)>, Option<f64>) {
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
    (crossings, stop_line)
}
