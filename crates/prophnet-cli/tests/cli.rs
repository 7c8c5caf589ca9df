//! The command line as a user runs it: on synthetic scenes the project generates,
//! on the real AV2 scenes (read in place from `PROPHNET_REAL_DATA`), and with bad
//! input (clear error, non-zero exit, no partial output).

use std::path::{Path, PathBuf};
mod common;

use common::{bin, fails, ok, run};

use prophnet_data::synth::{generate_scene, write_scene, SynthConfig};
use prophnet_data::test_support::real_data::real_av2_scenes_or_skip;

/// A synthetic scene folder `<dir>/<id>/` (seed 11) and its id.
fn fixture(dir: &Path) -> (PathBuf, String) {
    let scene = generate_scene(11, &SynthConfig::default());
    let id = scene.scenario.scenario_id.clone();
    (write_scene(&scene, dir).unwrap(), id)
}

fn parquet_of(folder: &Path, id: &str) -> PathBuf {
    folder.join(format!("scenario_{id}.parquet"))
}

fn json_line(text: &str) -> serde_json::Value {
    serde_json::from_str(
        text.lines()
            .rev()
            .find(|l| l.starts_with('{'))
            .expect("a JSON line"),
    )
    .unwrap()
}

#[test]
fn inspect_the_real_fixture() {
    let Some(scenes) = real_av2_scenes_or_skip("inspect_the_real_fixture") else {
        return;
    };
    let austin = scenes
        .iter()
        .find(|p| p.ends_with("0a1e6f0a-1817-4a98-b02e-db8c9327d151"))
        .unwrap();
    let v = json_line(&ok(&["inspect", austin.to_str().unwrap(), "--json"]));
    assert_eq!(v["scenario_id"], "0a1e6f0a-1817-4a98-b02e-db8c9327d151");
    assert_eq!(v["city"], "austin");
    assert_eq!(v["focal_track_id"], "138951");
    assert_eq!(v["num_tracks"], 58);
    assert_eq!(v["num_lane_segments"], 71);
    assert_eq!(v["num_crosswalks"], 6);
    assert_eq!(v["object_types"]["vehicle"], 32);
    assert_eq!(v["current_step"], 49);
    let f = json_line(&ok(&[
        "inspect",
        austin
            .join("scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet")
            .to_str()
            .unwrap(),
        "--features",
        "--json",
    ]));
    assert_eq!(f["history"]["shape"], serde_json::json!([50, 6]));
    assert_eq!(f["future"]["shape"], serde_json::json!([60, 2]));
    assert_eq!(f["track_id"], "138951");
}

/// Constant velocity in the map frame, computed here from the scenario file: the
/// t0 position moved by the t0 velocity, 0.1 s a step. Returns (minADE, minFDE).
fn constant_velocity_errors(scene: &Path) -> Option<(f64, f64)> {
    let (scenario, _) = prophnet_data::load_scene(scene).unwrap();
    let focal = scenario.focal_track().unwrap();
    let now = focal.state_at(49).unwrap();
    let mut errors = Vec::new();
    for step in 1..=60 {
        let truth = focal.state_at(49 + step)?.position;
        let dt = 0.1 * step as f64;
        let guess = [
            now.position[0] + now.velocity[0] * dt,
            now.position[1] + now.velocity[1] * dt,
        ];
        errors.push(((guess[0] - truth[0]).powi(2) + (guess[1] - truth[1]).powi(2)).sqrt());
    }
    Some((errors.iter().sum::<f64>() / 60.0, errors[59]))
}

