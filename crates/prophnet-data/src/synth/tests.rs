//! The generator's tests.

use super::geometry::*;
use super::*;
use crate::scenario::{ObjectCategory, ObjectType};

/// A vehicle on `route` at arc length `s` and `speed` (m/s), keeping that speed, with
/// no plans of its own (the traffic tests' road user).
pub(super) fn vehicle_on(route: Route, s: f64, speed: f64) -> Vehicle {
    Vehicle {
        route,
        lane_change: None,
        s,
        speed,
        desired_speed: speed,
        speed_change: None,
        object_type: ObjectType::Vehicle,
        crossings: Vec::new(),
        stop_line: None,
        stop_wait: 15,
        stopped_at: None,
        signal_lines: Vec::new(),
        intersection_speed: 1.0,
        intersections: Vec::new(),
        positions: Vec::new(),
        path_headings: Vec::new(),
        lateral_offset: 0.0,
        conflicts: Vec::new(),
    }
}

/// A vehicle at 10 m/s on a straight 300 m route along +x.
fn straight_vehicle(y: f64) -> Vehicle {
    vehicle_on(Route::new(line([0.0, y], [300.0, y], 2.0)), 0.0, 10.0)
}

#[test]
fn vehicles_yield_to_pedestrians_on_crosswalks_and_stop_at_stop_lines() {
    // A crosswalk whose near edge is at 80 m (its axis at 82 m, across the road):
    // with a pedestrian in the vehicle's path the whole time, the vehicle stops before
    // it and stays; free, it drives on. A pedestrian 8 m to the side, on the far part
    // of the crosswalk, stops it only where drivers yield to anyone on the crosswalk.
    let in_path = [82.0, 0.5];
    let far_side = [82.0, 8.0];
    for (pedestrians, yield_radius, stops) in [
        (vec![in_path], None, true),
        (vec![in_path], Some(3.5), true),
        (vec![], Some(3.5), false),
        (vec![far_side], None, true),
        (vec![far_side], Some(3.5), false),
    ] {
        let mut vehicle = straight_vehicle(0.0);
        vehicle.crossings = vec![CrosswalkAhead {
            crossing: 0,
            at: 80.0,
            meets: [82.0, 0.0],
        }];
        simulate(
            std::slice::from_mut(&mut vehicle),
            &vec![vec![pedestrians.clone()]; STEPS],
            yield_radius,
        );
        let front = vehicle.s + VEHICLE_LENGTH / 2.0;
        let case = format!("pedestrians {pedestrians:?}, yield radius {yield_radius:?}");
        if stops {
            // IDM's approach creeps: slow at the end, never past the edge.
            assert!(front < 80.0 && front > 70.0, "{case}: stopped at {front}");
            assert!(
                vehicle.speed < 1.5,
                "{case}: still at {} m/s",
                vehicle.speed
            );
        } else {
            assert!(vehicle.s > 100.0, "{case}: only {} m", vehicle.s);
        }
    }
    // A stop line at 35 m: the vehicle halts before it, waits, then goes on.
    let mut vehicle = straight_vehicle(0.0);
    vehicle.stop_line = Some(35.0);
    simulate(
        std::slice::from_mut(&mut vehicle),
        &vec![vec![]; STEPS],
        None,
    );
    let stopped_at = vehicle.stopped_at.expect("the vehicle stopped at the line");
    let halt = vehicle.positions[stopped_at][0] + VEHICLE_LENGTH / 2.0;
    assert!(
        halt < 35.0 && halt > 28.0,
        "halted with its front at {halt}"
    );
    assert!(vehicle.stop_line.is_none(), "the stop is done");
    assert!(
        vehicle.s > 35.0 && vehicle.speed > 1.0,
        "drove on: {} m",
        vehicle.s
    );
}

#[test]
fn a_lane_change_ends_on_the_neighbour_route_with_consistent_motion() {
    let mut vehicle = straight_vehicle(0.0);
    let neighbour = Route::new(line([0.0, LANE_WIDTH], [300.0, LANE_WIDTH], 2.0));
    vehicle.lane_change = Some((neighbour, 10, 30));
    simulate(
        std::slice::from_mut(&mut vehicle),
        &vec![vec![]; STEPS],
        None,
    );
    let last = *vehicle.positions.last().unwrap();
    assert!(
        (last[1] - LANE_WIDTH).abs() < 1e-9,
        "ends at y = {}",
        last[1]
    );
    let motion = kinematics(&vehicle.positions, &vehicle.path_headings);
    // Mid-change the vehicle moves (and faces) left of the road's direction, at
    // its speed; before and after, straight along it.
    let (velocity, heading) = motion[25];
    assert!(
        heading > 0.02 && velocity[1] > 0.2,
        "{heading} {velocity:?}"
    );
    let speed = velocity[0].hypot(velocity[1]);
    assert!((speed - 10.0).abs() < 0.2, "speed {speed}");
    for step in [5, 60] {
        assert!(
            motion[step].1.abs() < 1e-6,
            "step {step}: {}",
            motion[step].1
        );
    }
}

