//! Vehicles on the lane graph: random routes along successors, placement with lane
//! changes, crosswalks, stop lines and traffic signals on the path, and the
//! intelligent-driver-model simulation (car following, stopping, yielding, waiting
//! for green, easing through intersections).

use rand::rngs::StdRng;
use rand::Rng;

use super::geometry::*;
use super::roads::SynthMap;
use super::{CrosswalkTraffic, FocalKind, SynthConfig, DT, STEPS, VEHICLE_LENGTH};
use crate::scenario::ObjectType;

/// How the drivers of a map behave beyond car following. The procedural world keeps
/// [`TrafficRules::default`] (none of these: what the main job and the golden test
/// were made with); traffic on real maps uses [`TrafficRules::real_roads`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct TrafficRules {
    /// Lateral acceleration (m/s²) drivers accept in curves: the speed ahead of a bend
    /// is limited to √(a / curvature), and drivers brake for it in time. None: no limit.
    pub(super) lateral_acceleration: Option<f64>,
    /// Vehicles whose paths cross or merge inside an intersection let the one that
    /// gets there first go (arrival time, then who is inside already).
    pub(super) yield_at_conflicts: bool,
    /// Lane changes only across a dashed mark (or none).
    pub(super) lane_changes_obey_marks: bool,
    /// The share of road users (outside intersections) that plan a lane change.
    pub(super) lane_change_share: f64,
    /// Standard deviation (m) of a driver's constant offset from the lane centreline.
    pub(super) lateral_wander: f64,
    /// How many times likelier a route goes straight on than turns (1: uniform).
    pub(super) straight_preference: f64,
    /// Routes of road users that leave the lane graph run on straight past its
    /// edge (as real tracks leave a map crop) instead of stopping there.
    pub(super) extend_dead_ends: bool,
    /// Road users are placed at least 6.5 m plus this many seconds at the faster
    /// one's speed apart (None: 9 m, whatever the speed).
    pub(super) placement_headway: Option<f64>,
    /// The share of parked vehicles observed over the whole scene within
    /// [`PARKED_SCORED_RADIUS`] of the focal agent that are scored tracks (AV2 scores
    /// parked cars too: 17 of the 31 scored tracks of the shared real scenes stand still).
    pub(super) parked_scored_share: f64,
    /// Drivers yield only to a pedestrian within this distance (m) of where their
    /// path crosses the crosswalk — in their lane or about to step into it. None: to
    /// any pedestrian anywhere on the crosswalk.
    pub(super) crosswalk_yield_radius: Option<f64>,
    /// The share of pedestrians headed for a crosswalk that stand at the kerb for a
    /// while (2–12 s, often past the scene's end) before they cross.
    pub(super) kerb_wait_share: f64,
    /// The least share of their desired speed drivers keep through intersections:
    /// each draws one between this and 1, eases to it before an intersection (braking
    /// in time) and speeds up again behind it. 1: no easing.
    pub(super) intersection_speed: f64,
    /// A focal or scored road user whose route is too short for its speed keeps that
    /// speed for the next tries (up to [`SPEED_RETRIES`]) instead of drawing a new one:
    /// otherwise placement prefers slow road users, on lanes too short for fast ones.
    pub(super) keep_drawn_speed: bool,
    /// The share of vehicles whose desired speed changes once, at a random moment
    /// 3–8 s into the scene, for no cause on the map: half brake to 0–50 % of it, half
    /// speed up to 120–160 % (the procedural world's source of surprises).
    pub(super) speed_change_share: f64,
}

/// [`TrafficRules::speed_change_share`] unless a world says otherwise.
pub const SPEED_CHANGE_SHARE: f64 = 0.35;

/// Tries a focal or scored road user keeps its drawn speed
/// ([`TrafficRules::keep_drawn_speed`]).
const SPEED_RETRIES: usize = 10;

/// [`TrafficRules::crosswalk_yield_radius`] on real maps: a lane's width.
pub(super) const CROSSWALK_YIELD_RADIUS: f64 = 3.5;
/// [`TrafficRules::kerb_wait_share`] on real maps.
pub(super) const KERB_WAIT_SHARE: f64 = 0.6;

/// Parked vehicles farther than this (m) from the focal agent at t0 are never scored.
pub(super) const PARKED_SCORED_RADIUS: f64 = 50.0;

