//! Tests of traffic on the real maps in ../shared (skipped, saying so, without them).

use super::super::tests::vehicle_on;
use super::super::traffic::{find_conflicts, random_route, simulate, Route};
use super::super::OBSERVED_STEPS;
use super::*;
use crate::test_support::real_data::{real_av2_maps_or_skip, real_av2_scenes_or_skip};

/// The real sensor-log maps as networks (None: skipped).
fn real_networks(test: &str) -> Option<Vec<RoadNetwork>> {
    let maps = real_av2_maps_or_skip(test)?;
    Some(
        maps.iter()
            .map(|path| RoadNetwork::load(path).unwrap_or_else(|e| panic!("{e}")))
            .collect(),
    )
}

#[test]
fn cities_come_from_sensor_log_names_and_scenario_files() {
    let name = Path::new("log_map_archive_3bffdcff-c3a7____PIT_city_71109.json");
    assert_eq!(city_from_map_name(name), Some("pittsburgh"));
    assert_eq!(
        city_from_map_name(Path::new("log_map_archive_0a1e.json")),
        None
    );
    let Some(scenes) =
        real_av2_scenes_or_skip("cities_come_from_sensor_log_names_and_scenario_files")
    else {
        return;
    };
    let networks = RoadNetwork::discover(scenes[0].parent().unwrap()).unwrap();
    assert_eq!(networks.len(), scenes.len());
    for network in &networks {
        assert!(
            ["austin", "pittsburgh", "washington-dc"].contains(&network.city.as_str()),
            "{}: {}",
            network.source.display(),
            network.city
        );
    }
}

#[test]
fn routes_on_a_real_map_follow_successors_and_never_a_missing_lane() {
    let Some(networks) =
        real_networks("routes_on_a_real_map_follow_successors_and_never_a_missing_lane")
    else {
        return;
    };
    let mut rng = StdRng::seed_from_u64(7);
    let mut through_intersections = 0;
    for network in &networks {
        // The file's own references include lanes outside it; routes never use those.
        let referenced_outside = network
            .map
            .lane_segments
            .values()
            .flat_map(|l| &l.successors)
            .filter(|id| !network.map.lane_segments.contains_key(&id.to_string()))
            .count();
        assert!(
            referenced_outside > 0,
            "{}: expected dangling successors",
            network.source.display()
        );
        for _ in 0..200 {
            let start = network.starts[rng.random_range(0..network.starts.len())];
            let route = random_route(&network.graph, start, 150.0, &mut rng);
            for pair in route.lane_starts.windows(2) {
                let (from, to) = (pair[0].1, pair[1].1);
                let segment = &network.map.lane_segments[&from.to_string()];
                assert!(
                    segment.successors.contains(&to),
                    "{from} → {to} is not a successor"
                );
                assert!(
                    network.map.lane_segments.contains_key(&to.to_string()),
                    "{to} is missing"
                );
            }
            if route
                .lane_starts
                .iter()
                .any(|(_, id)| network.graph.lanes[id].is_intersection)
            {
                through_intersections += 1;
            }
            // The path is continuous: successors start where their predecessor ends.
            for pair in route.points.windows(2) {
                let step = crate::geometry::distance(pair[0], pair[1]);
                assert!(step < 8.0, "a {step:.1} m jump in a route");
            }
        }
    }
    assert!(
        through_intersections > 100,
        "{through_intersections} routes through intersections"
    );
}

/// A route along `lane` with at least `before` metres of predecessors ahead of it and
/// `after` metres of successors behind it (first ones); None where the graph ends.
fn route_through(map: &SynthMap, lane: i64, before: f64, after: f64) -> Option<(Route, f64)> {
    let mut lanes = vec![lane];
    let mut length = 0.0;
    while length < before {
        let first = &map.lanes[&lanes[0]];
        let previous = *first.predecessors.first()?;
        length += crate::geometry::polyline_length(&map.lanes[&previous].points);
        lanes.insert(0, previous);
    }
    let mut tail = 0.0;
    while tail < after {
        let last = &map.lanes[lanes.last()?];
        let next = *last.successors.first()?;
        tail += crate::geometry::polyline_length(&map.lanes[&next].points);
        lanes.push(next);
    }
    let mut points: Vec<[f64; 2]> = Vec::new();
    let mut lane_starts = Vec::new();
    for id in &lanes {
        let line = &map.lanes[id].points;
        lane_starts.push((crate::geometry::polyline_length(&points), *id));
        let skip = usize::from(!points.is_empty());
        points.extend_from_slice(&line[skip..]);
    }
    let mut route = Route::new(points);
    route.lane_starts = lane_starts;
    Some((route, length))
}