#[test]
fn generated_scenes_have_the_features_of_the_real_world() {
    let config = SynthConfig::default();
    let mut focal_types = std::collections::BTreeSet::new();
    let mut lane_types = std::collections::BTreeSet::new();
    let mut marks = std::collections::BTreeSet::new();
    let (mut gaps, mut parked_at_t0, mut chained, mut merges) = (0, 0, 0, 0);
    let (mut velocity_error, mut heading_error, mut moving) = (0f64, 0f64, 0usize);
    for seed in 0..300 {
        let scene = generate_scene(seed, &config);
        let focal = scene.scenario.focal_track().unwrap();
        focal_types.insert(format!("{:?}", focal.object_type));
        assert_eq!(
            focal.states.len(),
            STEPS,
            "seed {seed}: the focal track is whole"
        );
        for lane in scene.map.lane_segments.values() {
            lane_types.insert(lane.lane_type.clone());
            marks.insert(lane.left_lane_mark_type.clone());
            marks.insert(lane.right_lane_mark_type.clone());
        }
        chained += usize::from(scene.map.pedestrian_crossings.len() >= 6);
        // A lane drop: a lane outside intersections that two lanes lead into.
        merges += usize::from(
            scene
                .map
                .lane_segments
                .values()
                .any(|l| !l.is_intersection && l.predecessors.len() == 2),
        );
        for track in &scene.scenario.tracks {
            gaps += usize::from(
                track
                    .states
                    .windows(2)
                    .any(|w| w[1].timestep != w[0].timestep + 1),
            );
            let at_t0 = track.state_at(OBSERVED_STEPS - 1);
            parked_at_t0 += usize::from(
                track.category != ObjectCategory::Focal
                    && at_t0.is_some_and(|s| s.velocity == [0.0, 0.0])
                    && track.states.len() > OBSERVED_STEPS,
            );
        }
        // Reported velocity and heading agree with the positions.
        for w in focal.states.windows(3) {
            let v = [
                (w[2].position[0] - w[0].position[0]) / (2.0 * DT),
                (w[2].position[1] - w[0].position[1]) / (2.0 * DT),
            ];
            let speed = v[0].hypot(v[1]);
            if speed > 2.0 && focal.object_type != ObjectType::Pedestrian {
                let r = w[1].velocity;
                velocity_error += (r[0] - v[0]).hypot(r[1] - v[1]);
                heading_error += crate::geometry::wrap_angle(w[1].heading - v[1].atan2(v[0])).abs();
                moving += 1;
            }
        }
    }
    for kind in ["Vehicle", "Pedestrian", "Cyclist", "Motorcyclist"] {
        assert!(
            focal_types.contains(kind),
            "no {kind} focal in {focal_types:?}"
        );
    }
    for kind in ["VEHICLE", "BIKE", "BUS"] {
        assert!(
            lane_types.contains(kind),
            "no {kind} lane in {lane_types:?}"
        );
    }
    // Every mark type of the real maps.
    for mark in [
        "NONE",
        "DASHED_WHITE",
        "SOLID_WHITE",
        "DOUBLE_SOLID_YELLOW",
        "DASH_SOLID_YELLOW",
        "DASHED_YELLOW",
        "SOLID_DASH_YELLOW",
    ] {
        assert!(marks.contains(mark), "no {mark} in {marks:?}");
    }
    assert!(gaps > 50, "{gaps} tracks with gaps");
    assert!(parked_at_t0 > 150, "{parked_at_t0} parked objects at t0");
    assert!(chained > 20, "{chained} chained intersections");
    assert!(merges > 5, "{merges} scenes with a lane drop");
    let (velocity_error, heading_error) = (
        velocity_error / moving as f64,
        heading_error / moving as f64,
    );
    assert!(velocity_error < 0.3, "velocity off by {velocity_error} m/s");
    assert!(heading_error < 0.06, "heading off by {heading_error} rad");
}

