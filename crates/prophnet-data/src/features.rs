//! Agent-centric featurization (SPEC "Agent-centric samples"): one sample per target
//! agent, everything in the target's frame at t0.

use serde::{Deserialize, Serialize};

use crate::config::{FeatureConfig, AGENT_FEATURES};
use crate::error::{DataError, Result};
use crate::geometry::{
    polyline_distance_to_origin, resample_polyline, segment_features, AgentFrame,
};
use crate::map::{lane_type_index, mark_type_index, ArgoverseMap, MapPoint};
use crate::scenario::{ObjectCategory, ObjectType, Scenario, Track};

/// Version of the featurization code: part of every cache key, so that samples
/// cached by older code are never read. Bump it whenever featurization changes.
pub const FEATURIZER_VERSION: u32 = 2;

/// Polyline kinds (embedding indices).
pub const KIND_CENTERLINE: u8 = 0;
pub const KIND_LEFT_BOUNDARY: u8 = 1;
pub const KIND_RIGHT_BOUNDARY: u8 = 2;
pub const KIND_CROSSWALK: u8 = 3;

/// Which agents of a scenario become samples.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TargetSelection {
    /// The focal track only (single-agent benchmark, predict).
    Focal,
    /// The focal track and every scored track observed at t0 (training, multi-agent).
    FocalAndScored,
    /// One given track.
    Track(String),
}

impl TargetSelection {
    /// Training selection from the config switch.
    pub fn for_training(config: &FeatureConfig) -> Self {
        if config.include_scored_targets {
            TargetSelection::FocalAndScored
        } else {
            TargetSelection::Focal
        }
    }
}

/// Identity of a sample and the transform from its frame back to the map frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleMeta {
    pub scenario_id: String,
    pub track_id: String,
    pub object_type: ObjectType,
    pub category: ObjectCategory,
    /// Target position at t0 (map frame): the frame's origin.
    pub origin: [f64; 2],
    /// Target heading at t0 (map frame): the frame's x+ axis.
    pub heading: f64,
}

impl SampleMeta {
    pub fn frame(&self) -> AgentFrame {
        AgentFrame::new(self.origin, self.heading)
    }
}

/// One featurized target. Only real neighbours and polylines are stored (nearest
/// first); padding happens at batching time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSample {
    pub meta: SampleMeta,
    /// T × 6 (x, y, vx, vy, sin θ, cos θ); zeros where the mask is 0.
    pub history: Vec<f32>,
    /// T, 1 where the step is observed.
    pub history_mask: Vec<u8>,
    /// n × T × 6, nearest neighbour first.
    pub neighbors: Vec<f32>,
    /// n × T.
    pub neighbor_mask: Vec<u8>,
    /// n object-type indices.
    pub neighbor_types: Vec<u8>,
    /// l × P × F segment features, nearest polyline first.
    pub polylines: Vec<f32>,
    /// l polyline kinds (centerline, left, right, crosswalk).
    pub polyline_kinds: Vec<u8>,
    /// l lane-type indices.
    pub polyline_lane_types: Vec<u8>,
    /// l mark-type indices.
    pub polyline_marks: Vec<u8>,
    /// l intersection flags.
    pub polyline_intersections: Vec<u8>,
    /// l × (P + 1) × 2 resampled points (agent frame), kept for plots and debugging.
    pub polyline_points: Vec<f32>,
    /// H × 2 future positions (zeros where the mask is 0).
    pub future: Vec<f32>,
    /// H, 1 where the future step is known.
    pub future_mask: Vec<u8>,
}