#[test]
fn vehicles_whose_paths_cross_in_a_real_intersection_take_turns() {
    let Some(networks) =
        real_networks("vehicles_whose_paths_cross_in_a_real_intersection_take_turns")
    else {
        return;
    };
    let mut pairs_tried = 0;
    for network in &networks {
        let map = &network.graph;
        let inside: Vec<i64> = map
            .lanes
            .values()
            .filter(|l| l.is_intersection)
            .map(|l| l.id)
            .collect();
        for (k, &a) in inside.iter().enumerate() {
            for &b in &inside[k + 1..] {
                let (Some((route_a, start_a)), Some((route_b, start_b))) = (
                    route_through(map, a, 45.0, 30.0),
                    route_through(map, b, 45.0, 30.0),
                ) else {
                    continue;
                };
                let mut vehicles =
                    vec![vehicle_on(route_a, 0.0, 8.0), vehicle_on(route_b, 0.0, 8.0)];
                find_conflicts(map, &mut vehicles);
                let Some(conflict) = vehicles[0].conflicts.first().copied() else {
                    continue;
                };
                // A real crossing (not a merge at the lanes' ends), met 4 s from now by both.
                let crossing_angle = {
                    let (_, ha) = vehicles[0].route.pose(conflict.at);
                    let (_, hb) = vehicles[1].route.pose(conflict.other_at);
                    crate::geometry::wrap_angle(ha - hb).abs()
                };
                if crossing_angle < 0.5 || conflict.at < start_a || conflict.other_at < start_b {
                    continue;
                }
                pairs_tried += 1;
                let closest = |yielding: bool| {
                    let mut fleet = vehicles.clone();
                    fleet[0].s = conflict.at - 32.0;
                    fleet[1].s = conflict.other_at - 32.0;
                    if !yielding {
                        fleet.iter_mut().for_each(|v| v.conflicts.clear());
                    }
                    simulate(&mut fleet, &vec![vec![]; STEPS], None);
                    // How close both come to the crossing point at the same time.
                    let point = fleet[0].route.position(conflict.at);
                    (0..STEPS)
                        .map(|t| {
                            let d0 = crate::geometry::distance(fleet[0].positions[t], point);
                            let d1 = crate::geometry::distance(fleet[1].positions[t], point);
                            d0.max(d1)
                        })
                        .fold(f64::INFINITY, f64::min)
                };
                let (apart, together) = (closest(true), closest(false));
                assert!(
                    together < 2.0,
                    "{}: lanes {a} and {b}: without yielding both should be at the crossing at once (both within {together:.1} m)",
                    network.source.display()
                );
                assert!(
                    apart > 4.5,
                    "{}: lanes {a} and {b}: yielding, both were within {apart:.1} m of the crossing at once",
                    network.source.display()
                );
                if pairs_tried >= 12 {
                    return;
                }
            }
        }
    }
    assert!(
        pairs_tried > 0,
        "no crossing intersection lanes found on the real maps"
    );
}

