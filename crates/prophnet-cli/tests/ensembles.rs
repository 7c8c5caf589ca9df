//! What `predict` refuses about models and ensembles before it forecasts anything:
//! the test-time mirror for a model that reads a map (its mirror image is a
//! left-hand-traffic world), and ensemble settings out of range — each a clear error
//! naming the setting, a non-zero exit, and no output file.

use std::path::{Path, PathBuf};

mod common;

use common::{fails, ok};
use prophnet_data::synth::{generate_scene, write_scene, SynthConfig};

fn fixtures(name: &str) -> PathBuf {
    prophnet_data::test_support::workspace_root()
        .join("fixtures")
        .join(name)
}

/// An ensemble folder of `member` twice with `settings` as its ensemble.json.
fn ensemble_of(dir: &Path, name: &str, member: &Path, settings: &str) -> PathBuf {
    let folder = dir.join(name);
    for copy in ["a", "b"] {
        let target = folder.join("members").join(copy);
        std::fs::create_dir_all(&target).unwrap();
        for file in ["config.json", "model.safetensors"] {
            std::fs::copy(member.join(file), target.join(file)).unwrap();
        }
    }
    std::fs::write(folder.join("ensemble.json"), settings).unwrap();
    folder
}

#[test]
fn the_test_time_mirror_is_refused_for_models_that_read_a_map() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(&generate_scene(3, &SynthConfig::default()), dir.path()).unwrap();
    let scene = scene.to_str().unwrap();
    let out = dir.path().join("mirrored.json");
    let out_arg = out.to_str().unwrap();
    // The default AV2 model reads a map: --test-time-mirror is refused.
    let err = fails(&["predict", scene, "--test-time-mirror", "--out", out_arg]);
    assert!(
        err.contains("--test-time-mirror") && err.contains("map-free"),
        "{err}"
    );
    // So is an AV2 ensemble folder whose ensemble.json asks for it.
    let ensemble = ensemble_of(
        dir.path(),
        "av2-mirrored",
        &fixtures("model"),
        r#"{"test_time_mirror": true}"#,
    );
    let err = fails(&[
        "predict",
        scene,
        "--checkpoint",
        ensemble.to_str().unwrap(),
        "--out",
        out_arg,
    ]);
    assert!(
        err.contains("test_time_mirror") && err.contains("map-free"),
        "{err}"
    );
    assert!(!out.exists());
    // Baselines ignore it; without it the same ensemble forecasts.
    std::fs::write(ensemble.join("ensemble.json"), "{}").unwrap();
    ok(&[
        "predict",
        scene,
        "--checkpoint",
        ensemble.to_str().unwrap(),
        "--out",
        out_arg,
        "--quiet",
    ]);
    assert!(out.is_file());
}

#[test]
fn ensemble_settings_are_checked_when_the_file_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let av1 = dir.path().join("av1");
    ok(&[
        "synth",
        "--format",
        "av1",
        "--out",
        av1.to_str().unwrap(),
        "--scenes",
        "2",
        "--seed",
        "4",
    ]);
    let member = fixtures("model-av1/members/a-smooth-ft");
    let out = dir.path().join("out.json");
    for (settings, field) in [
        (r#"{"modes": 0}"#, "`modes`"),
        (r#"{"seed_threshold": -1.0}"#, "`seed_threshold`"),
        // JSON has no infinity: serde refuses the number itself.
        (r#"{"seed_threshold": 1e400}"#, "out of range"),
        (r#"{"iterations": 100000000}"#, "`iterations`"),
    ] {
        let ensemble = ensemble_of(dir.path(), "bad", &member, settings);
        let err = fails(&[
            "predict",
            av1.to_str().unwrap(),
            "--checkpoint",
            ensemble.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            err.contains("ensemble.json") && err.contains(field),
            "{settings}: {err}"
        );
        assert!(!out.exists(), "{settings}");
        std::fs::remove_dir_all(&ensemble).unwrap();
    }
}