impl Default for TrafficRules {
    fn default() -> Self {
        Self {
            lateral_acceleration: None,
            yield_at_conflicts: false,
            lane_changes_obey_marks: false,
            lane_change_share: 0.3,
            lateral_wander: 0.0,
            straight_preference: 1.0,
            extend_dead_ends: false,
            placement_headway: None,
            parked_scored_share: 0.0,
            crosswalk_yield_radius: None,
            kerb_wait_share: 0.0,
            intersection_speed: 1.0,
            keep_drawn_speed: false,
            speed_change_share: SPEED_CHANGE_SHARE,
        }
    }
}

impl TrafficRules {
    /// The rules of traffic on real maps (calibrated against real AV2 tracks:
    /// `prophnet-cli behaviour`, docs/data.md).
    pub(super) fn real_roads() -> Self {
        Self {
            lateral_acceleration: Some(3.0),
            yield_at_conflicts: true,
            lane_changes_obey_marks: true,
            lane_change_share: 0.1,
            lateral_wander: 0.3,
            straight_preference: 6.0,
            extend_dead_ends: true,
            placement_headway: Some(1.2),
            parked_scored_share: 1.0,
            crosswalk_yield_radius: None,
            kerb_wait_share: 0.0,
            intersection_speed: 1.0,
            keep_drawn_speed: false,
            speed_change_share: SPEED_CHANGE_SHARE,
        }
        .with_crosswalks(CrosswalkTraffic::default())
    }
    /// These rules with crosswalks met as `crosswalks` says.
    pub(super) fn with_crosswalks(self, crosswalks: CrosswalkTraffic) -> Self {
        let (crosswalk_yield_radius, kerb_wait_share) = match crosswalks {
            CrosswalkTraffic::Calibrated => (Some(CROSSWALK_YIELD_RADIUS), KERB_WAIT_SHARE),
            CrosswalkTraffic::AnyPedestrian => (None, 0.0),
        };
        Self {
            crosswalk_yield_radius,
            kerb_wait_share,
            ..self
        }
    }
}

/// A path through the lane graph with arc-length lookup.
#[derive(Debug, Clone)]
pub(super) struct Route {
    pub(super) points: Vec<[f64; 2]>,
    pub(super) cumulative: Vec<f64>,
    /// Arc length at which each lane of the route starts, with the lane.
    pub(super) lane_starts: Vec<(f64, i64)>,
    /// The curve speed limit at each point (m/s); empty: none.
    pub(super) speed_limits: Vec<f64>,
    /// Arc length covered by lanes (less than [`Route::length`] where the route runs
    /// on past the end of the lane graph).
    pub(super) on_lanes: f64,
}

impl Route {
    pub(super) fn new(points: Vec<[f64; 2]>) -> Self {
        let mut cumulative = vec![0.0];
        for w in points.windows(2) {
            let last = *cumulative.last().unwrap_or(&0.0);
            cumulative.push(last + crate::geometry::distance(w[0], w[1]));
        }
        let on_lanes = *cumulative.last().unwrap_or(&0.0);
        Self {
            points,
            cumulative,
            lane_starts: Vec::new(),
            speed_limits: Vec::new(),
            on_lanes,
        }
    }
    /// Sets the curve speed limits for a lateral acceleration of `lateral` m/s²: the
    /// curvature at each point is that of the circle through the route's points 5 m
    /// before, at and 5 m after it (so the jitter of a real map's centerline points
    /// does not read as a bend).
    pub(super) fn with_speed_limits(mut self, lateral: f64) -> Self {
        const HALF_SPAN: f64 = 5.0;
        self.speed_limits = self
            .cumulative
            .iter()
            .map(|&s| {
                let (from, to) = ((s - HALF_SPAN).max(0.0), (s + HALF_SPAN).min(self.length()));
                if to - from < 2.0 {
                    return f64::INFINITY;
                }
                let (a, b, c) = (self.position(from), self.position(s), self.position(to));
                let twice_area =
                    ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])).abs();
                let sides = crate::geometry::distance(a, b)
                    * crate::geometry::distance(b, c)
                    * crate::geometry::distance(a, c);
                let curvature = 2.0 * twice_area / sides.max(1e-9);
                (lateral / curvature.max(1e-6)).sqrt()
            })
            .collect();
        self
    }
    /// The highest speed at arc length `s` from which a driver braking at `braking`
    /// m/s² keeps to every curve limit within `lookahead` metres (infinite: no limit).
    pub(super) fn speed_limit_ahead(&self, s: f64, lookahead: f64, braking: f64) -> f64 {
        if self.speed_limits.is_empty() {
            return f64::INFINITY;
        }
        let first = self.cumulative.partition_point(|&c| c < s);
        self.cumulative[first..]
            .iter()
            .zip(&self.speed_limits[first..])
            .take_while(|(c, _)| **c <= s + lookahead)
            .map(|(c, limit)| (limit * limit + 2.0 * braking * (c - s)).sqrt())
            .fold(f64::INFINITY, f64::min)
    }
    pub(super) fn length(&self) -> f64 {
        *self.cumulative.last().unwrap_or(&0.0)
    }
    /// Position and heading at arc length `s`.
    pub(super) fn pose(&self, s: f64) -> ([f64; 2], f64) {
        let (i, position) = self.locate(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        (position, (b[1] - a[1]).atan2(b[0] - a[0]))
    }
    /// Position at arc length `s` (no heading: curvature needs only positions, and the
    /// heading's atan2 was a fifth of the real-map generator's time).
    pub(super) fn position(&self, s: f64) -> [f64; 2] {
        self.locate(s).1
    }
    /// The segment holding arc length `s` (clamped to the route) and the point there.
    fn locate(&self, s: f64) -> (usize, [f64; 2]) {
        let s = s.clamp(0.0, self.length());
        let i = match self.cumulative.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let (a, b) = (self.points[i], self.points[i + 1]);
        let span = (self.cumulative[i + 1] - self.cumulative[i]).max(1e-9);
        let t = ((s - self.cumulative[i]) / span).clamp(0.0, 1.0);
        (i, [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])])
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

