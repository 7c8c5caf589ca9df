//! Writes an exported model and candle's answers for it, so that another runtime
//! can be checked against ours (`.ci/run`'s Python step runs ONNX Runtime on them):
//! `OUT/model.onnx` and `OUT/reference.json` (the padded inputs, candle's four
//! outputs, the candidates NMS keeps for each agent and the order `predict` gives
//! them after the model's mode ranking, and each agent's frame with its kept
//! trajectories in the map frame).
//!
//! ```sh
//! cargo run --release -p prophnet-onnx --example onnx_reference -- \
//!     --checkpoint fixtures/model --scenes ../shared/fixtures/av2 --out /tmp/onnx-ref
//! # an untrained model of a preset on random inputs (latency measurements):
//! cargo run --release -p prophnet-onnx --example onnx_reference -- \
//!     --preset paper --agents 8 --out /tmp/onnx-paper
//! ```

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use prophnet_data::{featurize_scenario, load_scene, scenario_files, Batch, TargetSelection};
use prophnet_model::checkpoint::{load_model, named_tensors, safetensors_bytes};
use prophnet_model::{AgentPrediction, ModelConfig, ProphNet};
use prophnet_onnx::inputs::{batch_inputs, random_batch};
use prophnet_onnx::{export, export_folder, input_specs, output_specs, ExportSource};
use serde_json::{json, Value};

type Error = Box<dyn std::error::Error>;

struct Args {
    checkpoint: Option<PathBuf>,
    preset: Option<String>,
    scenes: Option<PathBuf>,
    agents: usize,
    out: PathBuf,
}

