//! A tiny end-to-end run: the loss falls, checkpoints are written and reload, and a
//! killed-then-resumed run reaches the same step and the same weights.

use std::sync::Arc;

use candle_core::Device;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::skip::{OnBadScene, SkipLog};
use prophnet_data::synth::{write_split, SynthConfig};
use prophnet_data::TargetSelection;
use prophnet_model::checkpoint::load_model;
use prophnet_model::ModelConfig;
use prophnet_train::{train, LrSchedule, TrainConfig, TrainData};

fn setup() -> (tempfile::TempDir, TrainData, ModelConfig, TrainConfig) {
    let dir = tempfile::tempdir().unwrap();
    let mut model = ModelConfig::tiny();
    model.features.include_scored_targets = true;
    write_split(
        &dir.path().join("train"),
        8,
        5,
        &SynthConfig::default(),
        &|| {},
    )
    .unwrap();
    write_split(
        &dir.path().join("val"),
        3,
        500,
        &SynthConfig::default(),
        &|| {},
    )
    .unwrap();
    let cache = dir.path().join("cache");
    let train_set = SplitDataset::open(
        &dir.path().join("train"),
        model.features.clone(),
        TargetSelection::FocalAndScored,
        Some(&cache),
    )
    .unwrap();
    let mut val_set = SplitDataset::open(
        &dir.path().join("val"),
        model.features.clone(),
        TargetSelection::Focal,
        Some(&cache),
    )
    .unwrap();
    val_set
        .build_cache(&|_| {}, OnBadScene::Fail, &mut SkipLog::default())
        .unwrap();
    let config = TrainConfig {
        epochs: 100,
        batch_size: 8,
        lr: 3e-3,
        schedule: LrSchedule::Step {
            drop_epoch: 50,
            factor: 0.1,
        },
        max_steps: Some(24),
        checkpoint_every: 4,
        loader_chunk: 4,
        ..TrainConfig::default()
    };
    (
        dir,
        TrainData {
            train: Arc::new(train_set),
            val: Some(Arc::new(val_set)),
            train_samples: None,
        },
        model,
        config,
    )
}

/// The latest complete checkpoint folder of a run (`checkpoint.json` names it).
fn latest_checkpoint(run: &std::path::Path) -> std::path::PathBuf {
    let pointer = prophnet_train::checkpoint::read_pointer(run)
        .unwrap()
        .unwrap();
    run.join(pointer.folder)
}

fn losses(run: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(run.join("train_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]
                .as_f64()
                .unwrap()
        })
        .collect()
}

#[test]
fn train_checkpoint_resume() {
    let (dir, data, model, config) = setup();
    let full = dir.path().join("full");
    let summary = train(&data, &model, &config, &full, false, &Device::Cpu, false).unwrap();
    assert_eq!(summary.state.global_step, 24);
    let l = losses(&full);
    assert_eq!(l.len(), 24);
    let head: f64 = l[..4].iter().sum::<f64>() / 4.0;
    let tail: f64 = l[20..].iter().sum::<f64>() / 4.0;
    assert!(tail < head * 0.8, "loss did not fall: {head} → {tail}");
    for file in [
        "config.json",
        "model.safetensors",
        "trainer_state.json",
        "checkpoint.json",
        "best/model.safetensors",
        "val_log.jsonl",
        "training_coverage.json",
        "best/training_coverage.json",
    ] {
        assert!(full.join(file).is_file(), "{file} missing");
    }
    let latest = latest_checkpoint(&full);
    for file in [
        "config.json",
        "model.safetensors",
        "optimizer.safetensors",
        "trainer_state.json",
        "manifest.json",
    ] {
        assert!(latest.join(file).is_file(), "checkpoint {file} missing");
    }
    load_model(&full, &Device::Cpu).unwrap();
    // What predict checks its input against: every training target counted.
    let coverage: prophnet_data::TrainingCoverage = serde_json::from_str(
        &std::fs::read_to_string(full.join("training_coverage.json")).unwrap(),
    )
    .unwrap();
    assert!(
        coverage.samples > 0 && coverage.max_speed > 0.0,
        "{coverage:?}"
    );
    assert_eq!(
        coverage.target_types.values().sum::<u64>(),
        coverage.samples
    );

    // "Kill" after 10 steps (the last checkpoint is at step 8), then resume.
    let split = dir.path().join("split");
    let mut first = config.clone();
    first.max_steps = Some(10);
    train(&data, &model, &first, &split, false, &Device::Cpu, false).unwrap();
    // Simulate the crash: roll the state back to the step-8 checkpoint by rerunning
    // from a copy made at that point is not possible here, so resume from step 10.
    let err = train(&data, &model, &config, &split, false, &Device::Cpu, false)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("--resume"), "{err}");
    let la = losses(&full);
    let resumed = train(&data, &model, &config, &split, true, &Device::Cpu, false).unwrap();
    assert_eq!(resumed.state.global_step, summary.state.global_step);
    let lb = losses(&split);
    assert_eq!(lb.len(), 24);
    assert_eq!(la, lb, "the resumed run's losses differ");
    let a = std::fs::read(full.join("model.safetensors")).unwrap();
    let b = std::fs::read(split.join("model.safetensors")).unwrap();
    let (ta, tb) = (
        candle_core::safetensors::load_buffer(&a, &Device::Cpu).unwrap(),
        candle_core::safetensors::load_buffer(&b, &Device::Cpu).unwrap(),
    );
    for (name, x) in &ta {
        let diff = prophnet_model::compare::max_abs_diff(x, &tb[name]).unwrap();
        assert!(diff < 1e-4, "{name} differs by {diff} after resume");
    }
}