#[test]
fn real_scenes_predict_and_evaluate() {
    let Some(scenes) = real_av2_scenes_or_skip("real_scenes_predict_and_evaluate") else {
        return;
    };
    let root = scenes[0].parent().unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Every real scene through the default model (the test-split one included).
    let sub = dir.path().join("model.parquet");
    let out = ok(&[
        "predict",
        root.to_str().unwrap(),
        "--out",
        sub.to_str().unwrap(),
    ]);
    assert!(
        out.contains("1 of 7 agents have no complete future"),
        "{out}"
    );
    let submission = prophnet_metrics::columnar::read_parquet(&sub, 60).unwrap();
    assert_eq!(submission.scenarios.len(), 7);
    assert!(submission
        .scenarios
        .contains_key("0a0af725-fbc3-41de-b969-3be718f694e2"));
    // Constant velocity, scored by `evaluate`, against the same numbers computed here.
    let cv = dir.path().join("cv.parquet");
    ok(&[
        "predict",
        root.to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--out",
        cv.to_str().unwrap(),
        "--quiet",
    ]);
    let run = run(&[
        "evaluate",
        "--data",
        root.to_str().unwrap(),
        "--submission",
        cv.to_str().unwrap(),
        "--json",
    ]);
    assert!(run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("1 of 7 scene(s) have no ground truth"),
        "{stderr}"
    );
    let v = json_line(&String::from_utf8_lossy(&run.stdout));
    assert_eq!(v["count"], 6);
    assert_eq!(v["scenes_without_ground_truth"], 1);
    let errors: Vec<(f64, f64)> = scenes
        .iter()
        .filter_map(|s| constant_velocity_errors(s))
        .collect();
    assert_eq!(errors.len(), 6);
    let ade = errors.iter().map(|e| e.0).sum::<f64>() / 6.0;
    let fde = errors.iter().map(|e| e.1).sum::<f64>() / 6.0;
    let mr = errors.iter().filter(|e| e.1 > 2.0).count() as f64 / 6.0;
    for k in ["1", "6"] {
        let got = |name: &str| v[format!("{name}_{k}")].as_f64().unwrap();
        assert!(
            (got("minADE") - ade).abs() < 2e-3,
            "minADE_{k} {} vs {ade}",
            got("minADE")
        );
        assert!(
            (got("minFDE") - fde).abs() < 2e-3,
            "minFDE_{k} {} vs {fde}",
            got("minFDE")
        );
        assert!(
            (got("MR") - mr).abs() < 1e-9,
            "MR_{k} {} vs {mr}",
            got("MR")
        );
    }
    // The test-split scene alone cannot be scored: a clear error.
    let test_scene = scenes
        .iter()
        .find(|p| p.ends_with("0a0af725-fbc3-41de-b969-3be718f694e2"))
        .unwrap();
    let err = fails(&[
        "evaluate",
        "--data",
        test_scene.to_str().unwrap(),
        "--submission",
        cv.to_str().unwrap(),
        "--allow-missing",
    ]);
    assert!(err.contains("no ground truth"), "{err}");
}

