//! Export of a trained ProphNet to ONNX (opset 17, standard operators only): the
//! network from its input tensors to every hydra candidate's trajectory and
//! probability and the anchor endpoints, the number of target agents a dynamic axis,
//! the weights as initializers, the model's config and training coverage in the
//! metadata. NMS stays outside the graph (ONNX's NonMaxSuppression works on boxes,
//! not on endpoint distances): [`select_candidates`] is the post-processing, the
//! same function `ProphNet::predict` runs. The names, shapes and dtypes are in
//! docs/deploy.md; [`input_specs`] and [`output_specs`] list them.

mod graph;
pub mod inputs;
mod network;
pub mod proto;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use prophnet_data::config::AGENT_FEATURES;
use prophnet_model::checkpoint::{config_from_json, model_from_bytes, CONFIG_FILE, WEIGHTS_FILE};
use prophnet_model::ModelConfig;
use prost::Message;

pub use prophnet_model::nms::{select_candidates, Selection};

use crate::graph::{Axis, GraphBuilder};
use crate::network::{InputValues, NetworkExport, RoadInputs, Weights};

/// The ONNX operator set the graph is written against.
pub const OPSET: i64 = 17;
/// The ONNX IR version that goes with [`OPSET`].
pub const IR_VERSION: i64 = 8;
/// The name of the dynamic axis: the number of target agents in one call.
pub const AGENTS_AXIS: &str = "agents";

/// Why a model could not be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Checkpoint(#[from] prophnet_model::CheckpointError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{origin}: the checkpoint has no tensor `{name}` that this config needs")]
    MissingWeightIn { origin: String, name: String },
    #[error("the checkpoint has no tensor `{name}` that this config needs")]
    MissingWeight { name: String },
    #[error("tensor `{name}`: {problem}")]
    BadWeight { name: String, problem: String },
    #[error("{origin}: the export does not know tensors {names:?} (a layer it would leave out)")]
    UnusedWeights { origin: String, names: Vec<String> },
    #[error("cannot export {what}")]
    Unsupported { what: String },
}

/// One graph input or output: its name, shape (`None` = the agents axis), dtype
/// and meaning.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: &'static str,
    pub shape: Vec<Option<usize>>,
    /// `"float32"` or `"int64"`.
    pub dtype: &'static str,
    pub doc: &'static str,
}

fn spec(name: &'static str, fixed: &[usize], dtype: &'static str, doc: &'static str) -> TensorSpec {
    let mut shape = vec![None];
    shape.extend(fixed.iter().map(|&size| Some(size)));
    TensorSpec {
        name,
        shape,
        dtype,
        doc,
    }
}

/// The inputs of the exported graph of a model with `config`, in order (a
/// map-free model has no polyline inputs). Agent-frame features exactly as
/// `prophnet_data` featurizes them; masks are 1 for real steps / entries.
pub fn input_specs(config: &ModelConfig) -> Vec<TensorSpec> {
    let f = &config.features;
    let (t, b) = (f.history_steps, f.max_neighbors);
    let mut specs = vec![
        spec(
            "history",
            &[t, AGENT_FEATURES],
            "float32",
            "target history per step: x, y, vx, vy, sin θ, cos θ in its own frame at t0",
        ),
        spec(
            "history_mask",
            &[t],
            "float32",
            "1 for an observed history step",
        ),
        spec(
            "neighbors",
            &[b, t, AGENT_FEATURES],
            "float32",
            "neighbour histories in the target's frame",
        ),
        spec(
            "neighbor_mask",
            &[b, t],
            "float32",
            "1 for an observed neighbour step",
        ),
        spec("neighbor_valid", &[b], "float32", "1 for a real neighbour"),
        spec(
            "neighbor_types",
            &[b],
            "int64",
            "neighbour object-type indices",
        ),
        spec("target_types", &[], "int64", "target object-type index"),
    ];
    if !f.map_free() {
        let (l, p, width) = (
            f.max_polylines,
            f.segments_per_polyline,
            f.segment_features(),
        );
        specs.extend([
            spec(
                "polylines",
                &[l, p, width],
                "float32",
                "map polyline segments in the target's frame",
            ),
            spec("polyline_valid", &[l], "float32", "1 for a real polyline"),
            spec("polyline_kinds", &[l], "int64", "polyline kind indices"),
            spec("polyline_lane_types", &[l], "int64", "lane type indices"),
            spec("polyline_marks", &[l], "int64", "lane mark type indices"),
            spec(
                "polyline_intersections",
                &[l],
                "int64",
                "1 for a lane inside an intersection",
            ),
        ]);
    }
    specs
}