#[test]
fn the_leader_is_the_nearest_vehicle_ahead() {
    // Me at the origin facing +x; ahead at 20 m (listed first) and at 17 m: the
    // 17 m one leads (the old search compared 17 with the first one's reduced
    // gap, 15.5, and kept the farther car). Behind and beside are ignored.
    let snapshot = [
        ([0.0, 0.0], 0.0, 10.0),
        ([20.0, 0.0], 0.0, 5.0),
        ([17.0, 0.5], 0.0, 3.0),
        ([-5.0, 0.0], 0.0, 9.0),
        ([8.0, 3.0], 0.0, 1.0),
    ];
    let (gap, speed) = leader(&snapshot, 0, [0.0, 0.0], 0.0).unwrap();
    assert_eq!(speed, 3.0);
    assert!((gap - (17.0 - super::VEHICLE_LENGTH)).abs() < 1e-12);
    assert!(leader(&snapshot[..1], 0, [0.0, 0.0], 0.0).is_none());
}

#[test]
fn a_pedestrian_waiting_at_the_kerb_stands_then_crosses() {
    // 4 m of kerb, then a 10 m crosswalk, at 1 m/s: at the kerb after 40 steps,
    // standing for 30, then across.
    let route = Route::new(vec![[0.0, 0.0], [4.0, 0.0], [14.0, 0.0]]);
    let walker = actors::walk(&route, 1.0, 0.0, STEPS + 40, Some((4.0, 30)));
    assert!(walker.speeds[20] > 0.9, "walking up to the kerb");
    for step in 45..65 {
        assert_eq!(walker.speeds[step], 0.0, "waiting at step {step}");
        assert!((walker.positions[step][0] - 4.0).abs() < 0.15);
    }
    assert!(walker.speeds[80] > 0.9, "crossing after the wait");
    assert!(
        walker.positions[100][0] > 6.0,
        "at {:?}",
        walker.positions[100]
    );
    // Starting past the kerb: no wait.
    let walker = actors::walk(&route, 1.0, 5.0, STEPS + 40, Some((4.0, 30)));
    assert!(walker.speeds.iter().take(60).all(|&v| v > 0.9));
}

#[test]
fn crosswalk_traffic_picks_the_real_map_crosswalk_rules() {
    let calibrated = TrafficRules::real_roads();
    assert_eq!(
        calibrated.with_crosswalks(CrosswalkTraffic::Calibrated),
        calibrated
    );
    assert!(calibrated.crosswalk_yield_radius.is_some() && calibrated.kerb_wait_share > 0.0);
    let any = calibrated.with_crosswalks(CrosswalkTraffic::AnyPedestrian);
    assert_eq!(any.crosswalk_yield_radius, None);
    assert_eq!(any.kerb_wait_share, 0.0);
    // The procedural world's rules are the any-pedestrian ones.
    let procedural = TrafficRules::default();
    assert_eq!(
        (
            procedural.crosswalk_yield_radius,
            procedural.kerb_wait_share
        ),
        (None, 0.0)
    );
}

#[test]
fn drivers_ease_through_intersections_and_speed_up_behind_them() {
    // An intersection from 25 to 40 m: a driver keeping half its speed there slows to
    // about 5 m/s as it enters and is above 8 m/s again 40 m past its end; a driver
    // that does not ease keeps 10 m/s (10 m to the side: neither follows the other).
    let mut eased = straight_vehicle(0.0);
    eased.intersection_speed = 0.5;
    eased.intersections = vec![(25.0, 40.0)];
    let mut vehicles = vec![eased, straight_vehicle(10.0)];
    simulate(&mut vehicles, &vec![vec![]; STEPS], None);
    let speed_at = |v: &Vehicle, x: f64| {
        let t = v
            .positions
            .iter()
            .position(|p| p[0] >= x)
            .expect("gets there");
        (v.positions[t + 1][0] - v.positions[t][0]) / DT
    };
    let (eased, free) = (&vehicles[0], &vehicles[1]);
    assert!(
        speed_at(eased, 27.0) < 6.0,
        "{:.2} m/s entering",
        speed_at(eased, 27.0)
    );
    assert!(
        speed_at(eased, 38.0) < 5.5,
        "{:.2} m/s inside",
        speed_at(eased, 38.0)
    );
    assert!(speed_at(eased, 12.0) > 6.0, "braked too early");
    assert!(
        speed_at(eased, 80.0) > 8.0,
        "{:.2} m/s behind it",
        speed_at(eased, 80.0)
    );
    assert!((speed_at(free, 33.0) - 10.0).abs() < 0.3);
}
