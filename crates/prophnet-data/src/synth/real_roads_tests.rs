//! Tests of traffic on the real maps in ../shared (skipped, saying so, without them).

use super::super::tests::vehicle_on;
use super::super::traffic::{
    find_conflicts, random_route, signal_lines, simulate, Route, SignalPlan,
};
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

/// Offers `try_pair` pairs of intersection lanes of the real maps, each with a route
/// through it (45 m of predecessors before, 30 m of successors after) and the arc
/// length where the route enters it, until 12 were taken (`try_pair` returned true);
/// returns how many were.
fn take_intersection_pairs(
    networks: &[RoadNetwork],
    mut try_pair: impl FnMut(&RoadNetwork, (i64, i64), (Route, f64), (Route, f64)) -> bool,
) -> usize {
    let mut taken = 0;
    for network in networks {
        let map = &network.graph;
        let inside: Vec<i64> = map
            .lanes
            .values()
            .filter(|l| l.is_intersection)
            .map(|l| l.id)
            .collect();
        for (k, &a) in inside.iter().enumerate() {
            for &b in &inside[k + 1..] {
                let (Some(route_a), Some(route_b)) = (
                    route_through(map, a, 45.0, 30.0),
                    route_through(map, b, 45.0, 30.0),
                ) else {
                    continue;
                };
                if try_pair(network, (a, b), route_a, route_b) {
                    taken += 1;
                    if taken >= 12 {
                        return taken;
                    }
                }
            }
        }
    }
    taken
}

#[test]
fn vehicles_whose_paths_cross_in_a_real_intersection_take_turns() {
    let Some(networks) =
        real_networks("vehicles_whose_paths_cross_in_a_real_intersection_take_turns")
    else {
        return;
    };
    let pairs_tried = take_intersection_pairs(
        &networks,
        |network, (a, b), (route_a, start_a), (route_b, start_b)| {
            let map = &network.graph;
            let mut vehicles = vec![vehicle_on(route_a, 0.0, 8.0), vehicle_on(route_b, 0.0, 8.0)];
            find_conflicts(map, &mut vehicles);
            let Some(conflict) = vehicles[0].conflicts.first().copied() else {
                return false;
            };
            // A real crossing (not a merge at the lanes' ends), met 4 s from now by both.
            let crossing_angle = {
                let (_, ha) = vehicles[0].route.pose(conflict.at);
                let (_, hb) = vehicles[1].route.pose(conflict.other_at);
                crate::geometry::wrap_angle(ha - hb).abs()
            };
            if crossing_angle < 0.5 || conflict.at < start_a || conflict.other_at < start_b {
                return false;
            }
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
            true
        },
    );
    assert!(
        pairs_tried > 0,
        "no crossing intersection lanes found on the real maps"
    );
}

/// Arc length driven by a vehicle that started at `start` on its route (no lane
/// change, no offset), per step.
fn driven(start: f64, positions: &[[f64; 2]]) -> Vec<f64> {
    let mut s = start;
    let mut out = vec![s];
    for pair in positions.windows(2) {
        s += crate::geometry::distance(pair[0], pair[1]);
        out.push(s);
    }
    out
}

