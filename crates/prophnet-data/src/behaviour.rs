//! How road users move, measured on scenes: the distributions that matter for
//! forecasting — speed at t0 by object type, longitudinal acceleration, yaw rate,
//! time stopped, the share of focal agents that turn, what slowing vehicles do next
//! (stop, or go on at what share of their speed), how far road users end from where
//! their t0 velocity would have taken them (by speed band), and (with a map) the
//! lateral offset from the nearest lane centerline. Measured the same way on real and
//! on synthetic scenes, so the synthetic drivers can be calibrated against the real
//! ones (`prophnet-cli behaviour DATA --json`, docs/data.md).
//!
//! Kinematics come from positions, smoothed over one second (speed and heading from
//! the displacement between 0.5 s before and 0.5 s after a step; acceleration and
//! yaw rate from those one second apart) — not from the files' velocity columns — so
//! AV2 scenes, AV1 sequences (no velocity column, noisier positions) and synthetic
//! scenes are measured alike and tracker noise does not read as motion.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::map::ArgoverseMap;
use crate::scenario::{ObjectCategory, ObjectType, Scenario, Track};

/// Seconds per step (10 Hz in both datasets).
const DT: f64 = 0.1;
/// Half the smoothing window (steps): 0.5 s.
const HALF_WINDOW: usize = 5;
/// Below this speed (m/s) a road user is stopped, and its heading is not measured.
pub const STOPPED_SPEED: f64 = 0.5;
/// Yaw rate is measured only where the road user moves at least this fast (m/s)
/// before and after: slower, a heading from positions is mostly tracking noise.
pub const YAW_MIN_SPEED: f64 = 2.0;
/// A focal agent turns when its heading changes by more than this between t0 and
/// the end of its future (degrees).
pub const TURN_DEGREES: f64 = 30.0;

/// A vehicle is slowing at t0 when it moves at least this fast (m/s) then …
pub const SLOWING_MIN_SPEED: f64 = 3.0;
/// … and its speed fell by at least this much (m/s) over the second before t0.
pub const SLOWING_DROP: f64 = 1.0;
/// Steps after t0 within which a slowing vehicle that stops counts as stopping
/// (2.5 s: the smoothed speed then needs positions up to 3 s after t0, which AV1's
/// sequences have).
pub const STOP_HORIZON: usize = 25;

/// Lower edges (m/s) of the speed bands of [`Behaviour::constant_velocity_deviation`];
/// the last band is open above.
pub const DEVIATION_SPEED_BANDS: [f64; 6] = [0.0, 0.5, 2.0, 5.0, 8.0, 12.0];

/// A distribution summarised by its quantiles.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub count: usize,
    pub median: f64,
    pub p10: f64,
    pub p90: f64,
    pub mean: f64,
}

impl Summary {
    /// The summary of `values` (empty: all zeros).
    pub fn of(mut values: Vec<f64>) -> Self {
        values.retain(|v| v.is_finite());
        if values.is_empty() {
            return Self::default();
        }
        values.sort_by(f64::total_cmp);
        let quantile = |q: f64| {
            let at = q * (values.len() - 1) as f64;
            let (low, high) = (at.floor() as usize, at.ceil() as usize);
            values[low] + (values[high] - values[low]) * (at - low as f64)
        };
        Self {
            count: values.len(),
            median: quantile(0.5),
            p10: quantile(0.1),
            p90: quantile(0.9),
            mean: values.iter().sum::<f64>() / values.len() as f64,
        }
    }
}

/// The measured behaviour of one group of road users.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Kinematics {
    /// Speed at t0 (m/s), of the tracks observed at t0.
    pub speed_t0: Summary,
    /// |longitudinal acceleration| (m/s²) at every step where it is measured (moving).
    pub abs_longitudinal_acceleration: Summary,
    /// |yaw rate| (deg/s) at every step where the road user moves at least
    /// [`YAW_MIN_SPEED`].
    pub abs_yaw_rate: Summary,
    /// Share of each track's measured steps spent stopped (0–1), one value per track.
    pub stopped_share: Summary,
}

/// How far the road users of one speed band end from constant velocity.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DeviationBand {
    /// Speeds at t0 (m/s) from this …
    pub from_speed: f64,
    /// … up to this (None: no upper edge).
    pub to_speed: Option<f64>,
    /// Distance (m) from the position at the end of the future to the position at t0
    /// plus the t0 velocity times the future's length.
    pub deviation: Summary,
}