/// Random route from a lane: follows random successors for at least `min_length` m
/// (with [`TrafficRules::straight_preference`], a successor that keeps the heading
/// is that many times likelier than a turn). Where the lane graph ends first and
/// [`TrafficRules::extend_dead_ends`] is set, the route runs on straight past the
/// map's edge ([`Route::on_lanes`] says how much of it is on lanes). Without curve
/// speed limits: [`with_curve_limits`] adds them once a road user takes the route.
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
        current = if map.rules.straight_preference == 1.0 {
            successors[rng.random_range(0..successors.len())]
        } else {
            let heading = end_heading(&points);
            let weights: Vec<f64> = successors
                .iter()
                .map(|id| {
                    let next = &map.lanes[id].points;
                    let turn = crate::geometry::wrap_angle(end_heading(next) - heading);
                    if turn.abs() < 0.5 {
                        map.rules.straight_preference
                    } else {
                        1.0
                    }
                })
                .collect();
            let mut pick = rng.random_range(0.0..weights.iter().sum::<f64>());
            let mut chosen = successors[0];
            for (id, weight) in successors.iter().zip(&weights) {
                chosen = *id;
                if pick < *weight {
                    break;
                }
                pick -= weight;
            }
            chosen
        };
        let next = &map.lanes[&current].points;
        lane_starts.push((length, current));
        length += crate::geometry::polyline_length(next);
        points.extend_from_slice(&next[1..]);
    }
    let on_lanes = length;
    if map.rules.extend_dead_ends && length < min_length {
        let heading = end_heading(&points);
        let end = points[points.len() - 1];
        let tail = line(
            end,
            add(end, scale(unit(heading), min_length - length + 5.0)),
            2.0,
        );
        points.extend_from_slice(&tail[1..]);
    }
    let mut route = Route::new(points);
    route.lane_starts = lane_starts;
    route.on_lanes = on_lanes;
    route
}

/// The route with the map's curve speed limits, if its rules have them (computed
/// only for routes a road user keeps: most placements are rejected).
pub(super) fn with_curve_limits(map: &SynthMap, route: Route) -> Route {
    match map.rules.lateral_acceleration {
        Some(lateral) => route.with_speed_limits(lateral),
        None => route,
    }
}

/// The heading of a polyline's last segment.
fn end_heading(points: &[[f64; 2]]) -> f64 {
    let (a, b) = (points[points.len() - 2], points[points.len() - 1]);
    (b[1] - a[1]).atan2(b[0] - a[0])
}