#[test]
fn drivers_stop_for_red_at_a_real_intersection_and_go_on_green() {
    let Some(networks) =
        real_networks("drivers_stop_for_red_at_a_real_intersection_and_go_on_green")
    else {
        return;
    };
    let pairs_tried = take_intersection_pairs(
        &networks,
        |network, (a, b), (route_a, entry_a), (route_b, entry_b)| {
            let map = &network.graph;
            // Approaches that cross at close to a right angle.
            let heading_a = route_a.pose(entry_a).1;
            let heading_b = route_b.pose(entry_b).1;
            let angle = crate::geometry::wrap_angle(heading_a - heading_b).abs();
            if !(1.2..1.95).contains(&angle) {
                return false;
            }
            // A's approach is red for the first 5 s (the crossing one green for 3 s,
            // then 2 s of amber and all-red), then green.
            let plan = SignalPlan {
                cycle: 800,
                offset: 750,
                axis: heading_a,
            };
            let (start_a, start_b) = (entry_a - 40.0, entry_b - 20.0);
            let mut vehicles = vec![
                vehicle_on(route_a, start_a, 8.0),
                vehicle_on(route_b, start_b, 8.0),
            ];
            for vehicle in &mut vehicles {
                vehicle.signal_lines = signal_lines(map, &plan, &vehicle.route, vehicle.s);
            }
            if vehicles.iter().any(|v| v.signal_lines.len() != 1) {
                return false; // another intersection within reach
            }
            find_conflicts(map, &mut vehicles);
            let (line_a, line_b) = (
                vehicles[0].signal_lines[0].at,
                vehicles[1].signal_lines[0].at,
            );
            simulate(&mut vehicles, &vec![vec![]; STEPS], None);
            let front = |s: f64| s + super::super::VEHICLE_LENGTH / 2.0;
            let path_a = driven(start_a, &vehicles[0].positions);
            let path_b = driven(start_b, &vehicles[1].positions);
            let source = network.source.display();
            let furthest_on_red = path_a[..50].iter().copied().fold(f64::MIN, f64::max);
            assert!(
                front(furthest_on_red) < line_a + 0.5,
                "{source}: lanes {a} and {b}: ran the red light (front {:.1} m past the line)",
                front(furthest_on_red) - line_a
            );
            assert!(
                front(path_a[STEPS - 1]) > line_a + 10.0,
                "{source}: lanes {a} and {b}: did not go on green ({:.1} m before the line at the end)",
                line_a - front(path_a[STEPS - 1])
            );
            // B has green and is through before the change: it does not brake.
            let b_through = path_b.iter().position(|&s| front(s) > line_b);
            assert!(
                b_through.is_some_and(|step| step < 30),
                "{source}: lanes {a} and {b}: the crossing driver on green reached its line at step {b_through:?}"
            );
            true
        },
    );
    assert!(
        pairs_tried > 0,
        "no crossing approaches found on the real maps"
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

/// The vehicles placed in `scenes` scenes per real network (seeds `seed * step + map`),
/// each map's rules changed by `rules` first.
fn placed_on_real_maps(
    networks: &[RoadNetwork],
    scenes: u64,
    step: u64,
    rules: impl Fn(&mut TrafficRules),
) -> Vec<Vec<super::super::traffic::Vehicle>> {
    let mut placed = Vec::new();
    for (n, network) in networks.iter().enumerate() {
        for seed in 0..scenes {
            let mut rng = StdRng::seed_from_u64(seed * step + n as u64);
            let lane =
                &network.graph.lanes[&network.starts[rng.random_range(0..network.starts.len())]];
            let mut map = network.around(lane.points[0], &mut rng);
            rules(&mut map.rules);
            placed.push(super::super::traffic::place_vehicles(
                &map,
                &SynthConfig::default(),
                super::super::FocalKind::Vehicle,
                &mut rng,
            ));
        }
    }
    placed
}

#[test]
fn kept_speeds_place_faster_road_users_on_real_maps() {
    let Some(networks) = real_networks("kept_speeds_place_faster_road_users_on_real_maps") else {
        return;
    };
    // The focal vehicle's speed at placement, median over 200 scenes, drawing a new
    // speed at each try (as before) or keeping it.
    let median_focal_speed = |keep: bool| {
        let mut speeds: Vec<f64> =
            placed_on_real_maps(&networks, 50, 7, |rules| rules.keep_drawn_speed = keep)
                .iter()
                .filter_map(|vehicles| vehicles.first().map(|focal| focal.speed))
                .collect();
        speeds.sort_by(f64::total_cmp);
        speeds[speeds.len() / 2]
    };
    let (drawn, kept) = (median_focal_speed(false), median_focal_speed(true));
    assert!(
        kept > drawn + 0.5,
        "median focal speed at placement {kept:.2} m/s keeping it, {drawn:.2} drawing anew"
    );
}

#[test]
fn speed_changes_for_no_cause_follow_their_share_on_real_maps() {
    let Some(networks) =
        real_networks("speed_changes_for_no_cause_follow_their_share_on_real_maps")
    else {
        return;
    };
    // Of the vehicles placed in 20 scenes per map: how many change their desired speed.
    let changing = |share: f64| {
        let placed =
            placed_on_real_maps(&networks, 20, 11, |rules| rules.speed_change_share = share);
        let vehicles = placed.iter().flatten();
        let changing = vehicles
            .clone()
            .filter(|v| v.speed_change.is_some())
            .count();
        (changing, vehicles.count())
    };
    let (none, placed) = changing(0.0);
    assert!(placed > 100, "{placed} vehicles placed");
    assert_eq!(none, 0, "no change of speed at share 0");
    let (all, placed) = changing(1.0);
    assert_eq!(all, placed, "every vehicle changes at share 1");
    let (some, placed) = changing(super::super::SPEED_CHANGE_SHARE);
    let share = some as f64 / placed as f64;
    assert!(
        (0.25..0.45).contains(&share),
        "{some} of {placed} at the default 0.35"
    );
}
