//! The exported ONNX graph run by a runtime that is not ours (tract, pure Rust)
//! equals candle's forward pass within 1e-4: random small models of every exported
//! variant on random batches with padding, the shipped AV2 model on the real AV2
//! scenes and an AV1 member on the real AV1 sequences (padded to the exported
//! shapes); NMS on tract's outputs keeps the candidates `predict` keeps, and the
//! mode ranking after it orders them as `predict` does.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use prophnet_data::test_support::real_data::{real_av1_sequences_or_skip, real_av2_scenes_or_skip};
use prophnet_data::{featurize_scenario, load_scene, Batch, TargetSelection};
use prophnet_model::checkpoint::{load_model, named_tensors, safetensors_bytes};
use prophnet_model::config::{
    AnchorKind, FusionKind, ModelConfig, OutputDistribution, TrajectoryPrior,
};
use prophnet_model::{AgentPrediction, ProphNet};
use prophnet_onnx::inputs::{batch_inputs, random_batch};
use prophnet_onnx::{export, export_folder, input_specs, ExportSource};
use tract_onnx::prelude::*;

const TOLERANCE: f32 = 1e-4;

use prophnet_data::test_support::workspace_root as repo_root;

/// tract's outputs (trajectories, probabilities, scales, anchor endpoints), flat.
fn run_tract(onnx: &[u8], batch: &Batch, config: &ModelConfig) -> Vec<Vec<f32>> {
    let specs = input_specs(config);
    let tensors = batch_inputs(batch, config);
    let mut model = tract_onnx::onnx().model_for_read(&mut &onnx[..]).unwrap();
    let mut values: TVec<TValue> = tvec!();
    for (index, (spec, tensor)) in specs.iter().zip(&tensors).enumerate() {
        let dims = tensor.dims().to_vec();
        let flat = tensor.flatten_all().unwrap();
        let value = if spec.dtype == "int64" {
            let data: Vec<i64> = flat.to_dtype(DType::I64).unwrap().to_vec1::<i64>().unwrap();
            model = model
                .with_input_fact(index, i64::fact(&dims).into())
                .unwrap();
            tract_ndarray::ArrayD::from_shape_vec(dims, data)
                .unwrap()
                .into_tensor()
        } else {
            let data: Vec<f32> = flat.to_vec1::<f32>().unwrap();
            model = model
                .with_input_fact(index, f32::fact(&dims).into())
                .unwrap();
            tract_ndarray::ArrayD::from_shape_vec(dims, data)
                .unwrap()
                .into_tensor()
        };
        values.push(value.into_tvalue());
    }
    let runnable = model.into_optimized().unwrap().into_runnable().unwrap();
    let outputs = runnable.run(values).unwrap();
    outputs
        .iter()
        .map(|o| {
            o.to_plain_array_view::<f32>()
                .unwrap()
                .iter()
                .copied()
                .collect()
        })
        .collect()
}

/// candle's outputs in the exported layout.
fn run_candle(model: &ProphNet, batch: &Batch) -> Vec<Vec<f32>> {
    let output = model.forward_t(batch, false).unwrap();
    let n = model.config.num_hydra_heads as f64;
    let probabilities = (candle_nn::ops::softmax(&output.logits, 2).unwrap() / n).unwrap();
    [
        &output.means,
        &probabilities,
        &output.scales,
        &output.anchor_endpoints,
    ]
    .iter()
    .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
    .collect()
}

fn assert_close(what: &str, ours: &[Vec<f32>], theirs: &[Vec<f32>]) {
    let names = [
        "trajectories",
        "probabilities",
        "scales",
        "anchor_endpoints",
    ];
    let mut report = Vec::new();
    for ((name, a), b) in names.iter().zip(ours).zip(theirs) {
        assert_eq!(a.len(), b.len(), "{what}: {name} sizes");
        let diff = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(
            diff < TOLERANCE,
            "{what}: {name}: max |candle - tract| = {diff}"
        );
        report.push(format!("{name} {diff:.1e}"));
    }
    eprintln!("{what}: max |candle - tract|: {}", report.join(", "));
}

/// The ONNX bytes of `model` (its var map saved as a checkpoint is).
fn export_varmap(config: &ModelConfig, varmap: &VarMap, model: &ProphNet) -> Vec<u8> {
    let tensors = named_tensors(varmap, model.hydra_subsets()).unwrap();
    let weights = safetensors_bytes(&tensors).unwrap();
    export(&ExportSource {
        config_json: &serde_json::to_string(config).unwrap(),
        weights: &weights,
        coverage_json: None,
        origin: "test model".into(),
    })
    .unwrap()
}