/// A simulated road user that follows a route (vehicle, bus, motorcycle, bicycle).
#[derive(Clone)]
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
    /// The crosswalks the path crosses, in no particular order.
    pub(super) crossings: Vec<CrosswalkAhead>,
    /// The stop line of an all-way stop ahead (arc length), until the stop is done.
    pub(super) stop_line: Option<f64>,
    /// Steps to wait at the stop line, and when the vehicle came to a halt there.
    pub(super) stop_wait: usize,
    pub(super) stopped_at: Option<usize>,
    /// The signal-controlled intersection entries ahead ([`SignalPlan`]).
    pub(super) signal_lines: Vec<SignalLine>,
    /// The share of its desired speed the driver keeps through intersections, and
    /// where (first and last arc length) its path runs through them
    /// ([`TrafficRules::intersection_speed`]; empty: no easing).
    pub(super) intersection_speed: f64,
    pub(super) intersections: Vec<(f64, f64)>,
    /// True positions per step (the path actually driven).
    pub(super) positions: Vec<[f64; 2]>,
    /// The path's heading per step (used when standing still).
    pub(super) path_headings: Vec<f64>,
    /// The driver's constant offset to the right of the lane centreline (m).
    pub(super) lateral_offset: f64,
    /// Where this vehicle's path crosses or merges with another's inside an
    /// intersection ([`TrafficRules::yield_at_conflicts`]).
    pub(super) conflicts: Vec<Conflict>,
}

/// Where a vehicle's path meets a crosswalk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct CrosswalkAhead {
    /// The crosswalk (index into the map's crossings).
    pub(super) crossing: usize,
    /// Arc length of the crosswalk's near edge along the path.
    pub(super) at: f64,
    /// The point of the path on the crosswalk's axis.
    pub(super) meets: [f64; 2],
}

/// The traffic signals of a real-map scene: every intersection runs one two-phase
/// cycle — approaches within 45° of `axis` (either way) have green in the first half,
/// the crossing ones in the second — with 2 s of amber and all-red before each change,
/// when a driver who can still stop comfortably stops.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct SignalPlan {
    /// Steps per cycle.
    pub(super) cycle: usize,
    /// Where in its cycle the plan is at step 0.
    pub(super) offset: usize,
    /// Heading (radians) of the approaches that have green first.
    pub(super) axis: f64,
}

/// Steps of amber and all-red before each change of a [`SignalPlan`].
const SIGNAL_CLEARANCE: usize = 20;

impl SignalPlan {
    /// A plan for `map`: a 60–100 s cycle at a random point, its axis the heading at
    /// its start of an intersection lane that an entry lane leads to. None: no entry
    /// lane leads into an intersection.
    pub(super) fn draw(map: &SynthMap, rng: &mut StdRng) -> Option<Self> {
        let first = map
            .entry_lanes
            .iter()
            .flat_map(|id| &map.lanes[id].successors)
            .filter_map(|id| map.lanes.get(id))
            .find(|lane| lane.is_intersection && lane.points.len() >= 2)?;
        let axis = end_heading(&first.points[..2]);
        let cycle = rng.random_range(600..1000);
        Some(Self {
            cycle,
            offset: rng.random_range(0..cycle),
            axis,
        })
    }
    /// The stop line at arc length `at` of an approach heading `heading` into an
    /// intersection.
    fn line(&self, at: f64, heading: f64) -> SignalLine {
        let off_axis = crate::geometry::wrap_angle(heading - self.axis).abs();
        let crossing =
            off_axis > std::f64::consts::FRAC_PI_4 && off_axis < 3.0 * std::f64::consts::FRAC_PI_4;
        let half = self.cycle / 2;
        SignalLine {
            at,
            cycle: self.cycle,
            offset: self.offset + if crossing { half } else { 0 },
            green: half - SIGNAL_CLEARANCE,
        }
    }
}

/// The stop line of one signal-controlled approach on a vehicle's path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct SignalLine {
    /// Arc length of the line along the path.
    pub(super) at: f64,
    cycle: usize,
    offset: usize,
    /// Steps of green at the start of each cycle (from `offset`).
    green: usize,
}

impl SignalLine {
    /// Whether the approach may enter at `step`.
    pub(super) fn is_green(&self, step: usize) -> bool {
        (step + self.offset) % self.cycle < self.green
    }
}

/// Pedestrians on the crosswalks at one step: `[c]` holds the positions of those on
/// crosswalk `c`.
pub(super) type OnCrosswalks = Vec<Vec<[f64; 2]>>;

