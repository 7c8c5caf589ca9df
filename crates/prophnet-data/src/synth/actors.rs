//! Road users as a tracker reports them: the focal kind, pedestrians on sidewalks and
//! crosswalks, parked vehicles and static objects, and every track's states with
//! measurement noise (white plus a slowly drifting part), gaps and late starts.

use rand::rngs::StdRng;
use rand::Rng;
use rand_distr::{Distribution, Normal};

use super::geometry::*;
use super::roads::SynthMap;
use super::traffic::{kinematics, OnCrosswalks, Route, Vehicle, PARKED_SCORED_RADIUS};
use super::{FocalKind, SensorNoise, SynthConfig, DT, OBSERVED_STEPS, STEPS};
use crate::scenario::{ObjectCategory, ObjectType, Track, TrackState};

pub(super) fn uuid_like(rng: &mut StdRng) -> String {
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

/// Per-track measurement noise: white noise plus a slowly drifting AR(1) part.
pub(super) struct TrackNoise {
    pub(super) white: Normal<f64>,
    pub(super) drift_step: Normal<f64>,
    pub(super) drift: [f64; 2],
}

impl TrackNoise {
    pub(super) const CORRELATION: f64 = 0.98;
    pub(super) fn new(config: &SynthConfig, rng: &mut StdRng) -> Self {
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
    pub(super) fn next(&mut self, rng: &mut StdRng) -> [f64; 2] {
        for d in &mut self.drift {
            *d = Self::CORRELATION * *d + self.drift_step.sample(rng);
        }
        [
            self.drift[0] + self.white.sample(rng),
            self.drift[1] + self.white.sample(rng),
        ]
    }
}

/// How far before a crosswalk a pedestrian headed for it starts (m, along the kerb).
const KERB_APPROACH: f64 = 4.0;

/// A pedestrian's walk: positions per step (true) and its walking direction.
pub(super) struct Walker {
    pub(super) positions: Vec<[f64; 2]>,
    pub(super) headings: Vec<f64>,
    pub(super) speeds: Vec<f64>,
}

/// A pedestrian walking `route` at `speed` from arc length `start` until step
/// `stops_at` (or the route's end); with `kerb_wait` (arc length, steps) it stands that
/// many steps on reaching that point first.
pub(super) fn walk(
    route: &Route,
    speed: f64,
    start: f64,
    stops_at: usize,
    kerb_wait: Option<(f64, usize)>,
) -> Walker {
    let mut s = start;
    // Where to stand and for how many steps more (only a walker starting before it).
    let (kerb, mut wait_left) = match kerb_wait {
        Some((at, steps)) if start <= at => (at, steps),
        _ => (f64::INFINITY, 0),
    };
    let mut walker = Walker {
        positions: Vec::with_capacity(STEPS),
        headings: Vec::with_capacity(STEPS),
        speeds: Vec::with_capacity(STEPS),
    };
    for step in 0..STEPS {
        let (p, h) = route.pose(s);
        let waiting = s >= kerb && wait_left > 0;
        if waiting {
            wait_left -= 1;
        }
        let moving = !waiting && step < stops_at && s < route.length();
        if moving {
            s += speed * DT;
        }
        walker.positions.push(p);
        walker.headings.push(h);
        walker.speeds.push(if moving { speed } else { 0.0 });
    }
    walker
}

/// Track ids of a scene, counting up.
pub(super) struct TrackIds(pub(super) i32);

impl TrackIds {
    pub(super) fn next(&mut self) -> String {
        self.0 += 1;
        self.0.to_string()
    }
}

/// Pedestrians along sidewalks or across crosswalks; the focal one (if any) walks the
/// whole scene.
pub(super) fn place_pedestrians(
    map: &SynthMap,
    config: &SynthConfig,
    focal_kind: FocalKind,
    rng: &mut StdRng,
) -> Vec<Walker> {
    let pedestrian_count = config.pedestrians + usize::from(focal_kind == FocalKind::Pedestrian);
    let mut walkers = Vec::with_capacity(pedestrian_count);
    if map.crossings.is_empty() && map.sidewalks.is_empty() {
        return walkers; // nowhere to walk (a real map crop may have neither)
    }
    for k in 0..pedestrian_count {
        let focal = focal_kind == FocalKind::Pedestrian && k == 0;
        let crosses =
            !map.crossings.is_empty() && (map.sidewalks.is_empty() || rng.random_bool(0.45));
        let route = if crosses {
            let (a, b) = crossing_axis(&map.crossings[rng.random_range(0..map.crossings.len())]);
            // Walk up to the crosswalk along the kerb, then across.
            let (a, b) = if rng.random_bool(0.5) { (a, b) } else { (b, a) };
            let d = [b[0] - a[0], b[1] - a[1]];
            let len = d[0].hypot(d[1]).max(1e-9);
            let back = [
                a[0] - d[0] / len * KERB_APPROACH,
                a[1] - d[1] / len * KERB_APPROACH,
            ];
            Route::new(vec![back, a, b])
        } else {
            Route::new(map.sidewalks[rng.random_range(0..map.sidewalks.len())].clone())
        };
        let speed = rng.random_range(0.8..1.6);
        // Some wait at the kerb before crossing (they start on the approach); the focal
        // pedestrian walks.
        let kerb_wait = (!focal
            && crosses
            && map.rules.kerb_wait_share > 0.0
            && rng.random_bool(map.rules.kerb_wait_share))
        .then(|| (KERB_APPROACH, rng.random_range(20..120)));
        let start = if kerb_wait.is_some() {
            rng.random_range(0.0..KERB_APPROACH)
        } else {
            rng.random_range(0.0..route.length() * if focal { 0.3 } else { 0.5 })
        };
        let stops_at = if focal {
            rng.random_range(70..STEPS + 40)
        } else {
            rng.random_range(40..STEPS + 40)
        };
        walkers.push(walk(&route, speed, start, stops_at, kerb_wait));
    }
    walkers
}

/// Who is on each crosswalk at each step (positions of the pedestrians on it).
pub(super) fn crosswalk_users(map: &SynthMap, walkers: &[Walker]) -> Vec<OnCrosswalks> {
    (0..STEPS)
        .map(|step| {
            map.crossings
                .iter()
                .map(|c| {
                    let (a, b) = crossing_axis(c);
                    walkers
                        .iter()
                        .map(|w| w.positions[step])
                        .filter(|&p| distance_to_segment(p, a, b) < 1.3)
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// The vehicles' tracks: some background ones start late, end early or have a gap.
pub(super) fn vehicle_tracks(
    vehicles: &[Vehicle],
    config: &SynthConfig,
    focal_kind: FocalKind,
    focal_id: &str,
    track_ids: &mut TrackIds,
    sensor: SensorNoise,
    rng: &mut StdRng,
    tracks: &mut Vec<Track>,
) {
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
            focal_id.to_string()
        } else {
            track_ids.next()
        };
        let motion = kinematics(&v.positions, &v.path_headings);
        let mut noise = TrackNoise::new(config, rng);
        let mut states = Vec::with_capacity(last + 1 - first);
        let path = v.positions.iter().zip(&motion).enumerate();
        for (step, (p, &(velocity, heading))) in path.take(last + 1).skip(first) {
            let error = noise.next(rng);
            if gap.as_ref().is_some_and(|g| g.contains(&step)) {
                continue;
            }
            states.push(TrackState {
                timestep: step,
                observed: step < OBSERVED_STEPS,
                position: [p[0] + error[0], p[1] + error[1]],
                heading: crate::geometry::wrap_angle(heading + sensor.heading.sample(rng)),
                velocity: [
                    velocity[0] + sensor.velocity.sample(rng),
                    velocity[1] + sensor.velocity.sample(rng),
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
}

/// The pedestrians' tracks (the focal one, if any, first).
pub(super) fn pedestrian_tracks(
    walkers: &[Walker],
    config: &SynthConfig,
    focal_kind: FocalKind,
    focal_id: &str,
    track_ids: &mut TrackIds,
    sensor: SensorNoise,
    rng: &mut StdRng,
    tracks: &mut Vec<Track>,
) {
    for (k, walker) in walkers.iter().enumerate() {
        let focal = focal_kind == FocalKind::Pedestrian && k == 0;
        let mut noise = TrackNoise::new(config, rng);
        let states = (0..STEPS)
            .map(|step| {
                let error = noise.next(rng);
                let (p, h, v) = (
                    walker.positions[step],
                    walker.headings[step],
                    walker.speeds[step],
                );
                TrackState {
                    timestep: step,
                    observed: step < OBSERVED_STEPS,
                    position: [p[0] + error[0], p[1] + error[1]],
                    heading: crate::geometry::wrap_angle(h + sensor.heading.sample(rng) * 3.0),
                    velocity: [v * h.cos(), v * h.sin()],
                }
            })
            .collect();
        tracks.push(Track {
            track_id: if focal {
                focal_id.to_string()
            } else {
                track_ids.next()
            },
            object_type: ObjectType::Pedestrian,
            category: if focal {
                ObjectCategory::Focal
            } else {
                ObjectCategory::Unscored
            },
            states,
        });
    }
}

/// Parked vehicles at the kerb and static objects, present at t0: most over the
/// whole scene, some leaving the sensor's view after t0. Under real-road rules whole
/// parked vehicles near the focal agent are scored (`parked_scored_share`), as in AV2.
pub(super) fn parked_tracks(
    map: &SynthMap,
    config: &SynthConfig,
    track_ids: &mut TrackIds,
    sensor: SensorNoise,
    rng: &mut StdRng,
    tracks: &mut Vec<Track>,
) {
    if map.kerbs.is_empty() {
        return;
    }
    let focal_at_t0 = tracks
        .iter()
        .find(|t| t.category == ObjectCategory::Focal)
        .and_then(|t| t.states.iter().find(|s| s.timestep == OBSERVED_STEPS - 1))
        .map(|s| s.position);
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
        let mut noise = TrackNoise::new(config, rng);
        let states = (first..=last)
            .map(|step| {
                let error = noise.next(rng);
                TrackState {
                    timestep: step,
                    observed: step < OBSERVED_STEPS,
                    position: [p[0] + error[0], p[1] + error[1]],
                    heading: crate::geometry::wrap_angle(h + sensor.heading.sample(rng)),
                    velocity: [0.0, 0.0],
                }
            })
            .collect();
        let whole = first == 0 && last == STEPS - 1;
        let near_focal = focal_at_t0
            .is_some_and(|focal| crate::geometry::distance(focal, p) <= PARKED_SCORED_RADIUS);
        let scored = whole
            && object_type == ObjectType::Vehicle
            && near_focal
            && map.rules.parked_scored_share > 0.0
            && rng.random_bool(map.rules.parked_scored_share);
        tracks.push(Track {
            track_id: track_ids.next(),
            object_type,
            category: if scored {
                ObjectCategory::Scored
            } else if whole {
                ObjectCategory::Unscored
            } else {
                ObjectCategory::Fragment
            },
            states,
        });
    }
}
