//! Argoverse 1 through the command line: synthetic AV1-format sequences (and the real
//! samples, read in place from `PROPHNET_REAL_DATA`) → train a map-free model →
//! predict → evaluate, with the constant-velocity and nearest-neighbour baselines
//! through the same path, and the refusals a user meets with the wrong model.

use std::path::Path;
mod common;

use common::{fails, ok_with_stderr as ok};

use prophnet_data::test_support::real_data::real_av1_sequences_or_skip;

fn metrics(data: &Path, submission: &Path) -> serde_json::Value {
    let (stdout, _) = ok(&[
        "evaluate",
        "--data",
        data.to_str().unwrap(),
        "--submission",
        submission.to_str().unwrap(),
        "--json",
    ]);
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

/// Synthetic AV1 sequences in `out/train` and `out/val` (the last `val` of `scenes`).
fn synth_av1(out: &Path, scenes: &str, seed: &str, val: &str) {
    let out = out.to_str().unwrap();
    ok(&[
        "synth",
        "--format",
        "av1",
        "--out",
        out,
        "--scenes",
        scenes,
        "--seed",
        seed,
        "--split-val",
        val,
    ]);
}

/// `predict VAL --checkpoint C … EXTRA … --out OUT --quiet`.
fn predict_args<'a>(
    val: &'a Path,
    checkpoints: &[&'a Path],
    extra: &[&'a str],
    out: &'a Path,
) -> Vec<&'a str> {
    let mut args = vec!["predict", val.to_str().unwrap()];
    for checkpoint in checkpoints {
        args.extend(["--checkpoint", checkpoint.to_str().unwrap()]);
    }
    args.extend_from_slice(extra);
    args.extend(["--out", out.to_str().unwrap(), "--quiet"]);
    args
}

#[test]
fn av1_train_predict_evaluate_with_baselines() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("av1");
    synth_av1(&data, "24", "3", "6");
    assert!(data.join("train/1.csv").is_file() && data.join("val/1000001.csv").is_file());
    let val = data.join("val");
    let run_dir = dir.path().join("run");
    let (stdout, _) = ok(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        run_dir.to_str().unwrap(),
        "--preset",
        "tiny",
        "--max-steps",
        "6",
        "--batch-size",
        "8",
    ]);
    assert!(
        stdout.contains("dataset: AV1 (T = 20, H = 30, map-free)"),
        "{stdout}"
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["features"]["dataset"], "av1");
    assert_eq!(config["features"]["max_polylines"], 0);
    assert_eq!(config["features"]["future_steps"], 30);
    // The map-free checkpoint has no road weights.
    let weights = std::fs::read(run_dir.join("model.safetensors")).unwrap();
    let tensors = safetensors::SafeTensors::deserialize(&weights).unwrap();
    let names = tensors.names();
    assert!(names.iter().any(|n| n.starts_with("relation_encoder")));
    assert!(
        !names
            .iter()
            .any(|n| n.starts_with("road_encoder") || n.contains("polyline")),
        "{names:?}"
    );

    // Fine-tuning starts from the run's weights; another architecture is refused.
    let ft = dir.path().join("ft");
    let data_arg = data.to_str().unwrap();
    ok(&[
        "train",
        "--data",
        data_arg,
        "--out",
        ft.to_str().unwrap(),
        "--preset",
        "tiny",
        "--init-from",
        run_dir.to_str().unwrap(),
        "--max-steps",
        "1",
        "--batch-size",
        "8",
    ]);
    let err = fails(&[
        "train",
        "--data",
        data_arg,
        "--out",
        dir.path().join("ft2").to_str().unwrap(),
        "--preset",
        "small",
        "--init-from",
        run_dir.to_str().unwrap(),
        "--max-steps",
        "1",
    ]);
    assert!(err.contains("model.safetensors"), "{err}");

    // Two checkpoints are an ensemble; an ensemble folder (ensemble.json + members/)
    // with the default aggregation gives the same forecasts.
    let pair = dir.path().join("pair.json");
    let (_, stderr) = ok(&predict_args(&val, &[&run_dir, &ft], &[], &pair));
    assert!(stderr.contains("ensemble of 2 model(s)"), "{stderr}");
    let m = metrics(&val, &pair);
    assert_eq!(m["count"], 6);
    let ensemble = dir.path().join("ensemble");
    for (name, source) in [("a", &run_dir), ("b", &ft)] {
        let member = ensemble.join("members").join(name);
        std::fs::create_dir_all(&member).unwrap();
        for file in ["config.json", "model.safetensors"] {
            std::fs::copy(source.join(file), member.join(file)).unwrap();
        }
    }
    std::fs::write(ensemble.join("ensemble.json"), "{}").unwrap();
    let folder = dir.path().join("folder.json");
    ok(&predict_args(&val, &[&ensemble], &[], &folder));
    assert_eq!(
        std::fs::read(&pair).unwrap(),
        std::fs::read(&folder).unwrap()
    );
    // With the mirrored view every forecast still has six modes.
    let mirrored = dir.path().join("mirrored.json");
    let mirror = ["--test-time-mirror"];
    let (_, stderr) = ok(&predict_args(&val, &[&ensemble], &mirror, &mirrored));
    assert!(stderr.contains("× 2 views (mirrored)"), "{stderr}");
    let submission: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&mirrored).unwrap()).unwrap();
    for tracks in submission.as_object().unwrap().values() {
        for track in tracks.as_object().unwrap().values() {
            assert_eq!(track["trajectories"].as_array().unwrap().len(), 6);
        }
    }
    // Bad ensembles: a typo in ensemble.json, an ensemble folder among other
    // checkpoints, members that featurize differently — each refused, no output.
    std::fs::write(ensemble.join("ensemble.json"), r#"{"mode": 6}"#).unwrap();
    let out = dir.path().join("bad.json");
    let err = fails(&predict_args(&val, &[&ensemble], &[], &out));
    assert!(
        err.contains("ensemble.json") && err.contains("mode"),
        "{err}"
    );
    let err = fails(&predict_args(&val, &[&ensemble, &ft], &[], &out));
    assert!(err.contains("is an ensemble folder"), "{err}");
    let av2_model = prophnet_data::test_support::workspace_root().join("fixtures/model");
    if av2_model.join("config.json").is_file() {
        let err = fails(&predict_args(&val, &[&ft, &av2_model], &[], &out));
        assert!(err.contains("featurizes differently"), "{err}");
    } else {
        eprintln!("SKIPPED: no fixtures/model to check an ensemble of mismatched models");
    }
    assert!(!out.exists());

    let mut scores = Vec::new();
    for (model, extra) in [
        ("prophnet", vec!["--checkpoint", run_dir.to_str().unwrap()]),
        ("constant-velocity", vec![]),
        (
            "nearest-neighbor",
            vec!["--train-data", data.join("train").to_str().unwrap()],
        ),
    ] {
        let out = dir.path().join(format!("{model}.parquet"));
        let mut args = vec![
            "predict",
            val.to_str().unwrap(),
            "--model",
            model,
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ];
        args.extend(extra.iter().copied());
        let (_, stderr) = ok(&args);
        assert!(stderr.contains("data: AV1"), "{stderr}");
        let m = metrics(&val, &out);
        assert_eq!(m["count"], 6);
        for key in [
            "minADE_6",
            "minFDE_6",
            "MR_6",
            "brier_minFDE_6",
            "p_minFDE_6",
            "minFDE_1",
        ] {
            assert!(m[key].as_f64().unwrap().is_finite(), "{model} {key}: {m}");
        }
        scores.push(m["minFDE_6"].as_f64().unwrap());
    }
    // Six futures of nearby training histories beat a single straight line.
    assert!(
        scores[2] < scores[1],
        "NN {} vs CV {}",
        scores[2],
        scores[1]
    );

    // Without --checkpoint, AV1 input gets the shipped AV1 model.
    let (_, stderr) = ok(&["predict", val.to_str().unwrap(), "--quiet"]);
    assert!(
        stderr.contains("fixtures/model-av1") && stderr.contains("real Argoverse 1"),
        "{stderr}"
    );

    // Wrong model for the data: refused, naming both datasets; no output file.
    let out = dir.path().join("wrong.parquet");
    let synth_av2 = dir.path().join("av2");
    ok(&[
        "synth",
        "--out",
        synth_av2.to_str().unwrap(),
        "--scenes",
        "1",
    ]);
    let err = fails(&[
        "predict",
        synth_av2.to_str().unwrap(),
        "--checkpoint",
        run_dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        err.contains("made for AV1") && err.contains("the data is AV2"),
        "{err}"
    );
    assert!(!out.exists());
    let err = fails(&[
        "predict",
        val.to_str().unwrap(),
        "--model",
        "nearest-neighbor",
    ]);
    assert!(err.contains("--train-data"), "{err}");
}

#[test]
fn real_av1_samples_with_baselines() {
    let Some(files) = real_av1_sequences_or_skip("real_av1_samples_with_baselines") else {
        return;
    };
    let folder = files[0].parent().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (stdout, _) = ok(&["inspect", files[0].to_str().unwrap(), "--json"]);
    let value: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(value["dataset"], "av1");
    assert_eq!(value["current_step"], 19);
    let out = dir.path().join("cv.json");
    ok(&[
        "predict",
        folder.to_str().unwrap(),
        "--model",
        "constant-velocity",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    let m = metrics(folder, &out);
    assert_eq!(m["count"], files.len() as u64);
    // k = 1 and k = 6 agree for a single trajectory; p-minFDE adds −ln 1 = 0.
    assert_eq!(m["minFDE_1"], m["minFDE_6"]);
    assert_eq!(m["p_minFDE_6"], m["minFDE_6"]);
    assert!(m["minFDE_6"].as_f64().unwrap() > 0.1);
}

#[test]
fn reverse_av1_writes_backward_copies_and_never_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("av1");
    synth_av1(&data, "5", "5", "1");
    let train = data.join("train");
    let originals: Vec<_> = std::fs::read_dir(&train).unwrap().collect();
    let out = dir.path().join("reversed");
    let (_, stderr) = ok(&[
        "reverse-av1",
        train.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let expected = format!("wrote {} time-reversed sequences", originals.len());
    assert!(stderr.contains(&expected), "{stderr}");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), originals.len());
    // The copies are AV1 sequences: inspect reads one, with its new id.
    let first = std::fs::read_dir(&out)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let stem: u64 = first
        .file_stem()
        .unwrap()
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(stem >= 1_000_000, "{first:?}");
    ok(&["inspect", first.to_str().unwrap()]);
    // Again into the same folder: refused before anything is written.
    let before = std::fs::read(&first).unwrap();
    let err = fails(&[
        "reverse-av1",
        train.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(err.contains("already exists"), "{err}");
    assert_eq!(std::fs::read(&first).unwrap(), before);
    // A bad file among good ones: the error names it, and no copy is left behind.
    std::fs::write(train.join("77.csv"), "TIMESTAMP,TRACK_ID,X,Y\n1,a,2,3\n").unwrap();
    let out2 = dir.path().join("reversed2");
    let err = fails(&[
        "reverse-av1",
        train.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert!(
        err.contains("77.csv") && err.contains("OBJECT_TYPE"),
        "{err}"
    );
    assert_eq!(std::fs::read_dir(&out2).unwrap().count(), 0);
}
