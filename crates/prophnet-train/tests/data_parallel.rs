//! Data-parallel training on the CPU with thread replicas ([`ThreadGroup`], the
//! stand-in for NCCL): N replicas with batch B train exactly as one process with
//! batch N·B — one step, and a whole run with its loader, augmentations, schedule
//! and checkpoints — and only rank 0 writes the run folder.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use prophnet_data::dataset::SplitDataset;
use prophnet_data::synth::{write_split, SynthConfig};
use prophnet_data::{Batch, TargetSelection};
use prophnet_model::{ModelConfig, ProphNet};
use prophnet_train::optimizer::Adam;
use prophnet_train::parallel::{shard_range, Collective, ThreadGroup, ThreadRank};
use prophnet_train::run::train_replica;
use prophnet_train::{train, train_step, train_step_synced, GradientSync, TrainConfig, TrainData};

fn tiny_without_dropout() -> ModelConfig {
    let mut config = ModelConfig::tiny();
    config.dropout = 0.0;
    config.features.include_scored_targets = true;
    config
}

fn split(dir: &Path, model: &ModelConfig) -> TrainData {
    write_split(&dir.join("train"), 6, 21, &SynthConfig::default(), &|| {}).unwrap();
    let train = SplitDataset::open(
        &dir.join("train"),
        model.features.clone(),
        TargetSelection::FocalAndScored,
        None,
    )
    .unwrap();
    TrainData {
        train: Arc::new(train),
        val: None,
        train_samples: None,
    }
}

/// The first 7 samples with a future, over the split's scenes (7 over 3 ranks:
/// uneven shares).
fn seven_samples(data: &TrainData) -> Vec<prophnet_data::AgentSample> {
    let mut samples = Vec::new();
    for scene in 0..data.train.len() {
        samples.extend(data.train.load_scene(scene).unwrap().0);
    }
    samples.retain(|s| s.has_future());
    samples.truncate(7);
    assert_eq!(samples.len(), 7);
    samples
}

/// Runs `replica` on `world` threads, one [`ThreadGroup`] rank each (a rank's handle
/// is dropped when its thread ends, which releases ranks waiting for it); results in
/// rank order. A rank's panic is the caller's panic.
fn on_ranks<T: Send>(world: usize, replica: impl Fn(&ThreadRank) -> T + Sync) -> Vec<T> {
    let replica = &replica;
    let results: Vec<std::thread::Result<T>> = std::thread::scope(|scope| {
        let handles: Vec<_> = ThreadGroup::ranks(world)
            .into_iter()
            .map(|rank| scope.spawn(move || replica(&rank)))
            .collect();
        handles.into_iter().map(|h| h.join()).collect()
    });
    results
        .into_iter()
        .map(|result| result.unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
        .collect()
}

/// `work` on another thread, failing the test if it has not finished in `seconds`
/// (a deadlock must fail a test, not hang it).
fn within<T: Send + 'static>(seconds: u64, work: impl FnOnce() -> T + Send + 'static) -> T {
    let (sender, receiver) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = sender.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)));
    });
    match receiver.recv_timeout(std::time::Duration::from_secs(seconds)) {
        Ok(Ok(value)) => value,
        Ok(Err(panic)) => std::panic::resume_unwind(panic),
        Err(_) => panic!("still running after {seconds} s: deadlocked"),
    }
}