/// A point inside an intersection that two vehicles' paths share.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Conflict {
    /// The other vehicle (index into the scene's vehicles).
    pub(super) other: usize,
    /// Arc length of the point on this vehicle's path and on the other's.
    pub(super) at: f64,
    pub(super) other_at: f64,
    /// How far before the point a vehicle that gives way stops, and how far past it
    /// the other must be (m): more where the paths meet at a shallow angle.
    pub(super) clearance: f64,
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
        let (p, h) = match &self.lane_change {
            Some((other, _, _)) if w > 0.0 => {
                let (q, g) = other.pose(self.s);
                let blended = [p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])];
                let heading = h + w * crate::geometry::wrap_angle(g - h);
                (blended, heading)
            }
            _ => (p, h),
        };
        if self.lateral_offset == 0.0 {
            return (p, h);
        }
        (add(p, scale(right_of(unit(h)), self.lateral_offset)), h)
    }
    /// The route the vehicle drives on at `step` (the neighbour's once a lane change
    /// is half done).
    fn route_at(&self, step: usize) -> &Route {
        if self.change_weight(step) > 0.5 {
            self.final_route()
        } else {
            &self.route
        }
    }
}

/// Simulates vehicles with IDM car following over `STEPS` steps; `crosswalk_users`
/// says who is on each crosswalk at each step: vehicles yield to them (to those within
/// `yield_radius` of their path, if given).
pub(super) fn simulate(
    vehicles: &mut [Vehicle],
    crosswalk_users: &[OnCrosswalks],
    yield_radius: Option<f64>,
) {
    let (a_max, b_comf, s0, headway): (f64, f64, f64, f64) = (1.5, 2.0, 2.0, 1.2);
    for (step, on_crosswalks) in crosswalk_users.iter().enumerate().take(STEPS) {
        let snapshot: Vec<([f64; 2], f64, f64)> = vehicles
            .iter()
            .map(|v| {
                let (p, h) = v.pose(step);
                (p, h, v.speed)
            })
            .collect();
        let progress: Vec<(f64, f64)> = vehicles.iter().map(|v| (v.s, v.speed)).collect();
        // Who waits at (or brakes for) a red light: nobody gives way to them.
        let held: Vec<Option<f64>> = vehicles.iter().map(|v| held_at(v, step)).collect();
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
            if let Some(line) = held[i] {
                obstacle(line, &mut gap, &mut leader_speed);
            }
            for crosswalk in &v.crossings {
                let distance = crosswalk.at - v.s - VEHICLE_LENGTH / 2.0;
                let in_path = on_crosswalks[crosswalk.crossing].iter().any(|&p| {
                    yield_radius
                        .is_none_or(|radius| crate::geometry::distance(p, crosswalk.meets) < radius)
                });
                if in_path && distance > -1.0 && can_still_stop(v.speed, distance) {
                    obstacle(crosswalk.at, &mut gap, &mut leader_speed);
                }
            }
            for conflict in &v.conflicts {
                let distance = conflict.at - v.s - VEHICLE_LENGTH / 2.0;
                if distance > -1.0
                    && distance < 50.0
                    && can_still_stop(v.speed, distance)
                    && held[conflict.other].is_none()
                    && gives_way(i, v.s, v.speed, conflict, &progress)
                {
                    obstacle(
                        conflict.at - conflict.clearance,
                        &mut gap,
                        &mut leader_speed,
                    );
                }
            }
            let curve_limit = v
                .route_at(step)
                .speed_limit_ahead(v.s, 60.0, b_comf)
                .max(1.0);
            let eased = v.desired_speed * v.intersection_speed;
            let intersection_limit = v
                .intersections
                .iter()
                .filter(|(_, end)| *end > v.s)
                .map(|(start, _)| (eased * eased + 2.0 * b_comf * (start - v.s).max(0.0)).sqrt())
                .fold(f64::INFINITY, f64::min);
            let desired = v.desired_speed.min(curve_limit).min(intersection_limit);
            let free = 1.0 - (v.speed / desired.max(0.1)).powi(4);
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

/// The stop line at which `vehicle` waits at `step`: the next signal ahead, when it
/// is not green and the vehicle can still stop comfortably before it (or is nearly
/// halted already).
fn held_at(vehicle: &Vehicle, step: usize) -> Option<f64> {
    let (next, distance) = vehicle
        .signal_lines
        .iter()
        .map(|line| (line, line.at - vehicle.s - VEHICLE_LENGTH / 2.0))
        .find(|(_, distance)| *distance > -1.0)?;
    (!next.is_green(step) && can_still_stop(vehicle.speed, distance)).then_some(next.at)
}

/// Metres a driver at `speed` needs to brake to a halt at a comfortable 3 m/s².
fn comfortable_stopping_distance(speed: f64) -> f64 {
    speed * speed / (2.0 * 3.0)
}

/// Whether a driver at `speed` whose front is `distance` metres from an obstacle
/// still stops for it: it can brake to a halt before it
/// ([`comfortable_stopping_distance`]), or it is nearly halted already (below 2 m/s).
fn can_still_stop(speed: f64, distance: f64) -> bool {
    distance > comfortable_stopping_distance(speed) || speed < 2.0
}

/// Whether vehicle `me` (at arc length `s`, `speed`) lets the other vehicle of
/// `conflict` through first: the other is already inside the conflict zone (and
/// deeper in than `me`), or gets there sooner (ties: the lower index goes first).
/// `progress[j]` is vehicle j's (arc length, speed) at this step.
fn gives_way(me: usize, s: f64, speed: f64, conflict: &Conflict, progress: &[(f64, f64)]) -> bool {
    let (other_s, other_speed) = progress[conflict.other];
    let other_distance = conflict.other_at - other_s;
    if other_distance < -conflict.clearance.max(VEHICLE_LENGTH) {
        return false; // it is through
    }
    let my_distance = conflict.at - s;
    // Inside the zone: negative keys, deeper in first.
    let key = |distance: f64, speed: f64| {
        if distance < VEHICLE_LENGTH {
            distance - 1000.0
        } else {
            distance / speed.max(0.5)
        }
    };
    let (mine, theirs) = (key(my_distance, speed), key(other_distance, other_speed));
    theirs < mine - 0.5 || ((theirs - mine).abs() <= 0.5 && conflict.other < me)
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
    // (slot, speed, tries): the speed the next focal or scored road user keeps.
    let mut kept_speed: Option<(usize, f64, usize)> = None;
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
        let drawn: f64 = match object_type {
            ObjectType::Cyclist => rng.random_range(3.0..7.0),
            ObjectType::Motorcyclist => rng.random_range(6.0..map.speed_range.1 + 2.0),
            _ if important => rng.random_range(map.speed_range.0..map.speed_range.1),
            _ => rng.random_range(2.0..map.speed_range.1 + 1.0),
        };
        let speed = match kept_speed {
            Some((slot, speed, _)) if slot == vehicles.len() => speed,
            _ => drawn,
        };
        let route = random_route(map, start, 40.0 + speed * 12.0, rng);
        let first_len = crate::geometry::polyline_length(&map.lanes[&start].points);
        let s = rng.random_range(0.0..first_len.max(1.0) * 0.9);
        let p = route.position(s);
        // Keep a safe distance from vehicles already placed (with a placement
        // headway: the time gap at the faster one's speed on top of 6.5 m).
        let clash = vehicles.iter().any(|v| {
            let q = v.route.position(v.s);
            let spacing = map
                .rules
                .placement_headway
                .map_or(9.0, |headway| 6.5 + headway * speed.max(v.speed));
            crate::geometry::distance(p, q) < spacing
        });
        let too_short = important && route.on_lanes - s < speed * 11.5 + 5.0;
        if too_short && map.rules.keep_drawn_speed {
            kept_speed = match kept_speed {
                Some((slot, speed, tries)) if slot == vehicles.len() => {
                    (tries < SPEED_RETRIES).then_some((slot, speed, tries + 1))
                }
                _ => Some((vehicles.len(), speed, 1)),
            };
        }
        if clash || too_short {
            continue;
        }
        kept_speed = None;
        let route = with_curve_limits(map, route);
        let desired = if cyclist {
            rng.random_range(3.0..6.0)
        } else {
            (speed + rng.random_range(-1.0..3.0)).max(2.0)
        };
        let speed_change = if rng.random_bool(map.rules.speed_change_share) {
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
            signal_lines: Vec::new(),
            intersection_speed: 1.0,
            intersections: Vec::new(),
            positions: Vec::with_capacity(STEPS),
            path_headings: Vec::with_capacity(STEPS),
            lateral_offset: 0.0,
            conflicts: Vec::new(),
        };
        if map.rules.lateral_wander > 0.0 && !cyclist {
            let wander = map.rules.lateral_wander;
            vehicle.lateral_offset = rng.random_range(-1.0..1.0) * wander * 1.7;
        }
        let (crossings, stop_line) = hazards_ahead(map, vehicle.final_route(), s, speed);
        vehicle.crossings = crossings;
        vehicle.stop_line = stop_line;
        if map.rules.intersection_speed < 1.0 {
            vehicle.intersection_speed = rng.random_range(map.rules.intersection_speed..1.0);
            vehicle.intersections = intersection_stretches(map, vehicle.final_route())
                .into_iter()
                .map(|(_, start, end)| (start, end))
                .collect();
        }
        if let Some(plan) = &map.signals {
            vehicle.signal_lines = signal_lines(map, plan, vehicle.final_route(), s);
        }
        vehicles.push(vehicle);
    }
    if map.rules.yield_at_conflicts {
        find_conflicts(map, &mut vehicles);
    }
    vehicles
}

/// The stretches of `route` on intersection lanes: (lane, first and last arc length).
fn intersection_stretches(map: &SynthMap, route: &Route) -> Vec<(i64, f64, f64)> {
    let ends = route
        .lane_starts
        .iter()
        .skip(1)
        .map(|(at, _)| *at)
        .chain([route.length()]);
    route
        .lane_starts
        .iter()
        .zip(ends)
        .filter(|((_, lane), _)| map.lanes.get(lane).is_some_and(|l| l.is_intersection))
        .map(|(&(start, lane), end)| (lane, start, end))
        .collect()
}

/// Where two stretches of route cross: the first crossing along `a`'s stretch
/// (arc lengths on both), or where they end together (a merge). Paths that only
/// share their start (a split) do not conflict.
fn stretch_crossing(a: (&Route, f64, f64), b: (&Route, f64, f64)) -> Option<(f64, f64)> {
    let indices = |route: &Route, from: f64, to: f64| {
        let first = route
            .cumulative
            .partition_point(|&c| c < from)
            .saturating_sub(1);
        let last = route
            .cumulative
            .partition_point(|&c| c <= to)
            .min(route.points.len() - 1);
        first..last
    };
    let (ra, a_from, a_to) = a;
    let (rb, b_from, b_to) = b;
    for i in indices(ra, a_from, a_to) {
        for j in indices(rb, b_from, b_to) {
            let Some((t, u)) = segment_intersection(
                ra.points[i],
                ra.points[i + 1],
                rb.points[j],
                rb.points[j + 1],
            ) else {
                continue;
            };
            let at = ra.cumulative[i] + t * (ra.cumulative[i + 1] - ra.cumulative[i]);
            let other_at = rb.cumulative[j] + u * (rb.cumulative[j + 1] - rb.cumulative[j]);
            if at - a_from < 1.5 && other_at - b_from < 1.5 {
                continue; // a split where both paths leave the same lane
            }
            return Some((at, other_at));
        }
    }
    let end_a = ra.position(a_to);
    let end_b = rb.position(b_to);
    (crate::geometry::distance(end_a, end_b) < 1.0).then_some((a_to, b_to))
}

/// Segment p1–p2 against q1–q2: the parameters along both where they cross.
fn segment_intersection(
    p1: [f64; 2],
    p2: [f64; 2],
    q1: [f64; 2],
    q2: [f64; 2],
) -> Option<(f64, f64)> {
    let r = [p2[0] - p1[0], p2[1] - p1[1]];
    let d = [q2[0] - q1[0], q2[1] - q1[1]];
    let denominator = r[0] * d[1] - r[1] * d[0];
    if denominator.abs() < 1e-12 {
        return None;
    }
    let w = [q1[0] - p1[0], q1[1] - p1[1]];
    let t = (w[0] * d[1] - w[1] * d[0]) / denominator;
    let u = (w[0] * r[1] - w[1] * r[0]) / denominator;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)).then_some((t, u))
}

