//! The network on a tiny config: shapes, orthogonal queries, masking, gradients,
//! overfitting, save/load round trip, FLOPs.

use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarMap;
use prophnet_data::synth::{generate_scene, SynthConfig};
use prophnet_data::{featurize_scenario, AgentSample, Batch, TargetSelection};
use prophnet_model::checkpoint::{load_model, save_model};
use prophnet_model::flops::{flops_per_agent, parameter_count, Shapes};
use prophnet_model::{prophnet_loss, ModelConfig, ProphNet};

fn samples(config: &ModelConfig, scenes: u64) -> Vec<AgentSample> {
    let mut features = config.features.clone();
    features.include_scored_targets = true;
    (0..scenes)
        .flat_map(|seed| {
            let scene = generate_scene(seed, &SynthConfig::default());
            // The tiny config uses T = 10, H = 12: cut the synthetic 110 steps to fit.
            let mut scenario = scene.scenario;
            let keep = features.history_steps + features.future_steps;
            let offset = 50 - features.history_steps;
            for track in &mut scenario.tracks {
                track
                    .states
                    .retain(|s| s.timestep >= offset && s.timestep < offset + keep);
                track.states.iter_mut().for_each(|s| s.timestep -= offset);
            }
            featurize_scenario(
                &scenario,
                &scene.map,
                &TargetSelection::FocalAndScored,
                &features,
            )
            .unwrap()
        })
        .collect()
}

fn tiny() -> (ModelConfig, VarMap, ProphNet) {
    let config = ModelConfig::tiny();
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    (config, varmap, model)
}