impl AgentSample {
    pub fn num_neighbors(&self) -> usize {
        self.neighbor_types.len()
    }
    pub fn num_polylines(&self) -> usize {
        self.polyline_kinds.len()
    }
    /// Checks that the arrays agree with each other (T from the history mask, n
    /// neighbours, l polylines, H from the future mask); batching checks them against
    /// the feature config on top.
    pub fn check_consistent(&self) -> std::result::Result<(), String> {
        let t = self.history_mask.len();
        let n = self.num_neighbors();
        let l = self.num_polylines();
        let checks = [
            (self.history.len() == t * AGENT_FEATURES, "history"),
            (self.neighbors.len() == n * t * AGENT_FEATURES, "neighbors"),
            (self.neighbor_mask.len() == n * t, "neighbor_mask"),
            (
                self.polyline_lane_types.len() == l
                    && self.polyline_marks.len() == l
                    && self.polyline_intersections.len() == l,
                "polyline attributes",
            ),
            (
                if l == 0 {
                    self.polylines.is_empty() && self.polyline_points.is_empty()
                } else {
                    self.polylines.len().is_multiple_of(l)
                        && self.polyline_points.len().is_multiple_of(l)
                },
                "polylines",
            ),
            (self.future.len() == self.future_mask.len() * 2, "future"),
        ];
        match checks.iter().find(|(ok, _)| !ok) {
            Some((_, what)) => Err(format!(
                "sample {}/{}: `{what}` has the wrong length",
                self.meta.scenario_id, self.meta.track_id
            )),
            None => Ok(()),
        }
    }
    /// Whether the sample carries any ground-truth future.
    pub fn has_future(&self) -> bool {
        self.future_mask.iter().any(|m| *m != 0)
    }
    /// Mirrors the sample across its x axis (y → −y; training augmentation): every
    /// state's y, vy and sin θ, the future's y, and each segment's y components and
    /// angle change sign, and left and right boundaries swap. The agent frame stays
    /// the agent frame (the target still faces +x). A mirrored AV2 scene drives on the
    /// left, so the augmentation is meant for map-free data (AV1 here).
    pub fn mirror(&mut self) {
        for state in self
            .history
            .chunks_mut(AGENT_FEATURES)
            .chain(self.neighbors.chunks_mut(AGENT_FEATURES))
        {
            state[1] = -state[1];
            state[3] = -state[3];
            state[4] = -state[4];
        }
        for point in self
            .future
            .chunks_mut(2)
            .chain(self.polyline_points.chunks_mut(2))
        {
            point[1] = -point[1];
        }
        let width = if self.polyline_kinds.is_empty() {
            0
        } else {
            self.polylines.len() / self.polyline_kinds.len() / self.segments_per_polyline()
        };
        if width >= 7 {
            for segment in self.polylines.chunks_mut(width) {
                // (a−b)/‖a−b‖ y, c/‖c‖ y, α, and sin α when present.
                segment[1] = -segment[1];
                segment[4] = -segment[4];
                segment[6] = -segment[6];
                if width >= 8 {
                    segment[7] = -segment[7];
                }
            }
        }
        for kind in &mut self.polyline_kinds {
            *kind = match *kind {
                KIND_LEFT_BOUNDARY => KIND_RIGHT_BOUNDARY,
                KIND_RIGHT_BOUNDARY => KIND_LEFT_BOUNDARY,
                other => other,
            };
        }
    }
    /// Rotates everything in the sample by `angle` radians about the target's t0
    /// position (training augmentation: the frame's x axis off the estimated heading by
    /// −`angle`, as a noisy heading estimate puts it): positions, velocities and the
    /// future turn, headings and segment angles gain `angle`, distances stay. The
    /// target no longer faces exactly +x; its t0 state says where it faces.
    pub fn rotate(&mut self, angle: f32) {
        let (sin, cos) = angle.sin_cos();
        let turn = |x: f32, y: f32| (cos * x - sin * y, sin * x + cos * y);
        for state in self
            .history
            .chunks_mut(AGENT_FEATURES)
            .chain(self.neighbors.chunks_mut(AGENT_FEATURES))
        {
            (state[0], state[1]) = turn(state[0], state[1]);
            (state[2], state[3]) = turn(state[2], state[3]);
            // (sin θ, cos θ) → (sin(θ + angle), cos(θ + angle)); zeros (padding) stay.
            let (s, c) = (state[4], state[5]);
            state[4] = s * cos + c * sin;
            state[5] = c * cos - s * sin;
        }
        for point in self
            .future
            .chunks_mut(2)
            .chain(self.polyline_points.chunks_mut(2))
        {
            (point[0], point[1]) = turn(point[0], point[1]);
        }
        let width = if self.polyline_kinds.is_empty() {
            0
        } else {
            self.polylines.len() / self.polyline_kinds.len() / self.segments_per_polyline()
        };
        if width >= 7 {
            use std::f32::consts::PI;
            for segment in self.polylines.chunks_mut(width) {
                // (a−b)/‖a−b‖ and c/‖c‖ turn; α gains the angle (kept in (−π, π]).
                (segment[0], segment[1]) = turn(segment[0], segment[1]);
                (segment[3], segment[4]) = turn(segment[3], segment[4]);
                let mut alpha = segment[6] + angle;
                while alpha > PI {
                    alpha -= 2.0 * PI;
                }
                while alpha <= -PI {
                    alpha += 2.0 * PI;
                }
                segment[6] = alpha;
                if width >= 9 {
                    let (s, c) = (segment[7], segment[8]);
                    segment[7] = s * cos + c * sin;
                    segment[8] = c * cos - s * sin;
                }
            }
        }
    }
    /// Segments per polyline P (from the stored points: P + 1 per polyline).
    fn segments_per_polyline(&self) -> usize {
        let l = self.polyline_kinds.len().max(1);
        (self.polyline_points.len() / l / 2)
            .saturating_sub(1)
            .max(1)
    }
    /// Keeps the neighbours and polylines whose index `keep_*` says true (training
    /// augmentation drops elements at random).
    pub fn retain_elements(&mut self, keep_neighbor: &[bool], keep_polyline: &[bool]) {
        let t = self.history_mask.len();
        let n = self.num_neighbors();
        let mut neighbors = Vec::with_capacity(self.neighbors.len());
        let mut neighbor_mask = Vec::with_capacity(self.neighbor_mask.len());
        let mut neighbor_types = Vec::with_capacity(n);
        for i in 0..n {
            if keep_neighbor.get(i).copied().unwrap_or(true) {
                neighbors.extend_from_slice(
                    &self.neighbors[i * t * AGENT_FEATURES..(i + 1) * t * AGENT_FEATURES],
                );
                neighbor_mask.extend_from_slice(&self.neighbor_mask[i * t..(i + 1) * t]);
                neighbor_types.push(self.neighbor_types[i]);
            }
        }
        self.neighbors = neighbors;
        self.neighbor_mask = neighbor_mask;
        self.neighbor_types = neighbor_types;
        let l = self.num_polylines();
        if l == 0 {
            return;
        }
        let seg_width = self.polylines.len() / l;
        let point_width = self.polyline_points.len() / l;
        let mut polylines = Vec::with_capacity(self.polylines.len());
        let mut points = Vec::with_capacity(self.polyline_points.len());
        let (mut kinds, mut lanes, mut marks, mut inters) = (vec![], vec![], vec![], vec![]);
        for i in 0..l {
            if keep_polyline.get(i).copied().unwrap_or(true) {
                polylines.extend_from_slice(&self.polylines[i * seg_width..(i + 1) * seg_width]);
                points.extend_from_slice(
                    &self.polyline_points[i * point_width..(i + 1) * point_width],
                );
                kinds.push(self.polyline_kinds[i]);
                lanes.push(self.polyline_lane_types[i]);
                marks.push(self.polyline_marks[i]);
                inters.push(self.polyline_intersections[i]);
            }
        }
        self.polylines = polylines;
        self.polyline_points = points;
        self.polyline_kinds = kinds;
        self.polyline_lane_types = lanes;
        self.polyline_marks = marks;
        self.polyline_intersections = inters;
    }
}

