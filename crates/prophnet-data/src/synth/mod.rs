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

//!
//! The generator is two steps: a map ([`roads`]: the procedural road network as a
//! lane graph) and the traffic on it ([`populate`]: pedestrians and crosswalk
//! occupancy, vehicles placed on routes and simulated ([`traffic`]), the tracks a
//! tracker would report with their noise ([`actors`]), the scenario around them).
//! [`write`] puts scenes on disk in the AV2 (or AV1) format.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::Normal;

use crate::map::ArgoverseMap;
use crate::scenario::{Scenario, Track};

mod actors;
mod geometry;
mod real_roads;
mod roads;
mod traffic;
mod write;

use actors::*;
pub use real_roads::{city_from_map_name, generate_on_network, RoadNetwork};
use roads::*;
pub use traffic::SPEED_CHANGE_SHARE;
use traffic::*;
pub use write::{write_av1_split, write_scene, write_split, write_world, World};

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
    /// Scenes on real maps: the map is cropped to the lanes, crosswalks and drivable
    /// areas within this many metres (per axis) of the focal and scored tracks.
    pub map_crop_radius: f64,
    /// Scenes on real maps: how drivers and pedestrians meet at crosswalks (the
    /// procedural world keeps its own rule: anyone on a crosswalk stops traffic).
    pub real_map_crosswalks: CrosswalkTraffic,
    /// Scenes on real maps: the share (0–1) of the scenes that are not all-way stops
    /// whose intersections are run by two-phase traffic signals (AV2 maps carry none;
    /// the rest give way to whoever arrives first). Drivers stop for red when they
    /// still can, and wait until green.
    pub real_map_signals: f64,
    /// Scenes on real maps: the least share (0–1] of their desired speed drivers keep
    /// through intersections — each draws one between this and 1, eases to it before
    /// the intersection and speeds up behind it. 1: no easing (as before 2026-12-23).
    pub real_map_intersection_speed: f64,
    /// Scenes on real maps: a focal or scored road user whose route is too short for
    /// its drawn speed keeps that speed for the next tries instead of drawing again
    /// (placement otherwise prefers slow ones: on lanes too short for fast ones).
    pub real_map_keep_drawn_speed: bool,
    /// Scenes on real maps: the share (0–1) of vehicles whose desired speed changes
    /// once for no cause on the map, 3–8 s in (half brake to 0–50 %, half speed up to
    /// 120–160 %). [`SPEED_CHANGE_SHARE`] (as before 2026-12-23) unless set; the
    /// procedural world keeps that.
    pub real_map_speed_change_share: f64,
}

/// How traffic on real maps meets crosswalks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CrosswalkTraffic {
    /// Calibrated against real tracks (docs/data.md): 60 % of the pedestrians headed
    /// for a crosswalk first stand 2–12 s at the kerb, and drivers yield only to a
    /// pedestrian within 3.5 m of where their path crosses.
    #[default]
    Calibrated,
    /// Pedestrians cross without waiting and drivers stop for anyone on the crosswalk:
    /// the world the shipped AV2 model was fine-tuned on (its slowing drivers keep
    /// slowing, and fewer focal agents turn, than real ones: docs/data.md).
    AnyPedestrian,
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
            map_crop_radius: 60.0,
            real_map_crosswalks: CrosswalkTraffic::default(),
            real_map_signals: 0.0,
            real_map_intersection_speed: 1.0,
            real_map_keep_drawn_speed: false,
            real_map_speed_change_share: SPEED_CHANGE_SHARE,
        }
    }
}

/// One generated scene.
pub struct SynthScene {
    pub scenario: Scenario,
    pub map: ArgoverseMap,
}

/// Generates the scene of a given seed: a procedural map and the traffic on it.
pub fn generate_scene(seed: u64, config: &SynthConfig) -> SynthScene {
    let mut rng = StdRng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED);
    let map = SynthMap::procedural(&mut rng);
    let (focal_id, tracks) = populate(&map, config, &mut rng);
    scene(map.to_av2(), None, focal_id, tracks, &mut rng)
}

/// Which kind of road user the focal track is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FocalKind {
    Vehicle,
    Motorcyclist,
    Cyclist,
    Pedestrian,
}

impl FocalKind {
    /// Draws the focal agent's kind from the config's shares.
    fn draw(config: &SynthConfig, rng: &mut StdRng) -> Self {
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
    }
}

/// The sensor noise of reported headings and velocities.
#[derive(Clone, Copy)]
struct SensorNoise {
    heading: Normal<f64>,
    velocity: Normal<f64>,
}

/// Traffic on `map`: who is focal, pedestrians (first: vehicles yield to those on
/// crosswalks), vehicles placed and simulated, then every track as a tracker
/// reports it. Returns the focal track's id and the tracks.
fn populate(map: &SynthMap, config: &SynthConfig, rng: &mut StdRng) -> (String, Vec<Track>) {
    let noise = SensorNoise {
        heading: Normal::new(0.0, config.heading_noise.max(1e-9)).expect("valid noise"),
        velocity: Normal::new(0.0, config.velocity_noise.max(1e-9)).expect("valid noise"),
    };
    let focal_kind = FocalKind::draw(config, rng);
    let walkers = place_pedestrians(map, config, focal_kind, rng);
    let on_crosswalks = crosswalk_users(map, &walkers);
    let mut vehicles = place_vehicles(map, config, focal_kind, rng);
    simulate(
        &mut vehicles,
        &on_crosswalks,
        map.rules.crosswalk_yield_radius,
    );
    let mut track_ids = TrackIds(rng.random_range(10_000..200_000));
    let focal_id = track_ids.next();
    let mut tracks = Vec::new();
    vehicle_tracks(
        &vehicles,
        config,
        focal_kind,
        &focal_id,
        &mut track_ids,
        noise,
        rng,
        &mut tracks,
    );
    pedestrian_tracks(
        &walkers,
        config,
        focal_kind,
        &focal_id,
        &mut track_ids,
        noise,
        rng,
        &mut tracks,
    );
    parked_tracks(map, config, &mut track_ids, noise, rng, &mut tracks);
    (focal_id, tracks)
}

/// The scenario record around the tracks (id, city — a random one unless given —,
/// timestamps) with its map.
fn scene(
    map: ArgoverseMap,
    city: Option<String>,
    focal_id: String,
    tracks: Vec<Track>,
    rng: &mut StdRng,
) -> SynthScene {
    let scenario_id = uuid_like(rng);
    let start_timestamp =
        315_970_000_000_000_000.0 + (rng.random_range(0..1_000_000_000u64) as f64) * 1e3;
    let scenario = Scenario {
        scenario_id,
        city: Some(city.unwrap_or_else(|| {
            [
                "austin",
                "miami",
                "pittsburgh",
                "dearborn",
                "washington-dc",
                "palo-alto",
            ][rng.random_range(0..6)]
            .to_string()
        })),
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
    SynthScene { scenario, map }
}

#[cfg(test)]
mod tests;