#[test]
fn shapes_at_every_stage() {
    let (config, _varmap, model) = tiny();
    let batch = Batch::collate(&samples(&config, 2), &config.features, &Device::Cpu).unwrap();
    let a = batch.num_agents();
    let (_, b, _, _) = batch.neighbors.dims4().unwrap();
    let (_, l, _, _) = batch.polylines.dims4().unwrap();
    let (history, scene, mask) = model.encode(&batch, false).unwrap();
    assert_eq!(history.dims(), &[a, 10, 16]);
    assert_eq!(scene.dims(), &[a, 1 + b + l, 16]);
    assert_eq!(mask.dims(), &[a, 1 + b + l]);
    let out = model.forward_t(&batch, false).unwrap();
    assert_eq!(out.proposals.dims(), &[a, 4, 16]);
    assert_eq!(out.anchors.dims(), &[a, 4, 16]);
    assert_eq!(out.anchor_endpoints.dims(), &[a, 4, 2]);
    assert_eq!(out.means.dims(), &[a, 2, 2, 12, 2]);
    assert_eq!(out.scales.dims(), &[a, 2, 2, 12, 3]);
    assert_eq!(out.logits.dims(), &[a, 2, 2]);
    let predictions = model.predict(&batch).unwrap();
    assert_eq!(predictions.len(), a);
    for p in &predictions {
        assert_eq!(p.trajectories.len(), 2);
        assert_eq!(p.trajectories[0].len(), 12);
        assert!((p.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

#[test]
fn proposal_queries_start_orthonormal() {
    let mut config = ModelConfig::paper();
    config.d_model = 64;
    config.gmlp_ffn = 64;
    // `ProphNet::new` on a fresh var map (each layer initialises itself; it used to
    // give K identical all-zero queries) and `new_trainable` give the same model.
    let varmap = VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = ProphNet::new(&config, None, vb).unwrap();
    let q = model.proposal_queries();
    let gram = q.matmul(&q.t().unwrap()).unwrap().to_vec2::<f32>().unwrap();
    for (i, row) in gram.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            let expected = if i == j { 1.0 } else { 0.0 };
            assert!((v - expected).abs() < 1e-4, "QQᵀ[{i}][{j}] = {v}");
        }
    }
    let again = VarMap::new();
    ProphNet::new_trainable(&config, &again, &Device::Cpu).unwrap();
    let (a, b) = (varmap.data().lock().unwrap(), again.data().lock().unwrap());
    assert_eq!(a.len(), b.len());
    for (name, var) in a.iter() {
        let other = b[name].as_tensor();
        let diff = prophnet_model::compare::max_abs_diff(var.as_tensor(), other).unwrap();
        assert_eq!(diff, 0.0, "{name} differs between two models of one seed");
    }
    // Another seed, another model.
    let mut reseeded = config.clone();
    reseeded.init_seed ^= 1;
    let third = VarMap::new();
    ProphNet::new_trainable(&reseeded, &third, &Device::Cpu).unwrap();
    let name = "hydra.heads.0.hidden.weight";
    let diff = prophnet_model::compare::max_abs_diff(
        a[name].as_tensor(),
        third.data().lock().unwrap()[name].as_tensor(),
    )
    .unwrap();
    assert!(diff > 0.0);
}

fn outputs(model: &ProphNet, batch: &Batch) -> Vec<f32> {
    let out = model.forward_t(batch, false).unwrap();
    let mut all = out.means.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    all.extend(out.logits.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    all.extend(
        out.anchor_endpoints
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
    );
    all.extend(out.scales.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    all
}

/// Replaces values where `mask` (broadcast over trailing dims) is 0 with noise.
fn scramble(values: &Tensor, mask: &Tensor) -> Tensor {
    let noise = (Tensor::randn(0f32, 50.0, values.shape(), &Device::Cpu).unwrap() + 7.0).unwrap();
    let mut m = mask.clone();
    while m.rank() < values.rank() {
        m = m.unsqueeze(D::Minus1).unwrap();
    }
    let m = m.broadcast_as(values.shape()).unwrap();
    m.where_cond(values, &noise).unwrap_or_else(|_| {
        let keep = m.to_dtype(DType::F32).unwrap();
        ((values * &keep).unwrap() + (noise * (1.0 - keep).unwrap()).unwrap()).unwrap()
    })
}

#[test]
fn padding_never_changes_outputs() {
    let (config, _varmap, model) = tiny();
    let mut all = samples(&config, 3);
    // Make padding certain: one agent with few neighbours/polylines and missing steps.
    all[0].history_mask[0] = 0;
    all[0].history_mask[1] = 0;
    // Keep one neighbour and two polylines (`retain_elements(&[true], &[true, true])`
    // kept everything: indices past the slices default to kept).
    let keep_neighbors: Vec<bool> = (0..all[0].num_neighbors()).map(|i| i < 1).collect();
    let keep_polylines: Vec<bool> = (0..all[0].num_polylines()).map(|i| i < 2).collect();
    all[0].retain_elements(&keep_neighbors, &keep_polylines);
    assert_eq!((all[0].num_neighbors(), all[0].num_polylines()), (1, 2));
    let batch = Batch::collate(&all, &config.features, &Device::Cpu).unwrap();
    let (_, b, _, _) = batch.neighbors.dims4().unwrap();
    let (_, l, _, _) = batch.polylines.dims4().unwrap();
    assert!(
        b > 1 && l > 2,
        "the batch must pad agent 0 (B = {b}, L = {l})"
    );
    let reference = outputs(&model, &batch);
    let mut changed = batch.clone();
    changed.history = scramble(
        &batch.history,
        &batch.history_mask.to_dtype(DType::U8).unwrap(),
    );
    changed.neighbors = scramble(
        &batch.neighbors,
        &batch.neighbor_mask.to_dtype(DType::U8).unwrap(),
    );
    changed.polylines = scramble(
        &batch.polylines,
        &batch.polyline_valid.to_dtype(DType::U8).unwrap(),
    );
    assert_ne!(
        changed.history.to_vec3::<f32>().unwrap(),
        batch.history.to_vec3::<f32>().unwrap()
    );
    let after = outputs(&model, &changed);
    let max_diff = reference
        .iter()
        .zip(&after)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        max_diff < 1e-4,
        "padding leaked into the outputs: {max_diff}"
    );
    // And a real value does change them (the test can fail).
    let mut real = batch.clone();
    real.history = (&batch.history + 1.0).unwrap();
    let moved = outputs(&model, &real);
    assert!(reference
        .iter()
        .zip(&moved)
        .any(|(a, b)| (a - b).abs() > 1e-3));
}

/// The parameters of `varmap` whose gradient is absent or zero.
fn parameters_without_gradient(
    varmap: &VarMap,
    grads: &candle_core::backprop::GradStore,
) -> Vec<String> {
    let data = varmap.data().lock().unwrap();
    data.iter()
        .filter(|(_, var)| {
            grads.get(var.as_tensor()).map_or(0.0, |g| {
                g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            }) == 0.0
        })
        .map(|(name, _)| name.clone())
        .collect()
}

#[test]
fn every_parameter_gets_a_gradient() {
    let (config, varmap, model) = tiny();
    let batch = Batch::collate(&samples(&config, 3), &config.features, &Device::Cpu).unwrap();
    let out = model.forward_t(&batch, true).unwrap();
    let loss = prophnet_loss(&out, &batch, &config).unwrap();
    let grads = loss.total.backward().unwrap();
    let missing = parameters_without_gradient(&varmap, &grads);
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    // Every proposal query row reaches a head: each row's gradient is non-zero,
    // at the paper's K = 12, M = 6, N = 3 with the default seed too.
    for config in [config, {
        let mut paper = ModelConfig::tiny();
        paper.num_proposals = 12;
        paper.num_modes = 6;
        paper.num_hydra_heads = 3;
        paper.hydra_seed = ModelConfig::paper().hydra_seed;
        paper
    }] {
        let varmap = VarMap::new();
        let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
        let batch = Batch::collate(&samples(&config, 3), &config.features, &Device::Cpu).unwrap();
        let out = model.forward_t(&batch, true).unwrap();
        let grads = prophnet_loss(&out, &batch, &config)
            .unwrap()
            .total
            .backward()
            .unwrap();
        let grad = grads.get(model.proposal_queries()).unwrap();
        let rows = grad
            .abs()
            .unwrap()
            .sum(1)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(rows.len(), config.num_proposals);
        assert!(
            rows.iter().all(|r| *r > 0.0),
            "query rows without gradient: {rows:?} (subsets {:?})",
            model.hydra_subsets()
        );
    }
}

#[test]
fn overfits_a_fixed_batch() {
    let (config, varmap, model) = tiny();
    let batch = Batch::collate(&samples(&config, 2)[..4], &config.features, &Device::Cpu).unwrap();
    let mut optimizer = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    use candle_nn::Optimizer;
    let first = prophnet_loss(&model.forward_t(&batch, true).unwrap(), &batch, &config)
        .unwrap()
        .total
        .to_scalar::<f32>()
        .unwrap();
    let mut last = first;
    for _ in 0..300 {
        let loss = prophnet_loss(&model.forward_t(&batch, true).unwrap(), &batch, &config).unwrap();
        last = loss.total.to_scalar::<f32>().unwrap();
        optimizer.backward_step(&loss.total).unwrap();
    }
    assert!(last < first / 10.0, "loss went from {first} to {last}");
}

#[test]
fn save_and_load_give_identical_outputs() {
    let (config, varmap, model) = tiny();
    let batch = Batch::collate(&samples(&config, 2), &config.features, &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    save_model(dir.path(), &config, &varmap, model.hydra_subsets()).unwrap();
    let loaded = load_model(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(loaded.hydra_subsets(), model.hydra_subsets());
    assert_eq!(outputs(&model, &batch), outputs(&loaded, &batch));
    // A loaded model's weights are fixed: its layers keep their packed and folded
    // forms from the first call (cpu::Prepared); later calls, other batch shapes and
    // clones compute the same.
    let other = Batch::collate(&samples(&config, 3), &config.features, &Device::Cpu).unwrap();
    assert_eq!(outputs(&model, &batch), outputs(&loaded, &batch));
    assert_eq!(outputs(&model, &other), outputs(&loaded, &other));
    assert_eq!(outputs(&model, &other), outputs(&loaded.clone(), &other));
    // A trainable model's weights change in place: it never keeps a stale form.
    for var in varmap.all_vars() {
        var.set(&(var.as_tensor() * 0.9).unwrap()).unwrap();
    }
    let changed = outputs(&model, &batch);
    assert_ne!(changed, outputs(&loaded, &batch));
    save_model(dir.path(), &config, &varmap, model.hydra_subsets()).unwrap();
    assert_eq!(
        changed,
        outputs(&load_model(dir.path(), &Device::Cpu).unwrap(), &batch)
    );
    // A corrupt weights file is a clear error.
    std::fs::write(dir.path().join("model.safetensors"), b"garbage").unwrap();
    let err = load_model(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("model.safetensors"), "{err}");
}

#[test]
fn ablations_build_and_run() {
    use prophnet_model::config::{AnchorKind, EncoderKind, FusionKind, QueryInit};
    let base = ModelConfig::tiny();
    let batch = Batch::collate(&samples(&base, 1), &base.features, &Device::Cpu).unwrap();
    let variants = [
        {
            // ProphNet-S: one head, K = M.
            let mut c = base.clone();
            c.num_hydra_heads = 1;
            c.num_proposals = c.num_modes;
            c
        },
        {
            let mut c = base.clone();
            c.fusion = FusionKind::Attention;
            c
        },
        {
            let mut c = base.clone();
            c.anchors = AnchorKind::Points;
            c
        },
        {
            let mut c = base.clone();
            c.encoder = EncoderKind::Mlp;
            c
        },
        {
            let mut c = base.clone();
            c.encoder = EncoderKind::Cnn1d;
            c
        },
        {
            let mut c = base.clone();
            c.query_init = QueryInit::Random;
            c
        },
    ];
    for config in variants {
        let varmap = VarMap::new();
        let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
        let predictions = model.predict(&batch).unwrap();
        assert!(predictions
            .iter()
            .all(|p| (p.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-5));
        let loss = prophnet_loss(&model.forward_t(&batch, true).unwrap(), &batch, &config).unwrap();
        assert!(loss.total.to_scalar::<f32>().unwrap().is_finite());
    }
}

#[test]
fn flops_and_parameters_at_spec_shapes() {
    let config = ModelConfig::paper();
    let flops = flops_per_agent(&config, Shapes::spec());
    // Dominated by G_rela (32 × 50 steps) and G_road (128 × 10 segments).
    assert!(flops > 1_000_000_000 && flops < 3_000_000_000, "{flops}");
    let varmap = VarMap::new();
    ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    let params = parameter_count(&varmap);
    assert!(params > 1_000_000, "{params}");
}

#[test]
fn fast_eval_path_matches_the_training_path() {
    // Eval uses fused LayerNorm/softmax; training composes primitive ops. With
    // dropout off (tiny config) both must agree.
    let (config, _varmap, model) = tiny();
    assert_eq!(config.dropout, 0.0);
    let batch = Batch::collate(&samples(&config, 2), &config.features, &Device::Cpu).unwrap();
    let fast = model.forward_t(&batch, false).unwrap();
    let slow = model.forward_t(&batch, true).unwrap();
    let diff = prophnet_model::compare::max_abs_diff(&fast.means, &slow.means).unwrap();
    assert!(diff < 1e-3, "eval and train paths differ by {diff}");
}

/// Random, not near-identity, weights: N(0, 0.2²), LayerNorm gains 1 + N(0, 0.2²).
fn randomize(varmap: &VarMap) {
    for (name, var) in varmap.data().lock().unwrap().iter() {
        let noise = Tensor::randn(0f32, 0.2, var.dims(), &Device::Cpu).unwrap();
        let value = if name.contains("norm") && name.ends_with("weight") {
            (noise + 1.0).unwrap()
        } else {
            noise
        };
        var.set(&value).unwrap();
    }
}

/// Means, logits and anchor endpoints agree to 1e-4 relative to their scale.
fn assert_outputs_close(
    label: &str,
    a: &prophnet_model::model::ModelOutput,
    b: &prophnet_model::model::ModelOutput,
) {
    for (name, x, y) in [
        ("means", &a.means, &b.means),
        ("logits", &a.logits, &b.logits),
        ("anchor endpoints", &a.anchor_endpoints, &b.anchor_endpoints),
    ] {
        let scale = prophnet_model::compare::max_abs(y).unwrap().max(1.0);
        let diff = prophnet_model::compare::max_abs_diff(x, y).unwrap() / scale;
        assert!(diff < 1e-4, "{label}, {name}: relative max |Δ| = {diff}");
    }
}

/// The small preset (D = 64) without dropout, with [`randomize`]d weights, and a batch
/// of three synthetic scenes' samples.
fn random_small_model() -> (ModelConfig, VarMap, ProphNet, Batch) {
    let mut config = ModelConfig::small();
    config.dropout = 0.0;
    assert!(config.d_model >= 64);
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    randomize(&varmap);
    let batch = Batch::collate(&samples(&config, 3), &config.features, &Device::Cpu).unwrap();
    (config, varmap, model, batch)
}

/// The whole network at the paper's width class (D = 64, small preset) with random,
/// not near-identity, weights: the fast CPU kernels against the reference path
/// (candle's ops), and the eval path against the training path.
#[test]
fn fast_kernels_match_the_reference_on_the_whole_network() {
    use prophnet_model::cpu::{fast_kernel_calls, fast_kernels_available, with_reference_path};
    let (_config, _varmap, model, batch) = random_small_model();
    let reference = with_reference_path(|| model.forward_t(&batch, false).unwrap());
    let training = model.forward_t(&batch, true).unwrap();
    assert_outputs_close("train vs eval reference", &training, &reference);
    if !fast_kernels_available() {
        eprintln!("SKIPPED the fast-kernel half of fast_kernels_match_the_reference_on_the_whole_network: no FMA on this CPU");
        return;
    }
    let before = fast_kernel_calls();
    let fast = model.forward_t(&batch, false).unwrap();
    assert!(fast_kernel_calls() > before, "no fast kernel ran");
    assert_outputs_close("fast vs reference", &fast, &reference);
}

/// Training at the paper's width class (D = 64, small preset, random weights): the
/// loss and every parameter's gradient of the fast training path (the fused ops of
/// `prophnet_model::cpu::training` and their backward kernels) equal the reference
/// path's (candle's composed ops and autograd).
#[test]
fn fast_training_path_gives_the_reference_loss_and_gradients() {
    use prophnet_model::cpu::{fast_kernel_calls, fast_kernels_available, with_reference_path};
    if !fast_kernels_available() {
        eprintln!("SKIPPED fast_training_path_gives_the_reference_loss_and_gradients: no FMA on this CPU, the training kernels never run");
        return;
    }
    let (config, varmap, model, batch) = random_small_model();
    let step = || {
        let out = model.forward_t(&batch, true).unwrap();
        let loss = prophnet_loss(&out, &batch, &config).unwrap().total;
        let grads = loss.backward().unwrap();
        (loss.to_scalar::<f32>().unwrap(), grads)
    };
    let (reference_loss, reference) = with_reference_path(step);
    let before = fast_kernel_calls();
    let (fast_loss, fast) = step();
    // Forward and backward kernels of LayerNorm, GELU, bias add, softmax, gating, pool.
    assert!(
        fast_kernel_calls() >= before + 50,
        "the training kernels did not run"
    );
    let relative = (fast_loss - reference_loss).abs() / reference_loss.abs().max(1.0);
    assert!(
        relative < 1e-4,
        "loss {fast_loss} vs reference {reference_loss}"
    );
    let data = varmap.data().lock().unwrap();
    assert!(data.len() > 50);
    let scale_of = |t: &Tensor| {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let largest = data
        .values()
        .map(|var| scale_of(reference.get(var.as_tensor()).unwrap()))
        .fold(0f32, f32::max);
    for (name, var) in data.iter() {
        let expected = reference.get(var.as_tensor()).expect(name);
        let got = fast.get(var.as_tensor()).expect(name);
        let scale = scale_of(expected);
        let diff = prophnet_model::compare::max_abs_diff(got, expected).unwrap();
        // 1e-4 of the parameter's own gradient, plus an f32 rounding floor of 1e-6 of
        // the largest gradient: the attention key biases have a true gradient of 0
        // (softmax ignores a shift shared by all keys), so both paths give only noise.
        let tolerance = 1e-4 * scale + 1e-6 * largest;
        assert!(
            diff <= tolerance,
            "{name}: gradients differ by {diff} (scale {scale}, tolerance {tolerance})"
        );
    }
}

/// Property at D = 64 with random weights: padding the batch with more masked
/// neighbours and polylines (a batch mate that has more of them) never changes an
/// agent's outputs, on the fast path and on the reference path.
#[test]
fn extra_padding_leaves_outputs_unchanged_at_paper_width() {
    use prophnet_model::cpu::with_reference_path;
    let mut config = ModelConfig::small();
    config.dropout = 0.0;
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    randomize(&varmap);
    let all = samples(&config, 4);
    let extra = all
        .iter()
        .max_by_key(|s| s.num_neighbors() + s.num_polylines())
        .unwrap()
        .clone();
    let mut base: Vec<AgentSample> = all.into_iter().take(3).collect();
    for (i, s) in base.iter_mut().enumerate() {
        let keep_n: Vec<bool> = (0..s.num_neighbors()).map(|j| j <= i).collect();
        let keep_l: Vec<bool> = (0..s.num_polylines()).map(|j| j < 2 + i).collect();
        s.retain_elements(&keep_n, &keep_l);
    }
    let small = Batch::collate(&base, &config.features, &Device::Cpu).unwrap();
    let mut padded_samples = base.clone();
    padded_samples.push(extra);
    let padded = Batch::collate(&padded_samples, &config.features, &Device::Cpu).unwrap();
    assert!(
        padded.neighbors.dims4().unwrap().1 > small.neighbors.dims4().unwrap().1
            && padded.polylines.dims4().unwrap().1 > small.polylines.dims4().unwrap().1,
        "the batch mate must add padding"
    );
    for reference in [false, true] {
        let run = |batch: &Batch| {
            let forward = || model.forward_t(batch, false).unwrap();
            if reference {
                with_reference_path(forward)
            } else {
                forward()
            }
        };
        let (a, b) = (run(&small), run(&padded));
        for (name, x, y) in [
            ("means", &a.means, &b.means.narrow(0, 0, 3).unwrap()),
            ("logits", &a.logits, &b.logits.narrow(0, 0, 3).unwrap()),
        ] {
            let diff = prophnet_model::compare::max_abs_diff(x, y).unwrap();
            assert!(
                diff < 1e-3,
                "reference = {reference}, {name}: max |Δ| = {diff}"
            );
        }
    }
}

#[test]
fn config_typos_and_impossible_sizes_are_errors() {
    use prophnet_model::checkpoint::config_from_json;
    let path = std::path::Path::new("config.json");
    // A misspelt key used to fall back to the paper default silently.
    let mut value = serde_json::to_value(ModelConfig::small()).unwrap();
    value["num_modse"] = serde_json::json!(3);
    let err = config_from_json(&value.to_string(), path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("num_modse"), "{err}");
    let mut value = serde_json::to_value(ModelConfig::small()).unwrap();
    value["features"]["max_neighbours"] = serde_json::json!(3);
    let err = config_from_json(&value.to_string(), path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("max_neighbours"), "{err}");
    // Zero self-attention layers failed later, inside the forward pass.
    let mut config = ModelConfig::tiny();
    config.self_attention_layers = 0;
    assert!(config
        .validate()
        .unwrap_err()
        .contains("self_attention_layers"));
    // Subsets that cannot cover every proposal.
    let mut config = ModelConfig::paper();
    config.num_hydra_heads = 1;
    assert!(config.validate().unwrap_err().contains("cover"));
    // The shipped model's config still loads.
    let shipped = std::fs::read_to_string(
        prophnet_data::test_support::workspace_root().join("fixtures/model/config.json"),
    )
    .unwrap();
    config_from_json(&shipped, path).unwrap();
}

#[test]
fn predictions_are_most_probable_first() {
    let (config, _varmap, model) = tiny();
    let batch = Batch::collate(&samples(&config, 3), &config.features, &Device::Cpu).unwrap();
    for prediction in model.predict(&batch).unwrap() {
        let p = &prediction.probabilities;
        assert!(p.windows(2).all(|w| w[0] >= w[1]), "{p:?}");
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

/// The loss on hand-made outputs: the mode whose endpoint is nearest is positive,
/// its NLL is the value computed here, the closest anchor is supervised, and a
/// sample without any future adds nothing.
#[test]
fn loss_by_hand() {
    use prophnet_model::config::OutputDistribution;
    use prophnet_model::model::ModelOutput;
    let mut config = ModelConfig::tiny();
    config.output_distribution = OutputDistribution::Gaussian;
    let device = Device::Cpu;
    let (a, n, m, h, k, d) = (2, 1, 2, 3, 2, 4);
    let mut batch = Batch::collate(&samples(&config, 1)[..2], &config.features, &device).unwrap();
    // Agent 0: future (1,0) (2,0) (3,0); agent 1: no future at all (garbage values).
    batch.future = Tensor::new(
        &[
            [[1f32, 0.], [2., 0.], [3., 0.]],
            [[1e3, -1e3], [1e3, 1e3], [-1e3, 1e3]],
        ],
        &device,
    )
    .unwrap();
    batch.future_mask = Tensor::new(&[[1f32, 1., 1.], [0., 0., 0.]], &device).unwrap();
    let exact = [[1f32, 0.], [2., 0.], [3., 0.]];
    let far = [[0f32, 0.], [0., 0.], [0., 5.]];
    let output = |modes: [[[f32; 2]; 3]; 2]| ModelOutput {
        means: Tensor::new(&[modes, modes], &device)
            .unwrap()
            .reshape((a, n, m, h, 2))
            .unwrap(),
        // σ = 1, ρ = 0 at every step.
        scales: Tensor::zeros((a, n, m, h, 5), DType::F32, &device).unwrap(),
        logits: Tensor::zeros((a, n, m), DType::F32, &device).unwrap(),
        anchor_endpoints: Tensor::new(&[[[3f32, 0.5], [10., 10.]], [[0., 0.], [0., 0.]]], &device)
            .unwrap(),
        proposals: Tensor::zeros((a, k, d), DType::F32, &device).unwrap(),
        anchors: Tensor::zeros((a, k, d), DType::F32, &device).unwrap(),
    };
    let expected_nll = (2.0 * std::f32::consts::PI).ln(); // exact mode: z = 0 at each step
    for modes in [[exact, far], [far, exact]] {
        let parts = prophnet_loss(&output(modes), &batch, &config).unwrap();
        let [total, regression, classification, endpoint] = parts.values().unwrap();
        assert!((regression - expected_nll).abs() < 1e-5, "{regression}");
        assert!(
            (classification - 2f32.ln()).abs() < 1e-6,
            "{classification}"
        );
        assert!(
            (endpoint - 0.125).abs() < 1e-6,
            "smooth-L1 of (0, 0.5): {endpoint}"
        );
        assert!((total - (regression + classification + endpoint)).abs() < 1e-5);
    }
    // The logit of the positive mode is what the cross-entropy rewards.
    let mut out = output([far, exact]);
    out.logits = Tensor::new(&[[[0f32, 3.]], [[0., 0.]]], &device).unwrap();
    let [_, _, classification, _] = prophnet_loss(&out, &batch, &config)
        .unwrap()
        .values()
        .unwrap();
    let expected = -(3f32.exp() / (1.0 + 3f32.exp())).ln();
    assert!(
        (classification - expected).abs() < 1e-5,
        "{classification} vs {expected}"
    );
    // Soft mode targets: softmax(−d / τ) over the endpoint distances (0 and √34 m),
    // constants of the loss — its classification part sends no gradient to the means.
    let mut soft = config.clone();
    soft.mode_target = prophnet_model::config::ModeTarget::Soft { temperature: 2.0 };
    let means = candle_core::Var::from_tensor(&out.means).unwrap();
    out.means = means.as_tensor().clone();
    let parts = prophnet_loss(&out, &batch, &soft).unwrap();
    let [_, _, classification, _] = parts.values().unwrap();
    let target_exact = 1.0 / (1.0 + (-34f32.sqrt() / 2.0).exp());
    let log_q_exact = -(1.0 + (-3f32).exp()).ln();
    let log_q_far = -(1.0 + 3f32.exp()).ln();
    let expected = -(target_exact * log_q_exact + (1.0 - target_exact) * log_q_far);
    assert!(
        (classification - expected).abs() < 1e-5,
        "soft: {classification} vs {expected}"
    );
    let grads = parts.classification.backward().unwrap();
    let to_means = grads.get(means.as_tensor()).map(|g| {
        g.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    });
    assert!(to_means.unwrap_or(0.0) == 0.0, "{to_means:?}");
    let mut bad = soft.clone();
    bad.mode_target = prophnet_model::config::ModeTarget::Soft { temperature: 0.0 };
    assert!(prophnet_loss(&out, &batch, &bad).is_err());
    // No future anywhere: no loss.
    batch.future_mask = Tensor::zeros((a, h), DType::F32, &device).unwrap();
    let [total, ..] = prophnet_loss(&output([exact, far]), &batch, &config)
        .unwrap()
        .values()
        .unwrap();
    assert_eq!(total, 0.0);
}

/// Map-free (AV1-style: no polylines) with smooth Bernstein trajectories: every
/// parameter still learns, the checkpoint has no road weights, and each forecast is
/// a polynomial of degree C in the step (its (C+1)-th finite difference vanishes).
#[test]
fn map_free_smooth_model_learns_and_is_polynomial() {
    let mut config = ModelConfig::tiny();
    config.features.max_polylines = 0;
    config.trajectory_basis = 4;
    config.trajectory_prior = prophnet_model::config::TrajectoryPrior::None;
    let varmap = VarMap::new();
    let model = ProphNet::new_trainable(&config, &varmap, &Device::Cpu).unwrap();
    let all = samples(&config, 3);
    assert!(all.iter().all(|s| s.num_polylines() == 0));
    let batch = Batch::collate(&all, &config.features, &Device::Cpu).unwrap();
    let out = model.forward_t(&batch, true).unwrap();
    let loss = prophnet_loss(&out, &batch, &config).unwrap();
    let grads = loss.total.backward().unwrap();
    let names: Vec<String> = varmap.data().lock().unwrap().keys().cloned().collect();
    assert!(!names
        .iter()
        .any(|k| k.contains("road") || k.contains("polyline")));
    let missing = parameters_without_gradient(&varmap, &grads);
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    let means = out.means.to_dtype(DType::F64).unwrap();
    let (a, n, m, h, _) = means.dims5().unwrap();
    let values = means.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    for trajectory in 0..a * n * m {
        for axis in 0..2 {
            // Steps t = 1..=H plus the origin at t = 0.
            let mut series: Vec<f64> = std::iter::once(0.0)
                .chain((0..h).map(|t| values[(trajectory * h + t) * 2 + axis]))
                .collect();
            for _ in 0..=config.trajectory_basis {
                series = series.windows(2).map(|w| w[1] - w[0]).collect();
            }
            let scale = values
                .iter()
                .fold(0.0f64, |acc, v| acc.max(v.abs()))
                .max(1.0);
            assert!(series.iter().all(|d| d.abs() < 1e-3 * scale), "{series:?}");
        }
    }
    // And it still predicts M modes that sum to 1.
    let predictions = model.predict(&batch).unwrap();
    assert!((predictions[0].probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-5);
}

/// `convert_model`: an f32 copy is the same network (its outputs equal the
/// original's reference path exactly — what a CUDA twin is compared with in
/// `scripts/device-check.sh`), and half-precision copies (`bench --dtype`) run the
/// whole network, NMS included, within their precision of the f32 outputs.
#[test]
fn converted_models_match_in_f32_and_run_in_half_precision() {
    use prophnet_model::checkpoint::convert_model;
    use prophnet_model::cpu::with_reference_path;
    let (_config, varmap, model, batch) = random_small_model();
    let reference = with_reference_path(|| model.forward_t(&batch, false).unwrap());
    let copy = convert_model(&model, &varmap, DType::F32, &Device::Cpu).unwrap();
    let copied = with_reference_path(|| copy.forward_t(&batch, false).unwrap());
    assert_eq!(outputs_of(&copied), outputs_of(&reference));
    // The same-device f32 copy has fixed weights of its own (its layers keep their
    // prepared forms): the fast path gives the trainable model's outputs, and still
    // does after the variables it was copied from change.
    let fast = outputs_of(&model.forward_t(&batch, false).unwrap());
    assert_eq!(outputs_of(&copy.forward_t(&batch, false).unwrap()), fast);
    for var in varmap.all_vars() {
        var.set(&(var.as_tensor() * 1.1).unwrap()).unwrap();
    }
    assert_eq!(outputs_of(&copy.forward_t(&batch, false).unwrap()), fast);
    assert_ne!(outputs_of(&model.forward_t(&batch, false).unwrap()), fast);
    for var in varmap.all_vars() {
        var.set(&(var.as_tensor() / 1.1).unwrap()).unwrap();
    }
    for (dtype, tolerance) in [(DType::F16, 2e-2), (DType::BF16, 1e-1)] {
        let half = convert_model(&model, &varmap, dtype, &Device::Cpu).unwrap();
        let half_batch = batch.to_dtype(dtype).unwrap();
        let output = half.forward_t(&half_batch, false).unwrap();
        assert_eq!(output.means.dtype(), dtype);
        for (name, x, y) in [
            ("means", &output.means, &reference.means),
            ("logits", &output.logits, &reference.logits),
        ] {
            let scale = prophnet_model::compare::max_abs(y).unwrap().max(1.0);
            let diff = prophnet_model::compare::max_abs_diff(x, y).unwrap() / scale;
            assert!(
                diff < tolerance,
                "{dtype:?} {name}: relative max |Δ| = {diff}"
            );
        }
        let predictions = half.decode(&output).unwrap();
        assert_eq!(predictions.len(), batch.num_agents());
        for p in &predictions {
            let total: f32 = p.probabilities.iter().sum();
            assert!(
                (total - 1.0).abs() < 1e-3,
                "{dtype:?}: probabilities sum to {total}"
            );
        }
    }
}

fn outputs_of(output: &prophnet_model::model::ModelOutput) -> Vec<f32> {
    [&output.means, &output.logits, &output.anchor_endpoints]
        .iter()
        .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect()
}

#[test]
fn only_samples_known_at_the_horizon_rank_modes_and_supervise_anchors() {
    let (config, _varmap, model) = tiny();
    let all = samples(&config, 2);
    let full = &all[..2];
    // The same two samples, the second known only over the first half of the horizon
    // (an AV1 sequence on AV2's timeline is known 3 s of 6).
    let mut cut = full.to_vec();
    let h = cut[1].future_mask.len();
    cut[1].future_mask[h / 2..].iter_mut().for_each(|m| *m = 0);
    let loss = |samples: &[AgentSample]| {
        let batch = Batch::collate(samples, &config.features, &Device::Cpu).unwrap();
        let out = model.forward_t(&batch, false).unwrap();
        prophnet_loss(&out, &batch, &config)
            .unwrap()
            .values()
            .unwrap()
    };
    let [_, regression_cut, classification_cut, endpoint_cut] = loss(&cut);
    let [_, _, classification_first, endpoint_first] = loss(&full[..1]);
    let [_, regression_full, classification_full, endpoint_full] = loss(full);
    // The endpoint and ranking terms are the first sample's alone; the half-known
    // sample still counts in the regression (over its known steps).
    let close = |a: f32, b: f32| (a - b).abs() < 1e-5 * b.abs().max(1.0);
    assert!(close(endpoint_cut, endpoint_first));
    assert!(close(classification_cut, classification_first));
    assert!(
        (endpoint_full - endpoint_first).abs() > 1e-4,
        "the two samples differ"
    );
    assert!((classification_full - classification_first).abs() > 1e-4);
    assert!((regression_cut - regression_full).abs() > 1e-6);
}