/// Every pair of vehicles whose paths (after any lane change) cross or merge on
/// different intersection lanes ahead of both, recorded on both vehicles.
pub(super) fn find_conflicts(map: &SynthMap, vehicles: &mut [Vehicle]) {
    let stretches: Vec<Vec<(i64, f64, f64)>> = vehicles
        .iter()
        .map(|v| {
            let mut ahead = intersection_stretches(map, v.final_route());
            ahead.retain(|(_, _, end)| *end > v.s);
            ahead
        })
        .collect();
    let mut found = Vec::new();
    for i in 0..vehicles.len() {
        for j in i + 1..vehicles.len() {
            let (ri, rj) = (vehicles[i].final_route(), vehicles[j].final_route());
            let shared = |lane: i64| stretches[j].iter().any(|(other, _, _)| *other == lane);
            'pair: for &(lane_i, from_i, to_i) in &stretches[i] {
                if shared(lane_i) {
                    continue;
                }
                for &(lane_j, from_j, to_j) in &stretches[j] {
                    if lane_j == lane_i {
                        continue;
                    }
                    if let Some((at, other_at)) =
                        stretch_crossing((ri, from_i, to_i), (rj, from_j, to_j))
                    {
                        if at > vehicles[i].s && other_at > vehicles[j].s {
                            found.push((i, j, at, other_at));
                            break 'pair;
                        }
                    }
                }
            }
        }
    }
    for (i, j, at, other_at) in found {
        let (_, heading) = vehicles[i].final_route().pose(at);
        let (_, other_heading) = vehicles[j].final_route().pose(other_at);
        let angle = crate::geometry::wrap_angle(heading - other_heading).abs();
        // Two metres of side clearance between the paths (12 m at most: merges).
        let clearance = (2.5 / angle.sin().max(0.2)).clamp(2.5, 12.0);
        vehicles[i].conflicts.push(Conflict {
            other: j,
            at,
            other_at,
            clearance,
        });
        vehicles[j].conflicts.push(Conflict {
            other: i,
            at: other_at,
            other_at: at,
            clearance,
        });
    }
}