/// Everything [`measure`] reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Behaviour {
    pub scenes: usize,
    /// By object type (`vehicle`, `pedestrian`, …; AV1's road users are `others`).
    pub by_type: BTreeMap<String, Kinematics>,
    /// Focal agents only.
    pub focal: Kinematics,
    /// Focal agents that are vehicles (AV1's focal agents all are).
    pub focal_vehicles: Kinematics,
    /// Share of the focal agents with a full future whose heading changes by more than
    /// [`TURN_DEGREES`] between t0 and the end of the future.
    pub focal_turning_share: f64,
    pub focal_with_future: usize,
    /// Distance (m) from a moving vehicle's position at t0 to the nearest lane
    /// centerline of the scene's map (AV2 only; empty without maps).
    pub vehicle_lateral_offset: Summary,
    /// Vehicles slowing at t0 (at least [`SLOWING_MIN_SPEED`], [`SLOWING_DROP`] slower
    /// than a second before) and observed [`STOP_HORIZON`] steps on: every vehicle
    /// track on AV2, the focal agent on AV1 (its other road users have no type).
    #[serde(default)]
    pub slowing_vehicles: usize,
    /// The share of those that stop (smoothed speed below [`STOPPED_SPEED`]) within
    /// [`STOP_HORIZON`] steps: does slowing down mean stopping, or slowing to turn
    /// and going on?
    #[serde(default)]
    pub slowing_vehicles_stopping_share: f64,
    /// Their speed [`STOP_HORIZON`] steps after t0 over their speed at t0: below 1,
    /// they go on slowing; near 1, they hold the speed they slowed to.
    #[serde(default)]
    pub slowing_vehicles_speed_ratio: Summary,
    /// Every measured road user observed at t0 and at the end of the future, by its
    /// speed at t0 ([`DEVIATION_SPEED_BANDS`]): how far it ends from constant
    /// velocity (the t0 velocity of the file, AV1's derived from positions). What a
    /// forecaster's most probable mode has to beat; a world whose drivers brake or
    /// turn for no reason on the map deviates more than real traffic.
    #[serde(default)]
    pub constant_velocity_deviation: Vec<DeviationBand>,
    /// The length (s) of the future those deviations are measured over (the longest
    /// future of the scenes: 6 s on AV2, 3 s on AV1).
    #[serde(default)]
    pub constant_velocity_horizon_s: f64,
}

/// Speeds and headings of a track's consecutive steps (runs without gaps), each from
/// the displacement over the second around it (runs shorter than that are left out).
fn motion_of(track: &Track) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut run: Vec<([f64; 2], usize)> = Vec::new();
    for state in &track.states {
        if run.last().is_some_and(|(_, t)| *t + 1 != state.timestep) {
            runs.push(std::mem::take(&mut run));
        }
        run.push((state.position, state.timestep));
    }
    runs.push(run);
    runs.into_iter()
        .filter(|run| run.len() > 2 * HALF_WINDOW)
        .map(|run| {
            (HALF_WINDOW..run.len() - HALF_WINDOW)
                .map(|i| {
                    let (a, b) = (run[i - HALF_WINDOW].0, run[i + HALF_WINDOW].0);
                    let span = 2.0 * HALF_WINDOW as f64 * DT;
                    let v = [(b[0] - a[0]) / span, (b[1] - a[1]) / span];
                    (v[0].hypot(v[1]), v[1].atan2(v[0]))
                })
                .collect()
        })
        .collect()
}

/// The speed at step `t` from the displacement over the second around it (None when
/// the track is not observed at both ends).
fn smoothed_speed(track: &Track, t: usize) -> Option<f64> {
    let a = track.state_at(t.checked_sub(HALF_WINDOW)?)?.position;
    let b = track.state_at(t + HALF_WINDOW)?.position;
    Some((b[0] - a[0]).hypot(b[1] - a[1]) / (2.0 * HALF_WINDOW as f64 * DT))
}