fn parse_args() -> Result<Args, Error> {
    let mut args = Args {
        checkpoint: None,
        preset: None,
        scenes: None,
        agents: 4,
        out: PathBuf::new(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--checkpoint" => args.checkpoint = Some(value()?.into()),
            "--preset" => args.preset = Some(value()?),
            "--scenes" => args.scenes = Some(value()?.into()),
            "--agents" => args.agents = value()?.parse()?,
            "--out" => args.out = value()?.into(),
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    if args.out.as_os_str().is_empty() {
        return Err("usage: onnx_reference (--checkpoint DIR | --preset NAME) [--scenes DIR | --agents N] --out DIR".into());
    }
    Ok(args)
}

/// The model and its ONNX bytes.
fn model_and_onnx(args: &Args, device: &Device) -> Result<(ProphNet, Vec<u8>), Error> {
    if let Some(dir) = &args.checkpoint {
        return Ok((load_model(dir, device)?, export_folder(dir)?));
    }
    let name = args.preset.as_deref().unwrap_or("paper");
    let config = ModelConfig::preset(name).ok_or(format!("no preset {name}"))?;
    let varmap = VarMap::new();
    let model = ProphNet::new(
        &config,
        None,
        VarBuilder::from_varmap(&varmap, DType::F32, device),
    )?;
    let weights = safetensors_bytes(&named_tensors(&varmap, model.hydra_subsets())?)?;
    let onnx = export(&ExportSource {
        config_json: &serde_json::to_string(&config)?,
        weights: &weights,
        coverage_json: None,
        origin: format!("untrained {name} preset"),
    })?;
    Ok((model, onnx))
}

fn tensor_json(tensor: &Tensor) -> Result<Value, Error> {
    let flat = tensor.flatten_all()?;
    let (dtype, data) = match tensor.dtype() {
        DType::U32 => ("int64", json!(flat.to_vec1::<u32>()?)),
        _ => (
            "float32",
            json!(flat.to_dtype(DType::F32)?.to_vec1::<f32>()?),
        ),
    };
    Ok(json!({ "shape": tensor.dims(), "dtype": dtype, "data": data }))
}

fn main() -> Result<(), Error> {
    let args = parse_args()?;
    let device = Device::Cpu;
    let (model, onnx) = model_and_onnx(&args, &device)?;
    let config = model.config.clone();
    let batch = match &args.scenes {
        Some(dir) => {
            let selection = TargetSelection::for_training(&config.features);
            let mut samples = Vec::new();
            for files in scenario_files(dir)? {
                let (scenario, map) = load_scene(&files.scenario)?;
                samples.extend(featurize_scenario(
                    &scenario,
                    &map,
                    &selection,
                    &config.features,
                )?);
            }
            Batch::collate_padded(&samples, &config.features, &device)?
        }
        None => random_batch(&config, args.agents, &device)?,
    };
    let output = model.forward_t(&batch, false)?;
    let heads = config.num_hydra_heads;
    let probabilities = (candle_nn::ops::softmax(&output.logits, 2)? / heads as f64)?;
    let (a, h) = (batch.history.dims3()?.0, config.features.future_steps);
    let candidates = heads * config.num_modes;
    let means = output.means.flatten_all()?.to_vec1::<f32>()?;
    let probs = probabilities.flatten_all()?.to_vec1::<f32>()?;
    let velocities = prophnet_model::model::t0_velocities(&batch)?;
    let mut agents = Vec::with_capacity(a);
    for agent in 0..a {
        let values = candidates * h * 2;
        let trajectories = &means[agent * values..(agent + 1) * values];
        let candidate_probs = &probs[agent * candidates..(agent + 1) * candidates];
        let use_nms = heads > 1;
        let threshold = config.nms_threshold as f32;
        let selection = prophnet_onnx::select_candidates(
            trajectories,
            candidate_probs,
            h,
            config.num_modes,
            use_nms,
            threshold,
        );
        let mut prediction = AgentPrediction::from_candidates(
            trajectories,
            candidate_probs,
            h,
            config.num_modes,
            use_nms,
            threshold,
        );
        let order = prediction.rank(config.mode_ranking, velocities[agent]);
        let ranked: Vec<usize> = order.iter().map(|&m| selection.indices[m]).collect();
        let mut entry = json!({
            "nms_indices": selection.indices,
            "nms_probabilities": selection.probabilities,
            "indices": ranked,
            "probabilities": prediction.probabilities,
            "trajectories": prediction.trajectories,
        });
        if let Some(meta) = batch.meta.get(agent) {
            let frame = meta.frame();
            let map_frame: Vec<Vec<[f64; 2]>> = prediction
                .trajectories
                .iter()
                .map(|t| {
                    t.iter()
                        .map(|p| frame.to_map([p[0] as f64, p[1] as f64]))
                        .collect()
                })
                .collect();
            entry["scenario_id"] = json!(meta.scenario_id);
            entry["track_id"] = json!(meta.track_id);
            entry["origin"] = json!(meta.origin);
            entry["heading"] = json!(meta.heading);
            entry["map_frame"] = json!(map_frame);
        }
        agents.push(entry);
    }
    let mut inputs = serde_json::Map::new();
    for (spec, tensor) in input_specs(&config)
        .iter()
        .zip(batch_inputs(&batch, &config))
    {
        inputs.insert(spec.name.into(), tensor_json(&tensor)?);
    }
    let mut outputs = serde_json::Map::new();
    let candle_outputs = [
        output.means.reshape((a, candidates, h, 2))?,
        probabilities.reshape((a, candidates))?,
        output.scales.reshape((a, candidates, h, ()))?,
        output.anchor_endpoints.clone(),
    ];
    for (spec, tensor) in output_specs(&config).iter().zip(&candle_outputs) {
        outputs.insert(spec.name.into(), tensor_json(tensor)?);
    }
    let reference = json!({
        "scenes": args.scenes,
        "multi_agent": config.features.include_scored_targets,
        "config": config,
        "inputs": inputs,
        "outputs": outputs,
        "agents": agents,
    });
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("model.onnx"), &onnx)?;
    std::fs::write(
        args.out.join("reference.json"),
        serde_json::to_vec(&reference)?,
    )?;
    eprintln!(
        "wrote {}/model.onnx and reference.json ({a} agents)",
        args.out.display()
    );
    Ok(())
}