/// The outputs of the exported graph, in order (C = N·M candidates; candidate c is
/// mode c mod M of hydra head c div M).
pub fn output_specs(config: &ModelConfig) -> Vec<TensorSpec> {
    let h = config.features.future_steps;
    let c = config.num_hydra_heads * config.num_modes;
    let p = config.output_distribution.values_per_step() - 2;
    vec![
        spec("trajectories", &[c, h, 2], "float32", "every candidate's positions, agent frame, metres"),
        spec("probabilities", &[c], "float32", "softmax per head divided by N (sums to 1 per agent)"),
        spec("scales", &[c, h, p], "float32", "raw scale parameters per step (Gaussian: log σx, log σy, ρ-raw; Laplace: log bx, log by)"),
        spec("anchor_endpoints", &[config.num_proposals, 2], "float32", "the K anchor endpoints, agent frame"),
    ]
}

/// A model to export: its config JSON, safetensors bytes and (optionally) its
/// training coverage JSON; `origin` names it in errors and the metadata.
pub struct ExportSource<'a> {
    pub config_json: &'a str,
    pub weights: &'a [u8],
    pub coverage_json: Option<&'a str>,
    pub origin: String,
}

/// The model folder `dir` (`config.json` + `model.safetensors`, optionally
/// `training_coverage.json`, also looked for in an ensemble folder above a
/// member) exported to ONNX bytes.
pub fn export_folder(dir: &Path) -> Result<Vec<u8>, ExportError> {
    let read =
        |path: PathBuf| std::fs::read(&path).map_err(|source| ExportError::Io { path, source });
    let config_path = dir.join(CONFIG_FILE);
    let config_json =
        String::from_utf8(read(config_path.clone())?).map_err(|e| ExportError::Io {
            path: config_path,
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
        })?;
    let weights = read(dir.join(WEIGHTS_FILE))?;
    let coverage_at = |folder: &Path| folder.join("training_coverage.json");
    let ensemble_root = dir
        .parent()
        .filter(|p| p.ends_with("members"))
        .and_then(Path::parent);
    let coverage = std::iter::once(dir)
        .chain(ensemble_root)
        .map(coverage_at)
        .find(|path| path.is_file())
        .map(|path| {
            std::fs::read_to_string(&path).map_err(|source| ExportError::Io { path, source })
        })
        .transpose()?;
    export(&ExportSource {
        config_json: &config_json,
        weights: &weights,
        coverage_json: coverage.as_deref(),
        origin: dir.display().to_string(),
    })
}

/// The model exported to ONNX bytes (a serialized `ModelProto`).
pub fn export(source: &ExportSource<'_>) -> Result<Vec<u8>, ExportError> {
    Ok(export_model(source)?.encode_to_vec())
}

