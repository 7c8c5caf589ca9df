//! `prophnet._native`: scenes → the exported ONNX model's input tensors, exactly as
//! the Rust pipeline featurizes them (`prophnet_data::featurize_files` →
//! `Batch::collate_padded`), the agents' frames, and the ground truth a benchmark
//! scores. The Python package (`python/prophnet`) turns the raw bytes into numpy
//! arrays; the names and order are those of `prophnet_onnx::input_specs` (a test
//! checks them against the ONNX model's inputs).

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use prophnet_data::{
    dataset::featurize_files, discover_scenes, Batch, FeatureConfig, SceneFiles, TargetSelection,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

fn value_error(error: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(error.to_string())
}

/// The featurization of a model's config JSON (`prophnet.config` in the ONNX
/// metadata, or a `config.json`), or of a bare feature config.
fn features_of(config_json: &str) -> PyResult<FeatureConfig> {
    let value: serde_json::Value = serde_json::from_str(config_json)
        .map_err(|e| value_error(format!("the model config is not JSON: {e}")))?;
    let features = value.get("features").cloned().unwrap_or(value);
    serde_json::from_value(features)
        .map_err(|e| value_error(format!("the model config has no valid features: {e}")))
}

/// The scenario files of a scene (folder, parquet or CSV) or of a folder of scenes.
#[pyfunction]
fn scene_paths(path: PathBuf) -> PyResult<Vec<PathBuf>> {
    let found = discover_scenes(&path).map_err(value_error)?;
    if let Some((_, error)) = found.unpaired.into_iter().next() {
        return Err(value_error(error));
    }
    if found.scenes.is_empty() {
        if let Ok(one) = SceneFiles::locate(&path) {
            return Ok(vec![one.scenario]);
        }
        return Err(value_error(format!("{}: no scenes", path.display())));
    }
    Ok(found.scenes.into_iter().map(|s| s.scenario).collect())
}

/// (name, tensor) → (shape, dtype, little-endian bytes); u32 indices become int64.
fn raw_tensor<'py>(py: Python<'py>, tensor: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    let flat = tensor.flatten_all().map_err(value_error)?;
    let (dtype, bytes): (&str, Vec<u8>) = match tensor.dtype() {
        DType::U32 => (
            "int64",
            flat.to_vec1::<u32>()
                .map_err(value_error)?
                .into_iter()
                .flat_map(|v| i64::from(v).to_le_bytes())
                .collect(),
        ),
        _ => (
            "float32",
            flat.to_dtype(DType::F32)
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(value_error)?
                .into_iter()
                .flat_map(f32::to_le_bytes)
                .collect(),
        ),
    };
    Ok((tensor.dims().to_vec(), dtype, PyBytes::new(py, &bytes))
        .into_pyobject(py)?
        .into_any())
}

/// One scene featurized for a model: `{"inputs": {name: (shape, dtype, bytes)},
/// "agents": [{scenario_id, track_id, object_type, origin, heading}]}` — the focal
/// agent, or with `multi_agent` the focal and every scored agent observed at t0, as
/// `prophnet-cli predict [--multi-agent]` featurizes them, padded to the config's
/// neighbour and polyline limits.
#[pyfunction]
#[pyo3(signature = (scene, config_json, multi_agent = false))]
fn featurize<'py>(
    py: Python<'py>,
    scene: PathBuf,
    config_json: &str,
    multi_agent: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let features = features_of(config_json)?;
    let files = SceneFiles::locate(&scene).map_err(value_error)?;
    let selection = if multi_agent {
        TargetSelection::FocalAndScored
    } else {
        TargetSelection::Focal
    };
    let samples = featurize_files(&files, &selection, &features).map_err(value_error)?;
    let batch = Batch::collate_padded(&samples, &features, &Device::Cpu).map_err(value_error)?;
    let mut named = vec![
        ("history", &batch.history),
        ("history_mask", &batch.history_mask),
        ("neighbors", &batch.neighbors),
        ("neighbor_mask", &batch.neighbor_mask),
        ("neighbor_valid", &batch.neighbor_valid),
        ("neighbor_types", &batch.neighbor_types),
        ("target_types", &batch.target_types),
    ];
    if !features.map_free() {
        named.extend([
            ("polylines", &batch.polylines),
            ("polyline_valid", &batch.polyline_valid),
            ("polyline_kinds", &batch.polyline_kinds),
            ("polyline_lane_types", &batch.polyline_lane_types),
            ("polyline_marks", &batch.polyline_marks),
            ("polyline_intersections", &batch.polyline_intersections),
        ]);
    }
    let inputs = PyDict::new(py);
    for (name, tensor) in named {
        inputs.set_item(name, raw_tensor(py, tensor)?)?;
    }
    let agents = PyList::empty(py);
    for meta in &batch.meta {
        let agent = PyDict::new(py);
        agent.set_item("scenario_id", &meta.scenario_id)?;
        agent.set_item("track_id", &meta.track_id)?;
        agent.set_item("object_type", meta.object_type.as_str())?;
        agent.set_item("origin", meta.origin)?;
        agent.set_item("heading", meta.heading)?;
        agents.append(agent)?;
    }
    let out = PyDict::new(py);
    out.set_item("inputs", inputs)?;
    out.set_item("agents", agents)?;
    Ok(out)
}

/// The ground truth a benchmark scores in one scene, in the form
/// `prophnet_metrics.score_submission` takes: `(scenario_id, {"focal_track_id": id,
/// "tracks": {track_id: [[x, y]] × horizon, or None without a future}})` — the focal
/// track, or with `multi_agent` every focal and scored track.
#[pyfunction]
#[pyo3(signature = (scene, horizon, multi_agent = false))]
fn ground_truth<'py>(
    py: Python<'py>,
    scene: PathBuf,
    horizon: usize,
    multi_agent: bool,
) -> PyResult<(String, Bound<'py, PyDict>)> {
    use prophnet_data::ObjectCategory;
    let files = SceneFiles::locate(&scene).map_err(value_error)?;
    let scenario = files.load_scenario().map_err(value_error)?;
    let invalid = |message: &str| value_error(format!("{}: {message}", files.scenario.display()));
    let t0 = scenario
        .current_step()
        .ok_or_else(|| invalid("no row is observed"))?;
    let tracks = PyDict::new(py);
    for track in &scenario.tracks {
        let is_focal = track.track_id == scenario.focal_track_id;
        let scored = multi_agent
            && matches!(
                track.category,
                ObjectCategory::Scored | ObjectCategory::Focal
            );
        if is_focal || scored {
            tracks.set_item(&track.track_id, track.positions_after(t0, horizon))?;
        }
    }
    let truth = PyDict::new(py);
    truth.set_item("focal_track_id", &scenario.focal_track_id)?;
    truth.set_item("tracks", tracks)?;
    Ok((scenario.scenario_id.clone(), truth))
}

#[pymodule]
fn _native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_function(wrap_pyfunction!(scene_paths, module)?)?;
    module.add_function(wrap_pyfunction!(featurize, module)?)?;
    module.add_function(wrap_pyfunction!(ground_truth, module)?)?;
    Ok(())
}