/// Every variant the export writes out, with random (not near-identity) weights.
#[test]
fn tract_equals_candle_on_random_models_and_padded_batches() {
    let device = Device::Cpu;
    let mut variants = Vec::new();
    variants.push(("tiny", ModelConfig::tiny()));
    let mut smooth = ModelConfig::tiny();
    smooth.trajectory_basis = 4;
    smooth.trajectory_prior = TrajectoryPrior::ConstantVelocity;
    smooth.gmlp_depth = 2;
    smooth.cross_attention_layers = 2;
    variants.push(("smooth, cv prior, two blocks, two cross layers", smooth));
    let mut ablations = ModelConfig::tiny();
    ablations.fusion = FusionKind::Attention;
    ablations.anchors = AnchorKind::Points;
    ablations.output_distribution = OutputDistribution::Laplace;
    ablations.self_attention_layers = 1;
    variants.push(("attention fusion, anchor points, laplace", ablations));
    let mut map_free = ModelConfig::tiny();
    map_free.features.max_polylines = 0;
    map_free.features.dataset = prophnet_data::Dataset::Av1;
    map_free.num_hydra_heads = 1;
    map_free.num_proposals = map_free.num_modes;
    variants.push(("map-free, one head", map_free));
    for (name, config) in variants {
        let varmap = VarMap::new();
        let model = ProphNet::new(
            &config,
            None,
            VarBuilder::from_varmap(&varmap, DType::F32, &device),
        )
        .unwrap();
        for var in varmap.all_vars() {
            var.set(&Tensor::randn(0f32, 0.3, var.dims(), &device).unwrap())
                .unwrap();
        }
        let onnx = export_varmap(&config, &varmap, &model);
        for agents in [1, 5] {
            let batch = random_batch(&config, agents, &device).unwrap();
            assert_close(
                &format!("{name}, {agents} agents"),
                &run_candle(&model, &batch),
                &run_tract(&onnx, &batch, &config),
            );
        }
    }
}

/// A shipped model on real scenes: tract on the padded batch equals candle on it,
/// and NMS on tract's outputs gives what `predict` gives on the unpadded batch.
/// Returns how many agents' modes the config's mode ranking reordered.
fn check_real_scenes(test: &str, model_dir: &Path, scenes: &[PathBuf]) -> usize {
    let device = Device::Cpu;
    let model = load_model(model_dir, &device).unwrap();
    let onnx = export_folder(model_dir).unwrap();
    let config = model.config.clone();
    let selection = TargetSelection::for_training(&config.features);
    let mut samples = Vec::new();
    for scene in scenes {
        let (scenario, map) = load_scene(scene).unwrap();
        samples.extend(featurize_scenario(&scenario, &map, &selection, &config.features).unwrap());
    }
    let padded = Batch::collate_padded(&samples, &config.features, &device).unwrap();
    let tract = run_tract(&onnx, &padded, &config);
    assert_close(test, &run_candle(&model, &padded), &tract);
    let compact = Batch::collate(&samples, &config.features, &device).unwrap();
    let predicted = model.predict(&compact).unwrap();
    let (h, candidates) = (
        config.features.future_steps,
        config.num_hydra_heads * config.num_modes,
    );
    let velocities = prophnet_model::model::t0_velocities(&compact).unwrap();
    let mut reranked = 0;
    for (agent, expected) in predicted.iter().enumerate() {
        let mut from_onnx = AgentPrediction::from_candidates(
            &tract[0][agent * candidates * h * 2..(agent + 1) * candidates * h * 2],
            &tract[1][agent * candidates..(agent + 1) * candidates],
            h,
            config.num_modes,
            config.num_hydra_heads > 1,
            config.nms_threshold as f32,
        );
        let order = from_onnx.rank(config.mode_ranking, velocities[agent]);
        reranked += usize::from(order.iter().enumerate().any(|(i, &m)| i != m));
        for (a, b) in from_onnx.trajectories.iter().zip(&expected.trajectories) {
            for (p, q) in a.iter().zip(b) {
                let diff = (p[0] - q[0]).abs().max((p[1] - q[1]).abs());
                assert!(
                    diff < TOLERANCE,
                    "{test}: agent {agent}: a mode moved by {diff}"
                );
            }
        }
        for (p, q) in from_onnx.probabilities.iter().zip(&expected.probabilities) {
            assert!(
                (p - q).abs() < TOLERANCE,
                "{test}: agent {agent}: {p} vs {q}"
            );
        }
    }
    eprintln!(
        "{test}: {} agents from {} scenes agree ({reranked} reordered by the mode ranking)",
        samples.len(),
        scenes.len()
    );
    reranked
}

#[test]
fn tract_equals_candle_for_the_shipped_av2_model_on_the_real_scenes() {
    let test = "tract_equals_candle_for_the_shipped_av2_model_on_the_real_scenes";
    let Some(scenes) = real_av2_scenes_or_skip(test) else {
        return;
    };
    check_real_scenes(test, &repo_root().join("fixtures/model"), &scenes);
}

#[test]
fn tract_then_the_mode_ranking_equals_predict_for_a_ranked_model() {
    let test = "tract_then_the_mode_ranking_equals_predict_for_a_ranked_model";
    let Some(scenes) = real_av2_scenes_or_skip(test) else {
        return;
    };
    // The shipped model with `mode_ranking` set, in a folder of its own.
    let shipped = repo_root().join("fixtures/model");
    let folder = std::env::temp_dir().join(format!("prophnet-ranked-{}", std::process::id()));
    std::fs::create_dir_all(&folder).unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped.join("config.json")).unwrap())
            .unwrap();
    config["mode_ranking"] = serde_json::json!({"constant_velocity_prior": {"sigma": 4.0}});
    std::fs::write(folder.join("config.json"), config.to_string()).unwrap();
    std::fs::copy(
        shipped.join("model.safetensors"),
        folder.join("model.safetensors"),
    )
    .unwrap();
    let reranked = check_real_scenes(test, &folder, &scenes);
    std::fs::remove_dir_all(&folder).unwrap();
    assert!(reranked > 0, "σ = 4 m reordered no agent's modes");
}

#[test]
fn tract_equals_candle_for_an_av1_member_on_the_real_sequences() {
    let test = "tract_equals_candle_for_an_av1_member_on_the_real_sequences";
    let Some(sequences) = real_av1_sequences_or_skip(test) else {
        return;
    };
    let member = repo_root().join("fixtures/model-av1/members/a-smooth-ft");
    check_real_scenes(test, &member, &sequences);
}
