//! The featurizer's selection rules on hand-made scenes: neighbours within the
//! radius and observed at t0, nearest first, cut at B_max; polylines within R_map,
//! nearest first, cut at L_max; and the reader's refusal of duplicate timesteps and
//! maps with missing keys.

use std::collections::BTreeMap;
use std::path::Path;

use prophnet_data::av2_parquet::write_scenario_parquet;
use prophnet_data::map::{LaneSegment, MapPoint};
use prophnet_data::{
    featurize_scenario, load_scenario_parquet, ArgoverseMap, FeatureConfig, ObjectCategory,
    ObjectType, Scenario, TargetSelection, Track, TrackState,
};

fn track(id: &str, category: ObjectCategory, at: [f64; 2], steps: std::ops::Range<usize>) -> Track {
    Track {
        track_id: id.into(),
        object_type: ObjectType::Vehicle,
        category,
        states: steps
            .map(|t| TrackState {
                timestep: t,
                observed: t < 50,
                position: [at[0] + 0.5 * t as f64, at[1]],
                heading: 0.0,
                velocity: [5.0, 0.0],
            })
            .collect(),
    }
}

/// A focal track at the origin (at t0) and neighbours at the given t0 distances
/// ahead; `late` starts after t0.
fn scene(distances: &[f64]) -> Scenario {
    let origin = [-24.5, 0.0]; // x at t0 = 49 is −24.5 + 24.5 = 0
    let mut tracks = vec![track("focal", ObjectCategory::Focal, origin, 0..110)];
    for (i, d) in distances.iter().enumerate() {
        tracks.push(track(
            &format!("n{i}"),
            ObjectCategory::Unscored,
            [origin[0], *d],
            0..110,
        ));
    }
    // Observed before t0 only, and after t0 only: never neighbours.
    tracks.push(track(
        "gone",
        ObjectCategory::Unscored,
        [origin[0], 1.0],
        0..40,
    ));
    tracks.push(track(
        "late",
        ObjectCategory::Unscored,
        [origin[0], 1.5],
        60..110,
    ));
    Scenario {
        scenario_id: "hand-made".into(),
        city: None,
        focal_track_id: "focal".into(),
        map_id: None,
        slice_id: None,
        start_timestamp: None,
        end_timestamp: None,
        num_timestamps: Some(110),
        tracks,
        warnings: Vec::new(),
    }
}

fn point(x: f64, y: f64) -> MapPoint {
    MapPoint { x, y, z: 0.0 }
}

/// Straight lanes along x at the given lateral offsets (boundaries omitted).
fn lanes(offsets: &[f64]) -> ArgoverseMap {
    let mut lane_segments = BTreeMap::new();
    for (i, y) in offsets.iter().enumerate() {
        lane_segments.insert(
            i.to_string(),
            LaneSegment {
                id: i as i64,
                centerline: vec![point(-20.0, *y), point(20.0, *y)],
                left_lane_boundary: vec![],
                right_lane_boundary: vec![],
                lane_type: "VEHICLE".into(),
                left_lane_mark_type: "NONE".into(),
                right_lane_mark_type: "NONE".into(),
                is_intersection: false,
                predecessors: vec![],
                successors: vec![],
                left_neighbor_id: None,
                right_neighbor_id: None,
            },
        );
    }
    ArgoverseMap {
        lane_segments,
        ..ArgoverseMap::default()
    }
}

/// Lateral offset (agent frame y) of each neighbour at t0, in sample order.
fn neighbor_offsets(sample: &prophnet_data::AgentSample, t: usize) -> Vec<f32> {
    (0..sample.num_neighbors())
        .map(|i| sample.neighbors[(i * t + t - 1) * 6 + 1])
        .collect()
}

#[test]
fn neighbours_nearest_first_within_the_radius_and_observed_at_t0() {
    let scenario = scene(&[30.0, -3.0, 60.0, 10.0, -49.0, 7.0]);
    let map = lanes(&[0.0]);
    let config = FeatureConfig {
        max_neighbors: 3,
        ..FeatureConfig::default()
    };
    let s = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config)
        .unwrap()
        .remove(0);
    // Within 50 m: 30, −3, 10, −49, 7 (60 is cut); nearest three: −3, 7, 10.
    assert_eq!(neighbor_offsets(&s, 50), vec![-3.0, 7.0, 10.0]);
    // Without the cut every one within the radius, "gone" and "late" never.
    let config = FeatureConfig::default();
    let s = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config)
        .unwrap()
        .remove(0);
    assert_eq!(neighbor_offsets(&s, 50), vec![-3.0, 7.0, 10.0, 30.0, -49.0]);
    // The nearest neighbour's history: steps 0..=49, all observed.
    assert!(s.neighbor_mask[..50].iter().all(|m| *m == 1));
}