/// The model as an ONNX `ModelProto`.
pub fn export_model(source: &ExportSource<'_>) -> Result<proto::ModelProto, ExportError> {
    let origin_path = PathBuf::from(&source.origin);
    let config = config_from_json(source.config_json, &origin_path)?;
    // Loading it as the forecaster does checks the weights against the config.
    let model = model_from_bytes(&config, source.weights, &Device::Cpu, &origin_path)?;
    let subsets = model.hydra_subsets().to_vec();
    let tensors =
        candle_core::safetensors::load_buffer(source.weights, &Device::Cpu).map_err(|e| {
            ExportError::BadWeight {
                name: WEIGHTS_FILE.into(),
                problem: e.to_string(),
            }
        })?;
    let mut weights = HashMap::new();
    for (name, tensor) in tensors {
        if name == "hydra.subsets" {
            continue;
        }
        let bad = |e: candle_core::Error| ExportError::BadWeight {
            name: name.clone(),
            problem: e.to_string(),
        };
        let values = tensor
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(bad)?;
        weights.insert(name, (tensor.dims().to_vec(), values));
    }
    let mut export = NetworkExport::new(&config, &subsets, Weights::new(weights))?;
    let inputs = declare_inputs(&mut export.graph, &config);
    let outputs = export.forward(&inputs).map_err(|e| match e {
        ExportError::MissingWeight { name } => ExportError::MissingWeightIn {
            origin: source.origin.clone(),
            name,
        },
        other => other,
    })?;
    let unused = export.weights.unused();
    if !unused.is_empty() {
        return Err(ExportError::UnusedWeights {
            origin: source.origin.clone(),
            names: unused,
        });
    }
    let mut graph = export.graph;
    for (value, spec) in [
        &outputs.trajectories,
        &outputs.probabilities,
        &outputs.scales,
        &outputs.anchor_endpoints,
    ]
    .into_iter()
    .zip(output_specs(&config))
    {
        graph.output_f32(value, spec.name, &axes(&spec), spec.doc);
    }
    let config_text = serde_json::to_string(&config).expect("a config serializes");
    let mut metadata = vec![
        ("prophnet.config", config_text),
        ("prophnet.origin", source.origin.clone()),
        ("prophnet.num_modes", config.num_modes.to_string()),
        (
            "prophnet.num_hydra_heads",
            config.num_hydra_heads.to_string(),
        ),
        ("prophnet.nms_threshold", config.nms_threshold.to_string()),
        (
            "prophnet.dataset",
            format!("{:?}", config.features.dataset).to_lowercase(),
        ),
    ];
    if let Some(coverage) = source.coverage_json {
        metadata.push(("prophnet.training_coverage", coverage.to_owned()));
    }
    Ok(proto::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![proto::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "prophnet-rs".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: "ai.prophnet".into(),
        model_version: 1,
        doc_string: "ProphNet (CVPR 2023) motion forecaster; NMS and the map-frame transform are post-processing (docs/deploy.md)".into(),
        graph: Some(graph.finish("prophnet", "agent-centric inputs → every hydra candidate")),
        metadata_props: metadata
            .into_iter()
            .map(|(key, value)| proto::StringStringEntryProto {
                key: key.into(),
                value,
            })
            .collect(),
    })
}

fn axes(spec: &TensorSpec) -> Vec<Axis> {
    spec.shape
        .iter()
        .map(|size| size.map_or(Axis::Named(AGENTS_AXIS), Axis::Fixed))
        .collect()
}

/// Declares the graph inputs of [`input_specs`].
fn declare_inputs(graph: &mut GraphBuilder, config: &ModelConfig) -> InputValues {
    let mut names = HashMap::new();
    for spec in input_specs(config) {
        let name = if spec.dtype == "int64" {
            graph.input_i64(spec.name, &axes(&spec), spec.doc)
        } else {
            graph.input_f32(spec.name, &axes(&spec), spec.doc)
        };
        names.insert(spec.name, name);
    }
    let mut take = |name: &str| names.remove(name).unwrap_or_default();
    InputValues {
        history: take("history"),
        history_mask: take("history_mask"),
        neighbors: take("neighbors"),
        neighbor_mask: take("neighbor_mask"),
        neighbor_valid: take("neighbor_valid"),
        neighbor_types: take("neighbor_types"),
        target_types: take("target_types"),
        road: (!config.features.map_free()).then(|| RoadInputs {
            polylines: take("polylines"),
            polyline_valid: take("polyline_valid"),
            polyline_kinds: take("polyline_kinds"),
            polyline_lane_types: take("polyline_lane_types"),
            polyline_marks: take("polyline_marks"),
            polyline_intersections: take("polyline_intersections"),
        }),
    }
}