/// A map polyline before selection: its points (map frame) and attributes.
struct RawPolyline<'a> {
    points: &'a [MapPoint],
    kind: u8,
    lane_type: u8,
    mark: u8,
    intersection: u8,
}

fn map_polylines(map: &ArgoverseMap) -> Vec<RawPolyline<'_>> {
    let mut out =
        Vec::with_capacity(map.lane_segments.len() * 3 + map.pedestrian_crossings.len() * 2);
    for lane in map.lane_segments.values() {
        let lane_type = lane_type_index(&lane.lane_type) as u8;
        let intersection = u8::from(lane.is_intersection);
        out.push(RawPolyline {
            points: &lane.centerline,
            kind: KIND_CENTERLINE,
            lane_type,
            mark: mark_type_index("NONE") as u8,
            intersection,
        });
        for (points, kind, mark) in [
            (
                &lane.left_lane_boundary,
                KIND_LEFT_BOUNDARY,
                &lane.left_lane_mark_type,
            ),
            (
                &lane.right_lane_boundary,
                KIND_RIGHT_BOUNDARY,
                &lane.right_lane_mark_type,
            ),
        ] {
            if !points.is_empty() {
                out.push(RawPolyline {
                    points,
                    kind,
                    lane_type,
                    mark: mark_type_index(mark) as u8,
                    intersection,
                });
            }
        }
    }
    for crossing in map.pedestrian_crossings.values() {
        for edge in [&crossing.edge1, &crossing.edge2] {
            if !edge.is_empty() {
                out.push(RawPolyline {
                    points: edge,
                    kind: KIND_CROSSWALK,
                    lane_type: lane_type_index("NONE") as u8,
                    mark: mark_type_index("NONE") as u8,
                    intersection: 0,
                });
            }
        }
    }
    out
}