#[test]
fn scenes_on_real_maps_have_a_whole_focal_track_and_a_cropped_map() {
    let Some(networks) =
        real_networks("scenes_on_real_maps_have_a_whole_focal_track_and_a_cropped_map")
    else {
        return;
    };
    let config = SynthConfig::default();
    let folder = std::env::temp_dir().join(format!("prophnet-real-roads-{}", std::process::id()));
    for (n, network) in networks.iter().enumerate() {
        for seed in 0..15u64 {
            let scene = generate_on_network(network, seed * 31 + n as u64, &config).unwrap();
            let focal = scene.scenario.focal_track().expect("a focal track");
            assert_eq!(focal.states.len(), STEPS);
            assert_eq!(scene.scenario.city.as_deref(), Some(network.city.as_str()));
            let lanes = scene.map.lane_segments.len();
            assert!(
                lanes > 3 && lanes <= network.map.lane_segments.len(),
                "{lanes} lanes"
            );
            // Every focal position lies near a lane of the cropped map.
            let centerlines: Vec<Vec<[f64; 2]>> = scene
                .map
                .lane_segments
                .values()
                .map(|l| l.centerline.iter().map(|p| p.xy()).collect())
                .collect();
            for state in focal.states.iter().step_by(10) {
                let near = centerlines
                    .iter()
                    .flatten()
                    .any(|p| crate::geometry::distance(*p, state.position) < 30.0);
                assert!(near, "focal at {:?} off the cropped map", state.position);
            }
            if seed == 0 {
                // Written in the AV2 format and read back.
                let written = super::super::write_scene(&scene, &folder).unwrap();
                let (scenario, map) = crate::load_scene(&written).unwrap();
                assert_eq!(scenario.tracks.len(), scene.scenario.tracks.len());
                assert_eq!(map.lane_segments.len(), lanes);
            }
        }
    }
    std::fs::remove_dir_all(&folder).ok();
}

#[test]
fn lane_changes_on_real_maps_cross_only_dashed_marks() {
    let Some(networks) = real_networks("lane_changes_on_real_maps_cross_only_dashed_marks") else {
        return;
    };
    let mut changes = 0;
    for network in &networks {
        for seed in 0..150u64 {
            let mut rng = StdRng::seed_from_u64(seed);
            let lane =
                &network.graph.lanes[&network.starts[rng.random_range(0..network.starts.len())]];
            let map = network.around(lane.points[0], &mut rng);
            let vehicles = super::super::traffic::place_vehicles(
                &map,
                &SynthConfig::default(),
                super::super::FocalKind::Vehicle,
                &mut rng,
            );
            for vehicle in &vehicles {
                let Some((target, _, _)) = &vehicle.lane_change else {
                    continue;
                };
                changes += 1;
                let from = &map.lanes[&vehicle.route.lane_starts[0].1];
                let to = target.lane_starts[0].1;
                let mark = if from.left_neighbor == Some(to) {
                    from.left_mark
                } else {
                    assert_eq!(from.right_neighbor, Some(to), "a change to a non-neighbour");
                    from.right_mark
                };
                assert!(
                    mark.contains("DASH") || mark == "NONE",
                    "a lane change across {mark}"
                );
            }
        }
    }
    assert!(changes > 5, "only {changes} lane changes");
}

#[test]
fn parked_vehicles_near_the_focal_agent_are_scored_on_real_maps() {
    // AV2 scores parked cars too (17 of the 31 scored tracks of the shared real scenes
    // move less than 1 m); a world that scores only moving vehicles teaches a model
    // that every scored track drives off.
    let Some(networks) =
        real_networks("parked_vehicles_near_the_focal_agent_are_scored_on_real_maps")
    else {
        return;
    };
    let config = SynthConfig::default();
    let (mut scored, mut standing) = (0, 0);
    for (n, network) in networks.iter().enumerate() {
        for seed in 0..20u64 {
            let scene = generate_on_network(network, seed * 17 + n as u64, &config).unwrap();
            for track in &scene.scenario.tracks {
                if track.category != ObjectCategory::Scored {
                    continue;
                }
                assert_eq!(track.states.len(), STEPS, "a scored track is whole");
                scored += 1;
                let (t0, end) = (&track.states[OBSERVED_STEPS - 1], &track.states[STEPS - 1]);
                if crate::geometry::distance(t0.position, end.position) < 1.0 {
                    standing += 1;
                }
            }
        }
    }
    let share = standing as f64 / scored as f64;
    assert!(
        (0.1..0.6).contains(&share),
        "{standing} of {scored} scored tracks stand still"
    );
}