/// Whether a lane change across `mark` is allowed (dashed lines or none).
fn crossable(mark: &str) -> bool {
    matches!(
        mark,
        "DASHED_WHITE" | "DASHED_YELLOW" | "DOUBLE_DASH_WHITE" | "DOUBLE_DASH_YELLOW" | "NONE"
    )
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
    if lane.is_intersection || cyclist || !rng.random_bool(map.rules.lane_change_share) {
        return None;
    }
    let obey = map.rules.lane_changes_obey_marks;
    let options: Vec<i64> = [
        lane.left_neighbor
            .filter(|_| !obey || crossable(lane.left_mark)),
        lane.right_neighbor
            .filter(|_| !obey || crossable(lane.right_mark)),
    ]
    .into_iter()
    .flatten()
    .filter(|id| map.lanes.contains_key(id))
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
        let other = with_curve_limits(map, random_route(map, target, route.length(), rng));
        (other, begin, duration)
    })
}

/// What a vehicle at arc length `s` will meet on `path`: each crosswalk ahead and, at
/// an all-way stop, the stop line it can still stop at.
fn hazards_ahead(
    map: &SynthMap,
    path: &Route,
    s: f64,
    speed: f64,
) -> (Vec<CrosswalkAhead>, Option<f64>) {
    let crossings: Vec<CrosswalkAhead> = map
        .crossings
        .iter()
        .enumerate()
        .filter_map(|(crossing, quad)| {
            let (a, b) = crossing_axis(quad);
            path.first_near(a, b, 1.2).map(|on_axis| CrosswalkAhead {
                crossing,
                at: on_axis - 2.0,
                meets: path.pose(on_axis).0,
            })
        })
        .filter(|crosswalk| crosswalk.at > s)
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
        .filter(|line| {
            line - s - VEHICLE_LENGTH / 2.0 > comfortable_stopping_distance(speed) + 1.0
        });
    (crossings, stop_line)
}

/// The signal stop lines on `path` ahead of arc length `s`: 1 m before each lane that
/// enters an intersection from outside one, in path order.
pub(super) fn signal_lines(
    map: &SynthMap,
    plan: &SignalPlan,
    path: &Route,
    s: f64,
) -> Vec<SignalLine> {
    let inside = |lane: &i64| map.lanes.get(lane).is_some_and(|l| l.is_intersection);
    path.lane_starts
        .windows(2)
        .filter(|pair| !inside(&pair[0].1) && inside(&pair[1].1))
        .map(|pair| pair[1].0 - 1.0)
        .filter(|&line| line > s)
        .map(|line| plan.line(line, path.pose(line).1))
        .collect()
}