/// With the weight average and the rotation augmentation on: validation reports the
/// averaged weights, `weight_average.safetensors` is written, and a run stopped after
/// 10 steps and resumed ends exactly where the uninterrupted run ends (losses,
/// validation metrics, average).
#[test]
fn the_weight_average_and_rotation_resume_exactly() {
    let (dir, data, model, mut config) = setup();
    config.ema_decay = 0.9;
    config.rotation_jitter_deg = 10.0;
    config.max_steps = Some(16);
    let full = dir.path().join("full");
    train(&data, &model, &config, &full, false, &Device::Cpu, false).unwrap();
    assert!(latest_checkpoint(&full)
        .join("weight_average.safetensors")
        .is_file());
    let split = dir.path().join("split");
    let mut first = config.clone();
    first.max_steps = Some(10);
    train(&data, &model, &first, &split, false, &Device::Cpu, false).unwrap();
    train(&data, &model, &config, &split, true, &Device::Cpu, false).unwrap();
    assert_eq!(
        losses(&full),
        losses(&split),
        "the resumed run's losses differ"
    );
    let last_val = |run: &std::path::Path| {
        let text = std::fs::read_to_string(run.join("val_log.jsonl")).unwrap();
        let line = text.lines().last().unwrap().to_string();
        serde_json::from_str::<serde_json::Value>(&line).unwrap()
    };
    let (a, b) = (last_val(&full), last_val(&split));
    assert_eq!(a["step"], 16);
    let close = |key: &str| (a[key].as_f64().unwrap() - b[key].as_f64().unwrap()).abs() < 1e-3;
    assert!(close("minFDE_6") && close("brier_minFDE_6"), "{a} vs {b}");
    let average = |run: &std::path::Path| {
        candle_core::safetensors::load(
            latest_checkpoint(run).join("weight_average.safetensors"),
            &Device::Cpu,
        )
        .unwrap()
    };
    let (ta, tb) = (average(&full), average(&split));
    let updates = |t: &std::collections::HashMap<String, candle_core::Tensor>| {
        t["updates"].to_vec1::<u32>().unwrap()
    };
    assert_eq!(updates(&ta), [16]);
    assert_eq!(updates(&ta), updates(&tb));
    for (name, x) in ta.iter().filter(|(name, _)| name.starts_with("avg.")) {
        let diff = prophnet_model::compare::max_abs_diff(x, &tb[name]).unwrap();
        assert!(diff < 1e-4, "{name} differs by {diff} after resume");
    }
    // The live weights (run folder) are not the averaged ones (what best/ holds).
    let live =
        candle_core::safetensors::load(full.join("model.safetensors"), &Device::Cpu).unwrap();
    let moved = ta
        .iter()
        .filter_map(|(name, avg)| name.strip_prefix("avg.").map(|n| (n, avg)))
        .any(|(name, avg)| prophnet_model::compare::max_abs_diff(avg, &live[name]).unwrap() > 1e-6);
    assert!(moved, "the average equals the live weights");
}