/// Writes a track's states over `steps` into `values` (len × 6) and `mask` (len).
fn agent_states(
    track: &Track,
    frame: &AgentFrame,
    steps: std::ops::Range<usize>,
    values: &mut Vec<f32>,
    mask: &mut Vec<u8>,
) {
    for step in steps {
        match track.state_at(step) {
            Some(state) => {
                let p = frame.to_local(state.position);
                let v = frame.rotate_to_local(state.velocity);
                let theta = state.heading - frame.heading;
                values.extend_from_slice(&[
                    p[0] as f32,
                    p[1] as f32,
                    v[0] as f32,
                    v[1] as f32,
                    theta.sin() as f32,
                    theta.cos() as f32,
                ]);
                mask.push(1);
            }
            None => {
                values.extend_from_slice(&[0.0; AGENT_FEATURES]);
                mask.push(0);
            }
        }
    }
}

/// The current step t0 of a scenario (its last observed timestep: 49 in AV2), checked
/// against the config: the data must hold T history steps up to t0 and span H steps
/// after it (the test split spans them without holding them).
pub fn current_step(scenario: &Scenario, config: &FeatureConfig) -> Result<usize> {
    let id = &scenario.scenario_id;
    let t0 = scenario.current_step().ok_or_else(|| {
        DataError::Other(format!(
            "scenario {id}: no row is observed, so it has no current step"
        ))
    })?;
    let t = config.history_steps;
    if t0 + 1 < t {
        return Err(DataError::Other(format!(
            "scenario {id}: the model needs T = {t} history steps but the data has {} (timesteps 0..={t0}, t0 = {t0})",
            t0 + 1
        )));
    }
    let capacity = scenario.future_capacity(t0);
    if capacity < config.future_steps {
        return Err(DataError::Other(format!(
            "scenario {id}: the model predicts H = {} steps but the data spans {capacity} steps after t0 = {t0}",
            config.future_steps
        )));
    }
    Ok(t0)
}

/// Featurizes one target track of a scenario: the history is the last T steps up to
/// the scenario's t0, the future the H steps after it.
pub fn featurize_target(
    scenario: &Scenario,
    map: &ArgoverseMap,
    target: &Track,
    config: &FeatureConfig,
) -> Result<AgentSample> {
    let t0 = current_step(scenario, config)?;
    featurize_target_at(scenario, map, target, config, t0)
}