#[test]
fn predict_evaluate_and_plot_with_baselines() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, id) = fixture(&dir.path().join("data"));
    let parquet = parquet_of(&scene, &id);
    let sub = dir.path().join("sub.parquet");
    let svg = dir.path().join("scene.svg");
    let out = ok(&[
        "predict",
        parquet.to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--out",
        sub.to_str().unwrap(),
        "--plot",
        svg.to_str().unwrap(),
    ]);
    let (scenario, _) = prophnet_data::load_scene(&scene).unwrap();
    assert!(
        out.contains(&format!("track {}", scenario.focal_track_id))
            && out.contains("probabilities sum to 1.000000"),
        "{out}"
    );
    assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
    let v = json_line(&ok(&[
        "evaluate",
        "--data",
        scene.parent().unwrap().to_str().unwrap(),
        "--submission",
        sub.to_str().unwrap(),
        "--json",
    ]));
    for key in [
        "minADE_1",
        "minFDE_1",
        "MR_1",
        "brier_minFDE_1",
        "minADE_6",
        "minFDE_6",
        "MR_6",
        "brier_minFDE_6",
        "count",
    ] {
        assert!(v.get(key).is_some(), "{key} missing from {v}");
    }
    assert_eq!(v["count"], 1);
    // The numbers themselves, computed here from the scene file (a submission in the
    // agent frame, or shifted steps, would not match).
    let (ade, fde) = constant_velocity_errors(&scene).unwrap();
    assert!(
        (v["minADE_6"].as_f64().unwrap() - ade).abs() < 2e-3,
        "{v} vs {ade}"
    );
    assert!(
        (v["minFDE_6"].as_f64().unwrap() - fde).abs() < 2e-3,
        "{v} vs {fde}"
    );
    assert_eq!(v["MR_6"].as_f64().unwrap(), f64::from(u8::from(fde > 2.0)));
    // Constant velocity is a single mode: k = 1 and k = 6 agree, brier = minFDE.
    assert_eq!(v["minFDE_1"], v["minFDE_6"]);
    assert_eq!(v["brier_minFDE_6"], v["minFDE_6"]);
    // JSON output and a lane-following forecast go through the same path.
    let json = dir.path().join("sub.json");
    ok(&[
        "predict",
        scene.to_str().unwrap(),
        "--model",
        "lane-following",
        "--out",
        json.to_str().unwrap(),
    ]);
    let v = json_line(&ok(&[
        "evaluate",
        "--data",
        scene.to_str().unwrap(),
        "--submission",
        json.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(v["count"], 1);
    let pictures = dir.path().join("pictures");
    ok(&[
        "plot",
        "--data",
        scene.to_str().unwrap(),
        "--submission",
        sub.to_str().unwrap(),
        "--out",
        pictures.to_str().unwrap(),
    ]);
    assert!(pictures.join(format!("{id}.svg")).is_file());
    // The same picture as PNG: `plot --format png` and `predict --plot scene.png`.
    let svg_text = std::fs::read_to_string(pictures.join(format!("{id}.svg"))).unwrap();
    ok(&[
        "plot",
        "--data",
        scene.to_str().unwrap(),
        "--submission",
        sub.to_str().unwrap(),
        "--out",
        pictures.to_str().unwrap(),
        "--format",
        "png",
    ]);
    let png = dir.path().join("scene.png");
    ok(&[
        "predict",
        parquet.to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--plot",
        png.to_str().unwrap(),
    ]);
    for file in [pictures.join(format!("{id}.png")), png] {
        let bytes = std::fs::read(&file).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", file.display());
        // IHDR: width and height as in the SVG's own size.
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let height = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert!(svg_text.contains(&format!("width=\"{width}\"")), "{width}");
        assert!(
            svg_text.contains(&format!("height=\"{height}\"")),
            "{height}"
        );
    }
    let err = fails(&[
        "predict",
        parquet.to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--plot",
        dir.path().join("scene.gif").to_str().unwrap(),
    ]);
    assert!(err.contains(".svg or a .png"), "{err}");
}

#[test]
fn synth_refuses_shares_outside_zero_to_one() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("never");
    for (flag, value) in [
        ("--speed-changes", "1.5"),
        ("--signals", "1.1"),
        ("--procedural-share", "2"),
    ] {
        let err = fails(&[
            "synth",
            "--maps",
            dir.path().to_str().unwrap(),
            flag,
            value,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(err.contains(flag) && err.contains("share"), "{flag}: {err}");
        assert!(!out.exists(), "{flag}: nothing written");
    }
}

#[test]
fn synthetic_split_in_batch_mode() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("syn");
    ok(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--scenes",
        "5",
        "--seed",
        "3",
        "--split-val",
        "2",
    ]);
    let sub = dir.path().join("cv.parquet");
    let out = ok(&[
        "predict",
        data.join("train").to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--multi-agent",
        "--out",
        sub.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(out.contains("scenes/s"), "{out}");
    let v = json_line(&ok(&[
        "evaluate",
        "--data",
        data.join("train").to_str().unwrap(),
        "--submission",
        sub.to_str().unwrap(),
        "--multi-agent",
        "--json",
    ]));
    assert_eq!(v["count"], 5);
    assert!(v["avgMinFDE_6"].as_f64().unwrap() > 0.0);
    // A scenario without prediction is reported unless --allow-missing.
    let single = dir.path().join("one.parquet");
    ok(&[
        "predict",
        data.join("val").to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--out",
        single.to_str().unwrap(),
        "--quiet",
    ]);
    let err = fails(&[
        "evaluate",
        "--data",
        data.join("train").to_str().unwrap(),
        "--submission",
        single.to_str().unwrap(),
    ]);
    assert!(
        err.contains("no prediction") && err.contains("--allow-missing"),
        "{err}"
    );
}

#[test]
fn bad_input_is_a_clear_error_without_partial_files() {
    let dir = tempfile::tempdir().unwrap();
    let (source, id) = fixture(&dir.path().join("data"));
    let parquet = || parquet_of(&source, &id);
    // Missing map.
    let scene = dir.path().join("scene");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::copy(parquet(), scene.join("scenario_x.parquet")).unwrap();
    let out_file = dir.path().join("out.parquet");
    let err = fails(&[
        "predict",
        scene.join("scenario_x.parquet").to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--out",
        out_file.to_str().unwrap(),
    ]);
    assert!(
        err.contains("scenario_x.parquet") && err.contains("log_map_archive_x.json"),
        "{err}"
    );
    assert!(!out_file.exists());
    // Output in a missing folder.
    let err = fails(&[
        "predict",
        parquet().to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--out",
        dir.path().join("nope/out.parquet").to_str().unwrap(),
    ]);
    assert!(err.contains("does not exist"), "{err}");
    // Unreadable checkpoint.
    let bad = dir.path().join("ckpt");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("config.json"), "{}").unwrap();
    std::fs::write(bad.join("model.safetensors"), "junk").unwrap();
    let err = fails(&[
        "predict",
        parquet().to_str().unwrap(),
        "--checkpoint",
        bad.to_str().unwrap(),
    ]);
    assert!(err.contains("model.safetensors"), "{err}");
    // A valid checkpoint whose horizon (H = 12) does not fit an AV2 submission
    // (60): the error says so (the junk weights above used to fail first).
    let tiny_dir = dir.path().join("tiny-ckpt");
    let config = prophnet_model::ModelConfig::tiny();
    let varmap = candle_nn::VarMap::new();
    let model =
        prophnet_model::ProphNet::new_trainable(&config, &varmap, &candle_core::Device::Cpu)
            .unwrap();
    prophnet_model::checkpoint::save_model(&tiny_dir, &config, &varmap, model.hydra_subsets())
        .unwrap();
    let err = fails(&[
        "predict",
        parquet().to_str().unwrap(),
        "--checkpoint",
        tiny_dir.to_str().unwrap(),
        "--out",
        out_file.to_str().unwrap(),
    ]);
    assert!(
        err.contains("predicts 12 steps") && err.contains("needs 60"),
        "{err}"
    );
    assert!(!out_file.exists());
    // Truncated parquet.
    let bytes = std::fs::read(parquet()).unwrap();
    std::fs::write(scene.join("scenario_x.parquet"), &bytes[..1000]).unwrap();
    std::fs::copy(
        source.join(format!("log_map_archive_{id}.json")),
        scene.join("log_map_archive_x.json"),
    )
    .unwrap();
    let err = fails(&["inspect", scene.to_str().unwrap()]);
    assert!(err.contains("scenario_x.parquet"), "{err}");
    // Empty split folder.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(fails(&[
        "predict",
        empty.to_str().unwrap(),
        "--model",
        "constant-velocity"
    ])
    .contains("no scenario parquet"));
}

