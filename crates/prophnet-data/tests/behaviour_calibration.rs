//! The synthetic drivers of the real-map world (its default, calibrated crosswalks)
//! against real road users: traffic simulated on the real maps of ../shared must move
//! like the real tracks
//! (`fixtures/behaviour/real-reference.json`: AV1's 2,888 focal agents for speed and
//! turning, the real AV2 scenes' vehicles for acceleration, yaw rate and lateral
//! offset). Fails when a synthetic median or 90th percentile drifts more than 25 %
//! from the real one. Needs the real maps (`PROPHNET_REAL_DATA`); SKIPPED without.

use prophnet_data::behaviour::{Behaviour, BehaviourMeter};
use prophnet_data::synth::{RoadNetwork, SynthConfig, World};
use prophnet_data::test_support::real_data::real_data_root;

/// The largest drift allowed from a real figure (relative).
const TOLERANCE: f64 = 0.25;
/// Scenes simulated: enough that a share of ~13 % is known to about ±1 point (at 400
/// the turning share moved by 4 points with the seeds).
const SCENES: u64 = 1500;

/// The synthetic counterpart of a reference figure, by its name.
fn synthetic_figure(name: &str, measured: &Behaviour) -> f64 {
    let vehicles = &measured.by_type["vehicle"];
    match name {
        "focal vehicles' speed at t0, median (m/s)" => measured.focal_vehicles.speed_t0.median,
        "focal vehicles' speed at t0, p90 (m/s)" => measured.focal_vehicles.speed_t0.p90,
        "share of focal agents turning > 30 degrees" => measured.focal_turning_share,
        "vehicles' |longitudinal acceleration|, median (m/s2)" => {
            vehicles.abs_longitudinal_acceleration.median
        }
        "vehicles' |longitudinal acceleration|, p90 (m/s2)" => {
            vehicles.abs_longitudinal_acceleration.p90
        }
        "vehicles' |yaw rate|, median (deg/s)" => vehicles.abs_yaw_rate.median,
        "moving vehicles' distance to the nearest centerline at t0, median (m)" => {
            measured.vehicle_lateral_offset.median
        }
        other => panic!("the reference names a figure this test does not know: {other}"),
    }
}

#[test]
fn traffic_on_real_maps_moves_like_real_road_users() {
    let root = match real_data_root() {
        Ok(Some(root)) => root,
        Ok(None) => {
            eprintln!("SKIPPED traffic_on_real_maps_moves_like_real_road_users: PROPHNET_REAL_DATA is not set (the real maps are not committed; .ci/run sets it)");
            return;
        }
        Err(message) => panic!("{message}"),
    };
    let world = World {
        networks: RoadNetwork::discover(&root).expect("the real maps load"),
        procedural_share: 0.0,
    };
    assert!(world.networks.len() >= 11, "{} maps", world.networks.len());
    let config = SynthConfig::default();
    let mut meter = BehaviourMeter::default();
    for seed in 0..SCENES {
        let scene = world.scene(seed, &config).expect("a scene");
        meter.add(&scene.scenario, Some(&scene.map));
    }
    let measured = meter.finish();
    // Read at run time from this clone, not compiled in: a test binary another clone
    // built into a shared target folder would carry that clone's reference.
    let reference_path = prophnet_data::test_support::workspace_root()
        .join("fixtures/behaviour/real-reference.json");
    let reference_text = std::fs::read_to_string(&reference_path)
        .unwrap_or_else(|e| panic!("{}: {e}", reference_path.display()));
    let reference: serde_json::Value =
        serde_json::from_str(&reference_text).expect("the reference parses");
    let mut drifted = Vec::new();
    for figure in reference["figures"].as_array().expect("figures") {
        let name = figure["name"].as_str().expect("a name");
        let real = figure["value"].as_f64().expect("a value");
        let synthetic = synthetic_figure(name, &measured);
        let drift = (synthetic - real) / real;
        eprintln!(
            "{name}: real {real:.3}, synthetic {synthetic:.3} ({:+.0} %)",
            100.0 * drift
        );
        if drift.abs() > TOLERANCE {
            drifted.push(format!("{name}: real {real:.3}, synthetic {synthetic:.3}"));
        }
    }
    assert!(
        drifted.is_empty(),
        "synthetic drivers drift more than {:.0} % from real ones:\n{}",
        100.0 * TOLERANCE,
        drifted.join("\n")
    );
}