#[test]
fn non_finite_gradients_never_reach_the_weights() {
    use candle_nn::VarMap;
    use prophnet_data::Batch;
    use prophnet_model::ProphNet;
    use prophnet_train::optimizer::Adam;
    let (_dir, data, model_config, _) = setup();
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&model_config, &varmap, &Device::Cpu).unwrap();
    // Huge mode-logit weights: the loss stays finite (cross-entropy grows linearly)
    // but the gradients behind them overflow f32 when squared and summed.
    for (name, var) in varmap.data().lock().unwrap().iter() {
        if name.contains("logit") && name.ends_with("weight") {
            var.set(&(var.as_tensor() * 1e18).unwrap()).unwrap();
        }
    }
    let samples = data.train.load_scene(0).unwrap().0;
    let batch = Batch::collate(&samples, &model_config.features, &Device::Cpu).unwrap();
    let before: Vec<Vec<f32>> = varmap
        .all_vars()
        .iter()
        .map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    let mut optimizer = Adam::new(&varmap, 0.9, 0.999, 1e-8).unwrap();
    let err = prophnet_train::train_step(&model, &mut optimizer, &batch, 1e-3, 0.0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("gradient norm"), "{err}");
    let after: Vec<Vec<f32>> = varmap
        .all_vars()
        .iter()
        .map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    assert_eq!(before, after, "the weights were updated");
}

/// A scene that breaks after the run started (here: its parquet deleted, no cache)
/// is skipped by the epoch loader with a warning; the epoch goes on.
#[test]
fn the_loader_skips_a_scene_that_breaks_mid_run() {
    use prophnet_train::loader::{spawn_epoch, EpochPlan};
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("train");
    write_split(&split, 6, 300, &SynthConfig::default(), &|| {}).unwrap();
    let model = ModelConfig::tiny();
    let dataset =
        SplitDataset::open(&split, model.features.clone(), TargetSelection::Focal, None).unwrap();
    std::fs::remove_file(&dataset.scenes()[2].scenario).unwrap();
    let plan = EpochPlan {
        mirror_prob: 0.0,
        static_target_keep: 1.0,
        rotation_jitter_deg: 0.0,
        epoch: 0,
        batch_size: 2,
        drop_prob: 0.0,
        seed: 1,
        skip_batches: 0,
        chunk: 3,
        queue_depth: 2,
        shard: None,
    };
    let loader = spawn_epoch(Arc::new(dataset), plan);
    let mut agents = 0;
    for item in loader.batches.iter() {
        agents += item.unwrap().batch.num_agents();
    }
    assert_eq!(agents, 5, "five of the six focal samples");
}