/// [`featurize_target`] at a t0 already checked by [`current_step`].
fn featurize_target_at(
    scenario: &Scenario,
    map: &ArgoverseMap,
    target: &Track,
    config: &FeatureConfig,
    t0: usize,
) -> Result<AgentSample> {
    let current = target.state_at(t0).ok_or_else(|| {
        DataError::Other(format!(
            "scenario {}: target track {} is not observed at t0 (timestep {t0})",
            scenario.scenario_id, target.track_id
        ))
    })?;
    let frame = AgentFrame::new(current.position, current.heading);
    let steps = config.history_steps;
    let history_steps = t0 + 1 - steps..t0 + 1;

    let mut history = Vec::with_capacity(steps * AGENT_FEATURES);
    let mut history_mask = Vec::with_capacity(steps);
    agent_states(
        target,
        &frame,
        history_steps.clone(),
        &mut history,
        &mut history_mask,
    );

    // Neighbours: observed at t0, within R_agent, nearest first.
    let mut candidates: Vec<(f64, &Track)> = scenario
        .tracks
        .iter()
        .filter(|t| t.track_id != target.track_id)
        .filter_map(|t| {
            let state = t.state_at(t0)?;
            let local = frame.to_local(state.position);
            let distance = (local[0] * local[0] + local[1] * local[1]).sqrt();
            (distance <= config.agent_radius).then_some((distance, t))
        })
        .collect();
    candidates.sort_by(|a, b| {
        a.0.total_cmp(&b.0)
            .then_with(|| a.1.track_id.cmp(&b.1.track_id))
    });
    candidates.truncate(config.max_neighbors);
    let mut neighbors = Vec::with_capacity(candidates.len() * steps * AGENT_FEATURES);
    let mut neighbor_mask = Vec::with_capacity(candidates.len() * steps);
    let mut neighbor_types = Vec::with_capacity(candidates.len());
    for (_, track) in &candidates {
        agent_states(
            track,
            &frame,
            history_steps.clone(),
            &mut neighbors,
            &mut neighbor_mask,
        );
        neighbor_types.push(track.object_type.index() as u8);
    }

    // Road graph: polylines within R_map, nearest first, resampled to P segments.
    let mut selected: Vec<(f64, Vec<[f64; 2]>, &RawPolyline<'_>)> = Vec::new();
    let raw = map_polylines(map);
    for polyline in &raw {
        let local: Vec<[f64; 2]> = polyline
            .points
            .iter()
            .map(|p| frame.to_local(p.xy()))
            .collect();
        let distance = polyline_distance_to_origin(&local);
        if distance <= config.map_radius {
            selected.push((distance, local, polyline));
        }
    }
    selected.sort_by(|a, b| a.0.total_cmp(&b.0));
    selected.truncate(config.max_polylines);
    let segments = config.segments_per_polyline;
    let width = config.segment_features();
    let mut polylines = Vec::with_capacity(selected.len() * segments * width);
    let mut polyline_points = Vec::with_capacity(selected.len() * (segments + 1) * 2);
    let (mut kinds, mut lanes, mut marks, mut inters) = (vec![], vec![], vec![], vec![]);
    for (_, local, polyline) in &selected {
        let resampled = resample_polyline(local, segments);
        for pair in resampled.windows(2) {
            segment_features(pair[0], pair[1], config.segment_sincos, &mut polylines);
        }
        for p in &resampled {
            polyline_points.push(p[0] as f32);
            polyline_points.push(p[1] as f32);
        }
        kinds.push(polyline.kind);
        lanes.push(polyline.lane_type);
        marks.push(polyline.mark);
        inters.push(polyline.intersection);
    }

    // Future (absent on the test split: all masked).
    let mut future_states = Vec::with_capacity(config.future_steps * AGENT_FEATURES);
    let mut future_mask = Vec::with_capacity(config.future_steps);
    agent_states(
        target,
        &frame,
        t0 + 1..t0 + 1 + config.future_steps,
        &mut future_states,
        &mut future_mask,
    );
    let future: Vec<f32> = future_states
        .chunks(AGENT_FEATURES)
        .flat_map(|s| [s[0], s[1]])
        .collect();

    Ok(AgentSample {
        meta: SampleMeta {
            scenario_id: scenario.scenario_id.clone(),
            track_id: target.track_id.clone(),
            object_type: target.object_type,
            category: target.category,
            origin: current.position,
            heading: current.heading,
        },
        history,
        history_mask,
        neighbors,
        neighbor_mask,
        neighbor_types,
        polylines,
        polyline_kinds: kinds,
        polyline_lane_types: lanes,
        polyline_marks: marks,
        polyline_intersections: inters,
        polyline_points,
        future,
        future_mask,
    })
}

/// Featurizes the selected targets of a scenario. The focal track must exist and be
/// observed at t0; scored tracks not observed at t0 are skipped.
pub fn featurize_scenario(
    scenario: &Scenario,
    map: &ArgoverseMap,
    selection: &TargetSelection,
    config: &FeatureConfig,
) -> Result<Vec<AgentSample>> {
    let t0 = current_step(scenario, config)?;
    let find = |id: &str| {
        scenario.track(id).ok_or_else(|| {
            DataError::Other(format!(
                "scenario {}: track {id} is not in the scenario",
                scenario.scenario_id
            ))
        })
    };
    match selection {
        TargetSelection::Track(id) => Ok(vec![featurize_target_at(
            scenario,
            map,
            find(id)?,
            config,
            t0,
        )?]),
        TargetSelection::Focal | TargetSelection::FocalAndScored => {
            let focal = find(&scenario.focal_track_id).map_err(|_| {
                DataError::Other(format!(
                    "scenario {}: focal track {} is absent",
                    scenario.scenario_id, scenario.focal_track_id
                ))
            })?;
            let mut samples = vec![featurize_target_at(scenario, map, focal, config, t0)?];
            if *selection == TargetSelection::FocalAndScored {
                for track in &scenario.tracks {
                    if track.category == ObjectCategory::Scored
                        && track.track_id != focal.track_id
                        && track.state_at(t0).is_some()
                    {
                        samples.push(featurize_target_at(scenario, map, track, config, t0)?);
                    }
                }
            }
            Ok(samples)
        }
    }
}