fn parameters(varmap: &VarMap) -> HashMap<String, Vec<f32>> {
    varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(name, var)| (name.clone(), var.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

/// Whether a parameter cannot change the network's outputs: an attention key bias
/// adds q·b to every score of a query, which the softmax removes. Its gradient is
/// zero but for rounding, so it differs between any two summation orders, and Adam
/// scales that noise up to a full step; it is left out of the comparisons.
fn has_no_effect(name: &str) -> bool {
    name.ends_with("key.bias")
}

fn assert_close(label: &str, a: &HashMap<String, Vec<f32>>, b: &HashMap<String, Vec<f32>>) {
    assert_eq!(a.len(), b.len());
    let mut worst = 0f32;
    for (name, x) in a.iter().filter(|(name, _)| !has_no_effect(name)) {
        for (u, v) in x.iter().zip(&b[name]) {
            worst = worst.max((u - v).abs() / u.abs().max(v.abs()).max(1.0));
        }
    }
    assert!(worst < 2e-5, "{label}: relative max |Δ| = {worst}");
}

/// Per variable, the largest |Δ| of two gradient sets relative to the variable's
/// largest |gradient|; the worst variable's.
fn gradient_difference(
    vars: &[(String, candle_core::Var)],
    a: &candle_core::backprop::GradStore,
    b: &candle_core::backprop::GradStore,
) -> (String, f32) {
    let mut worst = (String::new(), 0f32);
    for (name, var) in vars.iter().filter(|(name, _)| !has_no_effect(name)) {
        let (Some(x), Some(y)) = (a.get(var.as_tensor()), b.get(var.as_tensor())) else {
            continue;
        };
        let scale = prophnet_model::compare::max_abs(y).unwrap();
        let diff = prophnet_model::compare::max_abs_diff(x, y).unwrap() / scale.max(1e-12);
        if diff > worst.1 {
            worst = (name.clone(), diff);
        }
    }
    worst
}

/// Replicas' summed, weighted gradients are the whole batch's gradients.
#[test]
fn reduced_gradients_are_the_whole_batch_gradients() {
    use prophnet_model::prophnet_loss;
    use prophnet_train::parallel::all_reduce_gradients;
    let config = tiny_without_dropout();
    let dir = tempfile::tempdir().unwrap();
    let data = split(dir.path(), &config);
    let samples = seven_samples(&data);
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    let vars = Adam::new(&varmap, 0.9, 0.999, 1e-8)
        .unwrap()
        .vars()
        .to_vec();
    let grads_of = |batch: &Batch| {
        let output = model.forward_t(batch, true).unwrap();
        prophnet_loss(&output, batch, &config)
            .unwrap()
            .total
            .backward()
            .unwrap()
    };
    let whole = grads_of(&Batch::collate(&samples, &config.features, &Device::Cpu).unwrap());
    let world = 3;
    let reduced = on_ranks(world, |rank| {
        let mine = &samples[shard_range(samples.len(), rank.rank(), world)];
        let batch = Batch::collate(mine, &config.features, &Device::Cpu).unwrap();
        let mut grads = grads_of(&batch);
        let weight = mine.len() as f64 / samples.len() as f64;
        let (_, check) = all_reduce_gradients(rank, &vars, &mut grads, weight, &[], 1.0).unwrap();
        assert_eq!(check, world as f32, "the check value is summed unweighted");
        grads
    });
    for (rank, grads) in reduced.iter().enumerate() {
        let (name, diff) = gradient_difference(&vars, grads, &whole);
        assert!(
            diff < 1e-4,
            "rank {rank}: {name}: relative max |Δ| = {diff}"
        );
    }
}

/// One step: replicas on their shards (uneven: 7 samples over 3 ranks) apply the
/// update of the whole batch, and report its loss.
#[test]
fn replicas_apply_the_update_of_the_whole_batch() {
    let config = tiny_without_dropout();
    let dir = tempfile::tempdir().unwrap();
    let data = split(dir.path(), &config);
    let samples = seven_samples(&data);

    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    let mut optimizer = Adam::new(&varmap, 0.9, 0.999, 1e-8).unwrap();
    let whole = Batch::collate(&samples, &config.features, &Device::Cpu).unwrap();
    let alone = train_step(&model, &mut optimizer, &whole, 1e-3, 5.0).unwrap();
    let expected = parameters(&varmap);

    let world = 3;
    let results = on_ranks(world, |rank| {
        let varmap = VarMap::new();
        let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
        let mut optimizer = Adam::new(&varmap, 0.9, 0.999, 1e-8).unwrap();
        let mine = &samples[shard_range(samples.len(), rank.rank(), world)];
        let batch = Batch::collate(mine, &config.features, &Device::Cpu).unwrap();
        let sync = GradientSync {
            collective: rank,
            weight: mine.len() as f64 / samples.len() as f64,
            signature: 7,
        };
        let stats =
            train_step_synced(&model, &mut optimizer, &batch, 1e-3, 5.0, Some(sync)).unwrap();
        (stats, parameters(&varmap))
    });
    for (rank, (stats, params)) in results.iter().enumerate() {
        assert!(
            (stats.loss - alone.loss).abs() < 1e-5 * alone.loss.abs().max(1.0),
            "rank {rank}: loss {} vs {}",
            stats.loss,
            alone.loss
        );
        assert!((stats.grad_norm - alone.grad_norm).abs() < 1e-4 * alone.grad_norm.max(1.0));
        assert_close(&format!("rank {rank} after one step"), params, &expected);
    }
}

/// A whole run: 2 replicas × batch 4 against one process × batch 8, with element
/// dropping and mirroring on (the augmentations are drawn per global batch, so
/// they agree), a learning-rate schedule, a time limit watched by rank 0 and a
/// checkpoint every 3 steps. Same weights at the end; the other rank wrote nothing.
#[test]
fn a_replicated_run_trains_as_one_process_with_the_whole_batch() {
    let config = tiny_without_dropout();
    let dir = tempfile::tempdir().unwrap();
    let data = split(dir.path(), &config);
    let mut train_config = TrainConfig {
        epochs: 2,
        batch_size: 8,
        lr: 2e-3,
        checkpoint_every: 3,
        max_seconds: Some(3600.0),
        element_drop_prob: 0.2,
        mirror_prob: 0.5,
        loader_chunk: 3,
        ..TrainConfig::default()
    };
    let single_dir = dir.path().join("single");
    let single = train(
        &data,
        &config,
        &train_config,
        &single_dir,
        false,
        &Device::Cpu,
        false,
    )
    .unwrap();
    assert!(single.state.global_step >= 4, "{:?}", single.state);

    train_config.batch_size = 4;
    let parallel_dir = dir.path().join("parallel");
    let world = 2;
    let summaries = on_ranks(world, |rank| {
        train_replica(
            &data,
            &config,
            &train_config,
            &parallel_dir,
            false,
            &Device::Cpu,
            false,
            Some(rank as &dyn Collective),
        )
        .unwrap()
    });
    for summary in &summaries {
        assert_eq!(summary.state.global_step, single.state.global_step);
        assert_eq!(summary.state.samples_seen, single.state.samples_seen);
    }
    let load = |run: &Path| -> HashMap<String, Vec<f32>> {
        candle_core::safetensors::load(run.join("model.safetensors"), &Device::Cpu)
            .unwrap()
            .into_iter()
            .filter(|(name, _)| name != "hydra.subsets")
            .map(|(name, t): (String, Tensor)| (name, t.flatten_all().unwrap().to_vec1().unwrap()))
            .collect()
    };
    assert_close("final weights", &load(&parallel_dir), &load(&single_dir));
    let lines = |run: &Path| {
        std::fs::read_to_string(run.join("train_log.jsonl"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(
        lines(&parallel_dir),
        single.state.global_step,
        "one log line per step, from rank 0 only"
    );
    // A batch index counts global batches: the run resumes on 2 replicas only.
    let err = train(
        &data,
        &config,
        &train_config,
        &parallel_dir,
        true,
        &Device::Cpu,
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("trained on 2 replica(s)"), "{err}");
}

/// A rank that fails (here: before its first collective) or panics releases the
/// others with an error naming it; the harness reports it instead of hanging.
#[test]
fn a_failing_replica_stops_the_others_instead_of_hanging() {
    let errors: Vec<String> = within(60, || {
        on_ranks(3, |rank| {
            if rank.rank() == 1 {
                return "rank 1 failed on its own".to_string();
            }
            let values = Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap();
            rank.all_reduce_sum(&values)
                .map(|_| "a sum without rank 1".to_string())
                .unwrap_or_else(|e| e.to_string())
        })
    });
    for (rank, error) in errors.iter().enumerate().filter(|(r, _)| *r != 1) {
        assert!(
            error.contains("rank 1 left the group"),
            "rank {rank}: {error}"
        );
    }
    let panicked = within(60, || {
        std::panic::catch_unwind(|| {
            on_ranks(2, |rank| {
                if rank.rank() == 0 {
                    panic!("rank 0 broke");
                }
                let values = Tensor::new(&[1f32], &Device::Cpu).unwrap();
                rank.all_reduce_sum(&values).map(|_| ())
            })
        })
    });
    assert!(panicked.is_err(), "the harness re-raises a rank's panic");
}

/// A scene that fails to load on one replica only (its copy of the file is broken)
/// changes that replica's global batches: every replica stops at that step with
/// the same clear error instead of applying a wrong update or falling out of step.
#[test]
fn replicas_that_load_different_batches_stop_together() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_without_dropout();
    let data = split(dir.path(), &model);
    // Rank 1 reads its own copy of the split, with one scene broken.
    let copy = dir.path().join("copy");
    let train_dir = dir.path().join("train");
    for entry in std::fs::read_dir(&train_dir).unwrap() {
        let scene = entry.unwrap().path();
        let target = copy.join("train").join(scene.file_name().unwrap());
        std::fs::create_dir_all(&target).unwrap();
        for file in std::fs::read_dir(&scene).unwrap() {
            let file = file.unwrap().path();
            std::fs::copy(&file, target.join(file.file_name().unwrap())).unwrap();
        }
    }
    let broken = SplitDataset::open(
        &copy.join("train"),
        model.features.clone(),
        TargetSelection::FocalAndScored,
        None,
    )
    .unwrap();
    std::fs::write(&broken.scenes()[2].scenario, b"not a parquet file any more").unwrap();
    let broken = TrainData {
        train: Arc::new(broken),
        val: None,
        train_samples: None,
    };
    let config = TrainConfig {
        epochs: 1,
        batch_size: 4,
        max_steps: Some(4),
        checkpoint_every: 0,
        loader_chunk: 6,
        ..TrainConfig::default()
    };
    let results: Vec<String> = within(120, move || {
        on_ranks(2, |rank| {
            let data = if rank.rank() == 1 { &broken } else { &data };
            let run_dir = dir.path().join(format!("run-{}", rank.rank()));
            match train_replica(
                data,
                &model,
                &config,
                &run_dir,
                false,
                &Device::Cpu,
                false,
                Some(rank),
            ) {
                Ok(summary) => format!("trained {} steps", summary.state.global_step),
                Err(error) => error.to_string(),
            }
        })
    });
    for (rank, outcome) in results.iter().enumerate() {
        assert!(
            outcome.contains("disagree on this step's global batch"),
            "rank {rank}: {outcome}"
        );
    }
}