/// Copies a folder tree.
fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// A checkpoint cut at any point — the new checkpoint's files half written, its
/// folder complete but not pointed at, the run folder's top-level weights already
/// the new ones (the torn folder older code could leave: step-10 weights beside a
/// step-5 optimizer and state) — resumes into exactly the uninterrupted run; a
/// checkpoint whose files were mixed by hand is refused, naming the file.
#[test]
fn a_torn_checkpoint_resumes_exactly_or_is_refused() {
    use prophnet_train::checkpoint::{read_pointer, CHECKPOINTS_DIR, MANIFEST_FILE};
    let (dir, data, model, mut config) = setup();
    config.checkpoint_every = 5;
    config.max_steps = Some(10);
    let full = dir.path().join("full");
    train(&data, &model, &config, &full, false, &Device::Cpu, false).unwrap();
    let expected = std::fs::read(full.join("model.safetensors")).unwrap();
    // The run stopped at step 5 with a complete checkpoint, and the same run
    // continued to step 10 (whose checkpoint supplies the pieces that "landed").
    let mut five = config.clone();
    five.max_steps = Some(5);
    let snapshot = dir.path().join("step5");
    train(&data, &model, &five, &snapshot, false, &Device::Cpu, false).unwrap();
    let continued = dir.path().join("step10");
    copy_tree(&snapshot, &continued);
    train(
        &data,
        &model,
        &config,
        &continued,
        true,
        &Device::Cpu,
        false,
    )
    .unwrap();
    let new_checkpoint = latest_checkpoint(&continued);
    let pointer = read_pointer(&snapshot).unwrap().unwrap();
    let next_name = format!("{:06}", pointer.number + 1);
    type Tear<'a> = Box<dyn Fn(&std::path::Path) + 'a>;
    let landed_folder = new_checkpoint.clone();
    let tears: Vec<(&str, Tear<'_>)> = vec![
        (
            "killed while writing the new checkpoint folder",
            Box::new(|run: &std::path::Path| {
                let partial = run.join(CHECKPOINTS_DIR).join(".000009.tmp4242");
                std::fs::create_dir_all(&partial).unwrap();
                std::fs::copy(
                    new_checkpoint.join("model.safetensors"),
                    partial.join("model.safetensors"),
                )
                .unwrap();
            }),
        ),
        (
            "killed after the new folder landed, before the pointer moved",
            Box::new(move |run: &std::path::Path| {
                copy_tree(&landed_folder, &run.join(CHECKPOINTS_DIR).join(&next_name));
            }),
        ),
        (
            "step-10 weights at the top of a step-5 run folder",
            Box::new(|run: &std::path::Path| {
                let landed = latest_checkpoint(&continued);
                std::fs::remove_file(run.join("model.safetensors")).unwrap();
                std::fs::copy(
                    landed.join("model.safetensors"),
                    run.join("model.safetensors"),
                )
                .unwrap();
            }),
        ),
    ];
    for (i, (what, tear)) in tears.iter().enumerate() {
        let run = dir.path().join(format!("torn-{i}"));
        copy_tree(&snapshot, &run);
        tear(&run);
        train(&data, &model, &config, &run, true, &Device::Cpu, false)
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(
            std::fs::read(run.join("model.safetensors")).unwrap() == expected,
            "{what}: the resumed run's weights differ from the uninterrupted run's"
        );
    }
    // Mixed by hand: the step-5 checkpoint with the step-10 optimizer state.
    let mixed = dir.path().join("mixed");
    copy_tree(&snapshot, &mixed);
    let old_checkpoint = latest_checkpoint(&mixed);
    std::fs::copy(
        latest_checkpoint(&continued).join("optimizer.safetensors"),
        old_checkpoint.join("optimizer.safetensors"),
    )
    .unwrap();
    let error = train(&data, &model, &config, &mixed, true, &Device::Cpu, false)
        .expect_err("a mixed checkpoint is refused")
        .to_string();
    assert!(
        error.contains("optimizer.safetensors") && error.contains("does not belong"),
        "{error}"
    );
    // A manifest whose step is not the pointer's.
    let edited = dir.path().join("edited");
    copy_tree(&snapshot, &edited);
    let manifest = latest_checkpoint(&edited).join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, text.replace("\"step\": 5", "\"step\": 9")).unwrap();
    let error = train(&data, &model, &config, &edited, true, &Device::Cpu, false)
        .expect_err("an edited manifest is refused")
        .to_string();
    assert!(
        error.contains("step 9") && error.contains("step 5"),
        "{error}"
    );
}

/// The same seed, data, thread count and binary give bit-identical weights — with
/// dropout on too (its masks come from the training seed, the step and the replica,
/// not from a random source), and across a stop and resume. Another seed gives
/// other weights, so the masks are really drawn.
#[test]
fn the_same_seed_gives_the_same_weights_with_dropout_on() {
    let (dir, data, mut model, mut config) = setup();
    model.dropout = 0.2;
    config.max_steps = Some(8);
    config.checkpoint_every = 0;
    let weights = |name: &str, config: &TrainConfig, resume: bool| -> Vec<u8> {
        let run = dir.path().join(name);
        train(&data, &model, config, &run, resume, &Device::Cpu, false).unwrap();
        std::fs::read(run.join("model.safetensors")).unwrap()
    };
    let first = weights("a", &config, false);
    assert!(
        first == weights("b", &config, false),
        "the same seed gave other weights"
    );
    let mut stopped = config.clone();
    stopped.max_steps = Some(3);
    weights("c", &stopped, false);
    assert!(
        first == weights("c", &config, true),
        "a stopped and resumed run with dropout differs from the uninterrupted one"
    );
    let mut other = config.clone();
    other.seed = 99;
    assert!(
        first != weights("d", &other, false),
        "another seed, the same weights"
    );
}
