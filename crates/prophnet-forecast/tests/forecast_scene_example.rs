//! The `forecast_scene` example run as a user would, on a synthetic scene this test
//! writes, and the library calls behind it.

use std::process::Command;

use prophnet_data::synth::{generate_scene, write_scene, SynthConfig};
use prophnet_forecast::Forecaster;

/// The example binary: `cargo test` builds the package's examples beside the test
/// binaries (`target/<profile>/examples/`).
fn example_binary() -> std::path::PathBuf {
    let test_binary = std::env::current_exe().unwrap();
    let profile_dir = test_binary.parent().and_then(|deps| deps.parent()).unwrap();
    let example = profile_dir
        .join("examples")
        .join(format!("forecast_scene{}", std::env::consts::EXE_SUFFIX));
    assert!(
        example.is_file(),
        "{} was not built: run the test through `cargo test`, which builds the examples",
        example.display()
    );
    example
}

#[test]
fn the_example_forecasts_a_synthetic_scene_and_prints_six_modes() {
    let dir = tempfile::tempdir().unwrap();
    let scene = generate_scene(11, &SynthConfig::default());
    let folder = write_scene(&scene, dir.path()).unwrap();
    let out = Command::new(example_binary())
        .arg(&folder)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the example failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains(&format!("scenario {}", scene.scenario.scenario_id)),
        "{stdout}"
    );
    let modes = stdout
        .lines()
        .filter(|l| l.trim_start().starts_with("mode "))
        .count();
    assert_eq!(modes, 6, "{stdout}");
    // The same forecast through the library: six modes summing to one.
    let forecaster =
        Forecaster::default_model(prophnet_data::Dataset::Av2, &candle_core::Device::Cpu).unwrap();
    let forecast = forecaster.forecast_scene(&folder).unwrap();
    let focal = &forecast.tracks[0];
    assert_eq!(focal.track_id, scene.scenario.focal_track_id);
    let total: f64 = focal.map_frame.probabilities.iter().sum();
    assert!((total - 1.0).abs() < 1e-5, "{total}");
    assert_eq!(focal.map_frame.trajectories.len(), 6);
}