/// For a vehicle slowing at `t0`: whether it stops within [`STOP_HORIZON`] steps, and
/// its speed then over its speed at t0 (None: not slowing, or not observed long
/// enough to say).
fn slowing_then_stops(track: &Track, t0: usize) -> Option<(bool, f64)> {
    let now = smoothed_speed(track, t0)?;
    let before = smoothed_speed(track, t0.checked_sub(10)?)?;
    if now < SLOWING_MIN_SPEED || before - now < SLOWING_DROP {
        return None;
    }
    let after: Vec<f64> = (t0 + 1..=t0 + STOP_HORIZON)
        .map(|t| smoothed_speed(track, t))
        .collect::<Option<_>>()?;
    let stops = after.iter().any(|&speed| speed < STOPPED_SPEED);
    Some((stops, after[after.len() - 1] / now))
}

/// Samples of one group, before they are summarised.
#[derive(Default)]
struct Samples {
    speed_t0: Vec<f64>,
    acceleration: Vec<f64>,
    yaw_rate: Vec<f64>,
    stopped_share: Vec<f64>,
}

impl Samples {
    fn add(&mut self, track: &Track, t0: usize) {
        if let Some(state) = track.state_at(t0) {
            // The file's velocity where it has one; AV1 tracks get it derived from
            // positions by the reader.
            self.speed_t0
                .push(state.velocity[0].hypot(state.velocity[1]));
        }
        let mut steps = 0usize;
        let mut stopped = 0usize;
        let span = 2 * HALF_WINDOW;
        for run in motion_of(track) {
            for (i, &(speed, _)) in run.iter().enumerate() {
                steps += 1;
                if speed < STOPPED_SPEED {
                    stopped += 1;
                    continue;
                }
                let (Some(&(before, from)), Some(&(after, to))) = (
                    i.checked_sub(HALF_WINDOW).and_then(|j| run.get(j)),
                    run.get(i + HALF_WINDOW),
                ) else {
                    continue;
                };
                let seconds = span as f64 * DT;
                if before >= STOPPED_SPEED && after >= STOPPED_SPEED {
                    self.acceleration.push(((after - before) / seconds).abs());
                }
                if before >= YAW_MIN_SPEED && after >= YAW_MIN_SPEED {
                    let turn = crate::geometry::wrap_angle(to - from);
                    self.yaw_rate.push((turn / seconds).abs().to_degrees());
                }
            }
        }
        if steps > 0 {
            self.stopped_share.push(stopped as f64 / steps as f64);
        }
    }

    fn summarise(self) -> Kinematics {
        Kinematics {
            speed_t0: Summary::of(self.speed_t0),
            abs_longitudinal_acceleration: Summary::of(self.acceleration),
            abs_yaw_rate: Summary::of(self.yaw_rate),
            stopped_share: Summary::of(self.stopped_share),
        }
    }
}

/// Accumulates scenes into a [`Behaviour`].
#[derive(Default)]
pub struct BehaviourMeter {
    scenes: usize,
    by_type: BTreeMap<String, Samples>,
    focal: Samples,
    focal_vehicles: Samples,
    turning: usize,
    focal_with_future: usize,
    lateral: Vec<f64>,
    slowing: usize,
    slowing_stopped: usize,
    slowing_speed_ratio: Vec<f64>,
    deviation: [Vec<f64>; DEVIATION_SPEED_BANDS.len()],
    horizon_steps: usize,
}

/// Road users that are not moving objects of the scene (AV2's static objects and the
/// unknown/background kinds): left out of the kinematics.
fn measured(object_type: ObjectType) -> bool {
    !matches!(
        object_type,
        ObjectType::Static
            | ObjectType::Background
            | ObjectType::Construction
            | ObjectType::RiderlessBicycle
            | ObjectType::Unknown
    )
}