/// A training run killed with SIGKILL — in the middle of epochs, and (checkpointing
/// every step, so most kills land in or near a checkpoint write) during writes —
/// resumes from its last checkpoint each time: the checkpoint loads, no temporary
/// file is left, and the step log has no duplicated or missing steps.
#[test]
fn killed_training_resumes_without_lost_or_repeated_steps() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    ok(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--scenes",
        "24",
        "--seed",
        "9",
        "--split-val",
        "2",
    ]);
    let train_config = dir.path().join("train.json");
    std::fs::write(&train_config, r#"{"checkpoint_every": 1, "batch_size": 4}"#).unwrap();
    let run_dir = dir.path().join("run");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut args: Vec<String> = [
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            run_dir.to_str().unwrap(),
            "--preset",
            "tiny",
            "--train-config",
            train_config.to_str().unwrap(),
            "--epochs",
            "1000",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        args.extend(extra.iter().map(|s| s.to_string()));
        args
    };
    let log = run_dir.join("train_log.jsonl");
    let steps_logged = || std::fs::read_to_string(&log).map_or(0, |t| t.lines().count());
    for (round, wait_ms) in [0u64, 7, 13, 29, 3].into_iter().enumerate() {
        let extra: &[&str] = if round == 0 { &[] } else { &["--resume"] };
        let mut child = bin()
            .args(args(extra))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let before = steps_logged();
        let started = std::time::Instant::now();
        while steps_logged() < before + 8 {
            assert!(
                started.elapsed().as_secs() < 120,
                "training did not get going"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        std::thread::sleep(std::time::Duration::from_millis(wait_ms));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    // And once exactly while a checkpoint file is being written: kill as soon as a
    // temporary file of the run appears.
    let mut child = bin()
        .args(args(&["--resume"]))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    let mut caught = None;
    let checkpoints = run_dir.join("checkpoints");
    let temporary_in = |folder: &Path| -> Option<String> {
        std::fs::read_dir(folder)
            .ok()?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .find(|n| n.contains(".tmp"))
    };
    while caught.is_none() && started.elapsed().as_secs() < 60 {
        caught = temporary_in(&run_dir).or_else(|| temporary_in(&checkpoints));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let caught = caught.expect("no checkpoint write was caught in 60 s");
    eprintln!("killed while writing {caught}");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("trainer_state.json")).unwrap())
            .unwrap();
    let saved = state["global_step"].as_u64().unwrap();
    assert!(saved >= 8, "checkpoints were written before the kills");
    let target = saved + 10;
    let resume = args(&["--resume", "--max-steps", &target.to_string()]);
    ok(&resume.iter().map(String::as_str).collect::<Vec<_>>());
    let leftovers: Vec<String> = [&run_dir, &checkpoints]
        .into_iter()
        .flat_map(|folder| std::fs::read_dir(folder).unwrap())
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    let steps: Vec<u64> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    let expected: Vec<u64> = (1..=target).collect();
    assert_eq!(steps, expected, "steps after the resume");
    // The resumed checkpoint is a working model folder.
    let sub = dir.path().join("sub.json");
    let val = data.join("val");
    let out = run(&[
        "predict",
        val.to_str().unwrap(),
        "--checkpoint",
        run_dir.to_str().unwrap(),
        "--out",
        sub.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// One bad scene never sinks a folder: it is skipped with a warning, the run ends
/// with a summary by reason and a list of skipped files; `--strict` makes it fatal.
/// A NaN in one neighbour's row drops that row, not the scene.
#[test]
fn bad_scenes_are_skipped_and_reported() {
    use prophnet_data::av2_parquet::write_scenario_parquet;
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("split");
    let mut folders = Vec::new();
    for seed in 40..45 {
        let scene = generate_scene(seed, &SynthConfig::default());
        folders.push((write_scene(&scene, &split).unwrap(), scene));
    }
    let parquet = |i: usize| parquet_of(&folders[i].0, &folders[i].1.scenario.scenario_id);
    // 1: NaN in a neighbour's row (kept, row dropped); 2: NaN in the focal track;
    // 3: missing map; 4: truncated parquet.
    let mut neighbour_nan = folders[1].1.scenario.clone();
    let focal = neighbour_nan.focal_track_id.clone();
    let other = neighbour_nan
        .tracks
        .iter_mut()
        .find(|t| t.track_id != focal)
        .unwrap();
    other.states[0].velocity[0] = f64::NAN;
    write_scenario_parquet(&neighbour_nan, &parquet(1)).unwrap();
    let mut focal_nan = folders[2].1.scenario.clone();
    let focal = focal_nan.focal_track_id.clone();
    let track = focal_nan
        .tracks
        .iter_mut()
        .find(|t| t.track_id == focal)
        .unwrap();
    track.states[5].position[1] = f64::NAN;
    write_scenario_parquet(&focal_nan, &parquet(2)).unwrap();
    let id3 = folders[3].1.scenario.scenario_id.clone();
    std::fs::remove_file(folders[3].0.join(format!("log_map_archive_{id3}.json"))).unwrap();
    let bytes = std::fs::read(parquet(4)).unwrap();
    std::fs::write(parquet(4), &bytes[..bytes.len() / 3]).unwrap();

    let sub = dir.path().join("sub.parquet");
    let run_predict = |strict: bool| {
        let mut args = vec![
            "predict",
            split.to_str().unwrap(),
            "--model",
            "constant-velocity",
            "--out",
            sub.to_str().unwrap(),
            "--quiet",
        ];
        if strict {
            args.push("--strict");
        }
        run(&args)
    };
    let strict = run_predict(true);
    assert!(!strict.status.success());
    assert!(!sub.exists(), "no partial output in strict mode");
    let out = run_predict(false);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("dropped row") && stderr.contains("non-finite velocity_x"),
        "{stderr}"
    );
    assert!(
        stderr.contains(
            "3 of 5 scenes: 3 skipped (1 bad column value, 1 missing map, 1 unreadable parquet)"
        ),
        "{stderr}"
    );
    let list = dir.path().join("sub.parquet.skipped.jsonl");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&list)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    assert!(lines
        .iter()
        .all(|l| l["file"].is_string() && l["error"].is_string()));
    let submission = prophnet_metrics::columnar::read_parquet(&sub, 60).unwrap();
    assert_eq!(submission.scenarios.len(), 2);
    // evaluate skips what it cannot read, and says so; --strict refuses.
    let eval = run(&[
        "evaluate",
        "--data",
        split.to_str().unwrap(),
        "--submission",
        sub.to_str().unwrap(),
        "--json",
    ]);
    let stderr = String::from_utf8_lossy(&eval.stderr);
    assert!(eval.status.success(), "{stderr}");
    assert!(stderr.contains("3 of 5 scenes unreadable"), "{stderr}");
    assert_eq!(
        json_line(&String::from_utf8_lossy(&eval.stdout))["count"],
        2
    );
    assert!(!run(&[
        "evaluate",
        "--data",
        split.to_str().unwrap(),
        "--submission",
        sub.to_str().unwrap(),
        "--strict",
    ])
    .status
    .success());
    // train: the bad scenes are skipped and listed in the run folder.
    let root = dir.path().join("root");
    std::fs::create_dir_all(&root).unwrap();
    std::fs::rename(&split, root.join("train")).unwrap();
    let run_dir = dir.path().join("run");
    let out = ok(&[
        "train",
        "--data",
        root.to_str().unwrap(),
        "--out",
        run_dir.to_str().unwrap(),
        "--preset",
        "tiny",
        "--max-steps",
        "2",
    ]);
    assert!(out.contains("3 skipped"), "{out}");
    let listed = std::fs::read_to_string(run_dir.join("skipped_scenes.jsonl")).unwrap();
    assert_eq!(listed.lines().count(), 3);
}

/// `coverage` records what a model's training targets were; `predict` names it and warns
/// about targets outside it; a broken coverage file is an error naming it.
#[test]
fn predict_warns_about_targets_outside_the_training_coverage() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("syn");
    ok(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--scenes",
        "4",
        "--seed",
        "5",
        "--split-val",
        "1",
    ]);
    let train = data.join("train");
    let model = dir.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    let shipped = prophnet_data::test_support::workspace_root().join("fixtures/model");
    for file in ["config.json", "model.safetensors"] {
        std::fs::copy(shipped.join(file), model.join(file)).unwrap();
    }
    let (_, stderr) = common::ok_with_stderr(&[
        "coverage",
        "--data",
        train.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--source",
        "four test scenes",
    ]);
    assert!(stderr.contains("training_coverage.json"), "{stderr}");
    let predict = |out: &Path| {
        run(&[
            "predict",
            train.to_str().unwrap(),
            "--checkpoint",
            model.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ])
    };
    // The model's own training scenes: named, nothing outside.
    let output = predict(&dir.path().join("a.parquet"));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("from four test scenes"), "{stderr}");
    assert!(!stderr.contains("outside"), "{stderr}");
    // A model whose training targets were pedestrians only: every vehicle is flagged.
    let path = model.join("training_coverage.json");
    let mut coverage: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    coverage["target_types"] = serde_json::json!({ "pedestrian": 10 });
    std::fs::write(&path, coverage.to_string()).unwrap();
    let output = predict(&dir.path().join("b.parquet"));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(
        stderr.contains("warning: 4 of 4 targets are outside")
            && stderr.contains("a vehicle target; the model's training targets were pedestrian"),
        "{stderr}"
    );
    // A broken coverage file: a clear error naming it, no output file.
    std::fs::write(&path, "{ not json").unwrap();
    let out = dir.path().join("c.parquet");
    let err = fails(&[
        "predict",
        train.to_str().unwrap(),
        "--checkpoint",
        model.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(err.contains("training_coverage.json"), "{err}");
    assert!(!out.exists());
}

/// The GPU flags on a CPU build: clear errors, no panic, nothing written.
#[test]
fn gpu_flags_are_clear_errors_on_a_cpu_build() {
    if prophnet_model::device::cuda_built() {
        eprintln!("SKIPPED gpu_flags_are_clear_errors_on_a_cpu_build: this is a CUDA build");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let data = dir.path().join("data");
    let train = |extra: &[&str]| {
        let mut args = vec![
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        fails(&args)
    };
    let err = train(&["--gpus", "1"]);
    assert!(err.contains("--gpus needs a CUDA build"), "{err}");
    let err = train(&["--gpus", "2", "--device", "cuda"]);
    assert!(err.contains("cannot be used with"), "{err}");
    let err = train(&["--gpus", "0"]);
    assert!(err.contains("--gpus 0"), "{err}");
    assert!(!out.exists(), "nothing written");
    let err = fails(&["bench", "--device", "cuda:1", "--runs", "1"]);
    assert!(err.contains("without the `cuda` feature"), "{err}");
    let err = fails(&["bench", "--dtype", "f8", "--runs", "1"]);
    assert!(err.contains("unknown --dtype `f8`"), "{err}");
    let err = fails(&[
        "bench", "--stage", "train", "--dtype", "bf16", "--runs", "1",
    ]);
    assert!(err.contains("runs in f32"), "{err}");
}

#[test]
fn a_reader_that_stops_early_is_not_a_crash() {
    // `prophnet-cli inspect SCENE | head -1`: the pipe closes after the first line;
    // inspect used to panic ("failed printing to stdout: Broken pipe", exit 101).
    use std::process::Stdio;
    let dir = tempfile::tempdir().unwrap();
    let (folder, id) = fixture(dir.path());
    let parquet = parquet_of(&folder, &id);
    let mut child = common::bin()
        .args(["inspect", parquet.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The reader is gone before inspect writes anything: its first line meets a
    // closed pipe, deterministically.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        out.status.success(),
        "exit {:?}: {stderr}",
        out.status.code()
    );
}

#[test]
fn bench_reports_the_allocator_purge_delay_and_candle_threads() {
    // candle's element-wise ops run on the calling thread unless the caller chose a
    // thread count (main.rs); bench says so, and the mimalloc purge delay in force.
    let bench = [
        "bench",
        "--stage",
        "train",
        "--preset",
        "tiny",
        "--batch-size",
        "2",
        "--runs",
        "1",
        "--no-reference",
    ];
    let out = common::bin()
        .args(bench)
        .env_remove("MIMALLOC_PURGE_DELAY")
        .env_remove("CANDLE_NUM_THREADS")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("purge delay 1000 ms (its default)"),
        "{stderr}"
    );
    assert!(
        stderr.contains("element-wise ops on 1 thread(s)"),
        "{stderr}"
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("training step (tiny"));
    let out = common::bin()
        .args(bench)
        .env("MIMALLOC_PURGE_DELAY", "10000")
        .env("CANDLE_NUM_THREADS", "2")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("purge delay 10000 ms"), "{stderr}");
    assert!(
        stderr.contains("element-wise ops on 2 thread(s)"),
        "{stderr}"
    );
}

#[test]
fn compare_lists_every_scored_track_and_the_figure_without_the_costliest() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, id) = fixture(dir.path());
    let root = dir.path().to_str().unwrap();
    let v = json_line(&ok(&["compare", root, "--json", "--bootstrap", "20"]));
    let labels = v["tracks_of_scenes"][0].as_array().unwrap();
    let rows = v["per_track"][0].as_array().unwrap();
    assert_eq!(labels.len(), rows.len());
    assert_eq!(v["tracks"].as_u64().unwrap() as usize, labels.len());
    assert!(labels.iter().all(|l| l["scenario_id"] == id.as_str()));
    // The focal track's constant-velocity row is the error computed from the file.
    let focal = labels.iter().position(|l| l["role"] == "focal").unwrap();
    let (_, cv_fde) = constant_velocity_errors(&parquet_of(&scene, &id)).unwrap();
    let cv_row = rows[focal][0][0].as_f64().unwrap();
    assert!((cv_row - cv_fde).abs() < 1e-3, "{cv_row} vs {cv_fde}");
    assert!(labels[focal]["speed_t0"].as_f64().unwrap() >= 0.0);
    let text = ok(&["compare", root, "--per-track", "--bootstrap", "20"]);
    assert!(
        text.contains("per track (minFDE_1 / minFDE_6 in m)"),
        "{text}"
    );
    let focal_id = labels[focal]["track_id"].as_str().unwrap();
    assert!(
        text.lines()
            .any(|l| l.contains(focal_id) && l.contains("focal")),
        "{text}"
    );
    if rows.len() > 1 {
        assert!(text.contains("without its costliest track"), "{text}");
    }
}