#[test]
fn polylines_nearest_first_within_the_map_radius() {
    let scenario = scene(&[]);
    let map = lanes(&[12.0, -2.0, 80.0, 5.0, -45.0]);
    let config = FeatureConfig {
        max_polylines: 3,
        ..FeatureConfig::default()
    };
    let s = featurize_scenario(&scenario, &map, &TargetSelection::Focal, &config)
        .unwrap()
        .remove(0);
    // |c| (the closest point to the origin) of a polyline's segments, minimum.
    let min_c = |sample: &prophnet_data::AgentSample, l: usize| {
        (0..10)
            .map(|j| sample.polylines[(l * 10 + j) * 9 + 2])
            .fold(f32::INFINITY, f32::min)
    };
    let found: Vec<f32> = (0..s.num_polylines()).map(|l| min_c(&s, l)).collect();
    assert_eq!(found.len(), 3);
    for (got, want) in found.iter().zip([2.0, 5.0, 12.0]) {
        assert!((got - want).abs() < 1e-3, "{found:?}");
    }
    let s = featurize_scenario(
        &scenario,
        &map,
        &TargetSelection::Focal,
        &FeatureConfig::default(),
    )
    .unwrap()
    .remove(0);
    let found: Vec<f32> = (0..s.num_polylines()).map(|l| min_c(&s, l)).collect();
    assert_eq!(
        found.len(),
        4,
        "the lane 80 m away is outside R_map: {found:?}"
    );
}

#[test]
fn duplicate_timesteps_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut scenario = scene(&[3.0]);
    let copy = scenario.tracks[1].states[7];
    scenario.tracks[1].states.push(copy);
    let path = dir.path().join("scenario_dup.parquet");
    write_scenario_parquet(&scenario, &path).unwrap();
    let err = load_scenario_parquet(&path).unwrap_err().to_string();
    assert!(
        err.contains("scenario_dup.parquet")
            && err.contains("track n0")
            && err.contains("timestep 7"),
        "{err}"
    );
}

#[test]
fn maps_with_missing_keys_are_errors() {
    let map = lanes(&[0.0]);
    let mut value = serde_json::to_value(&map).unwrap();
    value["lane_segments"]["0"]
        .as_object_mut()
        .unwrap()
        .remove("lane_type");
    let err = ArgoverseMap::from_json_str(&value.to_string(), Path::new("log_map_archive_x.json"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("log_map_archive_x.json") && err.contains("lane_type"),
        "{err}"
    );
    let err = ArgoverseMap::from_json_str("{}", Path::new("log_map_archive_y.json"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("lane_segments"), "{err}");
}

/// Property: a rigid motion of the whole scene (tracks and map) leaves every sample
/// unchanged, since samples live in the target's frame (seeded loop over motions).
#[test]
fn rigid_motions_of_the_scene_leave_samples_unchanged() {
    use prophnet_data::synth::{generate_scene, SynthConfig};
    let scene = generate_scene(17, &SynthConfig::default());
    let config = FeatureConfig::default();
    let reference = featurize_scenario(
        &scene.scenario,
        &scene.map,
        &TargetSelection::FocalAndScored,
        &config,
    )
    .unwrap();
    let width = config.segment_features();
    for (angle, shift) in [
        (0.7f64, [1234.5, -987.25]),
        (-2.9, [-5.0e4, 3.0e3]),
        (3.1, [0.0, 0.0]),
    ] {
        let (sin, cos) = angle.sin_cos();
        let rotate = |p: [f64; 2]| [cos * p[0] - sin * p[1], sin * p[0] + cos * p[1]];
        let moved_point = |p: [f64; 2]| {
            let r = rotate(p);
            [r[0] + shift[0], r[1] + shift[1]]
        };
        let mut scenario = scene.scenario.clone();
        for track in &mut scenario.tracks {
            for state in &mut track.states {
                state.position = moved_point(state.position);
                state.velocity = rotate(state.velocity);
                state.heading += angle;
            }
        }
        let mut map = scene.map.clone();
        let move_points = |points: &mut Vec<MapPoint>| {
            for p in points.iter_mut() {
                let [x, y] = moved_point([p.x, p.y]);
                p.x = x;
                p.y = y;
            }
        };
        for lane in map.lane_segments.values_mut() {
            move_points(&mut lane.centerline);
            move_points(&mut lane.left_lane_boundary);
            move_points(&mut lane.right_lane_boundary);
        }
        for crossing in map.pedestrian_crossings.values_mut() {
            move_points(&mut crossing.edge1);
            move_points(&mut crossing.edge2);
        }
        let moved =
            featurize_scenario(&scenario, &map, &TargetSelection::FocalAndScored, &config).unwrap();
        assert_eq!(moved.len(), reference.len());
        for (a, b) in moved.iter().zip(&reference) {
            let close = |x: &[f32], y: &[f32], what: &str| {
                assert_eq!(x.len(), y.len(), "{what}");
                for (i, (u, v)) in x.iter().zip(y).enumerate() {
                    assert!(
                        (u - v).abs() < 2e-3,
                        "angle {angle}: {what}[{i}] {u} vs {v}"
                    );
                }
            };
            close(&a.history, &b.history, "history");
            close(&a.neighbors, &b.neighbors, "neighbors");
            close(&a.future, &b.future, "future");
            close(&a.polyline_points, &b.polyline_points, "polyline points");
            assert_eq!(a.neighbor_types, b.neighbor_types);
            assert_eq!(a.polyline_kinds, b.polyline_kinds);
            assert_eq!(
                (&a.history_mask, &a.neighbor_mask),
                (&b.history_mask, &b.neighbor_mask)
            );
            for (i, (u, v)) in a.polylines.iter().zip(&b.polylines).enumerate() {
                // α (index 6 of a segment) is an angle: compare it modulo 2π.
                let diff = if i % width == 6 {
                    let d = (u - v).rem_euclid(std::f32::consts::TAU);
                    d.min(std::f32::consts::TAU - d)
                } else {
                    (u - v).abs()
                };
                assert!(diff < 2e-3, "angle {angle}: polylines[{i}] {u} vs {v}");
            }
        }
    }
}