impl BehaviourMeter {
    /// Adds one scene (its map, when it has one, for the lateral offsets).
    pub fn add(&mut self, scenario: &Scenario, map: Option<&ArgoverseMap>) {
        let Some(t0) = scenario.current_step() else {
            return;
        };
        self.scenes += 1;
        let centerlines: Vec<Vec<[f64; 2]>> = map
            .map(|m| {
                m.lane_segments
                    .values()
                    .map(|l| l.centerline.iter().map(|p| p.xy()).collect())
                    .collect()
            })
            .unwrap_or_default();
        let horizon = scenario.future_capacity(t0);
        self.horizon_steps = self.horizon_steps.max(horizon);
        for track in &scenario.tracks {
            if !measured(track.object_type) {
                continue;
            }
            if let Some((speed, deviation)) = constant_velocity_deviation(track, t0, horizon) {
                let band = DEVIATION_SPEED_BANDS
                    .iter()
                    .rposition(|&from| speed >= from)
                    .unwrap_or(0);
                self.deviation[band].push(deviation);
            }
            self.by_type
                .entry(track.object_type.as_str().to_string())
                .or_default()
                .add(track, t0);
            if track.category == ObjectCategory::Focal {
                self.focal.add(track, t0);
                // AV1's focal agent has no type (`others`): it is a vehicle.
                if matches!(track.object_type, ObjectType::Vehicle | ObjectType::Others) {
                    self.focal_vehicles.add(track, t0);
                }
                self.add_turn(scenario, track, t0);
            }
            let av1_focal =
                track.object_type == ObjectType::Others && track.category == ObjectCategory::Focal;
            if track.object_type == ObjectType::Vehicle || av1_focal {
                if let Some((stops, ratio)) = slowing_then_stops(track, t0) {
                    self.slowing += 1;
                    self.slowing_stopped += usize::from(stops);
                    self.slowing_speed_ratio.push(ratio);
                }
            }
            if track.object_type == ObjectType::Vehicle && !centerlines.is_empty() {
                if let Some(state) = track.state_at(t0) {
                    if state.velocity[0].hypot(state.velocity[1]) >= 2.0 {
                        self.lateral
                            .push(distance_to_centerlines(state.position, &centerlines));
                    }
                }
            }
        }
    }

    fn add_turn(&mut self, scenario: &Scenario, track: &Track, t0: usize) {
        let last = t0 + scenario.future_capacity(t0);
        let (Some(start), Some(end)) = (track.state_at(t0), track.state_at(last)) else {
            return;
        };
        // Headings from motion: the displacement over the last and first seconds.
        let before = track.state_at(t0.saturating_sub(10)).map(|s| s.position);
        let after = track.state_at(last.saturating_sub(10)).map(|s| s.position);
        let (Some(before), Some(after)) = (before, after) else {
            return;
        };
        let moved = |a: [f64; 2], b: [f64; 2]| (b[0] - a[0]).hypot(b[1] - a[1]) > 1.0;
        self.focal_with_future += 1;
        if !moved(before, start.position) || !moved(after, end.position) {
            return;
        }
        let heading = |a: [f64; 2], b: [f64; 2]| (b[1] - a[1]).atan2(b[0] - a[0]);
        let change = crate::geometry::wrap_angle(
            heading(after, end.position) - heading(before, start.position),
        );
        if change.abs().to_degrees() > TURN_DEGREES {
            self.turning += 1;
        }
    }

    pub fn finish(self) -> Behaviour {
        Behaviour {
            scenes: self.scenes,
            by_type: self
                .by_type
                .into_iter()
                .map(|(kind, samples)| (kind, samples.summarise()))
                .collect(),
            focal: self.focal.summarise(),
            focal_vehicles: self.focal_vehicles.summarise(),
            focal_turning_share: self.turning as f64 / self.focal_with_future.max(1) as f64,
            focal_with_future: self.focal_with_future,
            vehicle_lateral_offset: Summary::of(self.lateral),
            slowing_vehicles: self.slowing,
            slowing_vehicles_stopping_share: self.slowing_stopped as f64
                / self.slowing.max(1) as f64,
            slowing_vehicles_speed_ratio: Summary::of(self.slowing_speed_ratio),
            constant_velocity_deviation: self
                .deviation
                .into_iter()
                .enumerate()
                .map(|(band, deviations)| DeviationBand {
                    from_speed: DEVIATION_SPEED_BANDS[band],
                    to_speed: DEVIATION_SPEED_BANDS.get(band + 1).copied(),
                    deviation: Summary::of(deviations),
                })
                .collect(),
            constant_velocity_horizon_s: self.horizon_steps as f64 * DT,
        }
    }
}

/// A track's speed at `t0` and how far (m) it ends `horizon` steps later from where
/// its t0 velocity would have taken it (None: not observed at both).
fn constant_velocity_deviation(track: &Track, t0: usize, horizon: usize) -> Option<(f64, f64)> {
    if horizon == 0 {
        return None;
    }
    let start = track.state_at(t0)?;
    let end = track.state_at(t0 + horizon)?;
    let seconds = horizon as f64 * DT;
    let expected = [
        start.position[0] + start.velocity[0] * seconds,
        start.position[1] + start.velocity[1] * seconds,
    ];
    Some((
        start.velocity[0].hypot(start.velocity[1]),
        crate::geometry::distance(end.position, expected),
    ))
}

/// Distance from `p` to the nearest of `lines` (polylines).
fn distance_to_centerlines(p: [f64; 2], lines: &[Vec<[f64; 2]>]) -> f64 {
    let mut best = f64::INFINITY;
    for line in lines {
        for pair in line.windows(2) {
            let relative = |q: [f64; 2]| [q[0] - p[0], q[1] - p[1]];
            let c = crate::geometry::closest_point_to_origin(relative(pair[0]), relative(pair[1]));
            best = best.min(c[0].hypot(c[1]));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::{constant_velocity_deviation, slowing_then_stops, DT};
    use crate::scenario::{ObjectCategory, ObjectType, Track, TrackState};

    /// A straight track along x at `speed(t)` (m/s) for steps 0..110.
    fn track(speed: impl Fn(usize) -> f64) -> Track {
        let mut x = 0.0;
        let states = (0..110)
            .map(|t| {
                x += speed(t) * DT;
                TrackState {
                    timestep: t,
                    observed: t <= 49,
                    position: [x, 0.0],
                    heading: 0.0,
                    velocity: [speed(t), 0.0],
                }
            })
            .collect();
        Track {
            track_id: "1".into(),
            object_type: ObjectType::Vehicle,
            category: ObjectCategory::Focal,
            states,
        }
    }

    /// 3 m/s² from 10 m/s at step 39 (standstill 3.3 s later, 2.3 s after t0 = 49),
    /// down to `floor`.
    fn braking(floor: f64) -> impl Fn(usize) -> f64 {
        move |t| (10.0 - 3.0 * (t.saturating_sub(39) as f64 * DT)).max(floor)
    }

    #[test]
    fn a_slowing_vehicle_that_stops_and_one_that_goes_on() {
        let (stops, ratio) = slowing_then_stops(&track(braking(0.0)), 49).unwrap();
        assert!(stops && ratio < 0.05, "stops: {stops}, speed ratio {ratio}");
        let (stops, ratio) = slowing_then_stops(&track(braking(5.0)), 49).unwrap();
        // 7 m/s at t0 (smoothed), 5 m/s from 1.7 s on.
        assert!(
            !stops && (ratio - 5.0 / 7.0).abs() < 0.02,
            "stops: {stops}, speed ratio {ratio}"
        );
        assert_eq!(
            slowing_then_stops(&track(|_| 10.0), 49),
            None,
            "steady: not slowing"
        );
        let mut short = track(braking(0.0));
        short.states.truncate(70);
        assert_eq!(
            slowing_then_stops(&short, 49),
            None,
            "not observed 3 s after t0"
        );
    }

    #[test]
    fn constant_velocity_deviation_is_where_the_t0_velocity_would_have_ended() {
        // 10 m/s steady: ends where constant velocity does.
        let (speed, deviation) = constant_velocity_deviation(&track(|_| 10.0), 49, 60).unwrap();
        assert!(
            (speed - 10.0).abs() < 1e-9 && deviation < 1e-6,
            "{speed} {deviation}"
        );
        // Braking from 10 m/s at 3 m/s² from step 39 to a halt: 7 m/s at t0, stopped
        // 2.3 s later; constant velocity would have gone 42 m, the track goes the
        // braking distance (≈ 7² / 6 plus a step's discretisation).
        let (speed, deviation) = constant_velocity_deviation(&track(braking(0.0)), 49, 60).unwrap();
        assert!((speed - 7.0).abs() < 0.05, "{speed}");
        assert!((deviation - (42.0 - 8.2)).abs() < 0.6, "{deviation}");
        let mut short = track(|_| 10.0);
        short.states.truncate(100);
        assert_eq!(
            constant_velocity_deviation(&short, 49, 60),
            None,
            "not observed at the end"
        );
    }
}
