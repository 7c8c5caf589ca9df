//! `prophnet._native`: scenes → the exported ONNX model's input tensors, exactly as
//! the Rust pipeline featurizes them (`prophnet_data::featurize_files` →
//! `PaddedSamples::to_limits`, the data of `Batch::collate_padded`), the agents'
//! frames, and the ground truth a benchmark scores. The Python package (`python/prophnet`) turns the raw bytes into numpy
//! arrays; the names and order are those of `prophnet_onnx::input_specs` (a test
//! checks them against the ONNX model's inputs).

use std::path::PathBuf;

use prophnet_data::config::AGENT_FEATURES;
use prophnet_data::padded::PaddedSamples;
use prophnet_data::{
    dataset::featurize_files, discover_scenes, FeatureConfig, SceneFiles, TargetSelection,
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

/// An f32 array as (shape, "float32", little-endian bytes).
fn float_array<'py>(
    py: Python<'py>,
    shape: &[usize],
    values: &[f32],
) -> PyResult<Bound<'py, PyAny>> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Ok((shape.to_vec(), "float32", PyBytes::new(py, &bytes))
        .into_pyobject(py)?
        .into_any())
}

/// u32 indices as (shape, "int64", little-endian bytes).
fn index_array<'py>(
    py: Python<'py>,
    shape: &[usize],
    values: &[u32],
) -> PyResult<Bound<'py, PyAny>> {
    let bytes: Vec<u8> = values
        .iter()
        .flat_map(|&v| i64::from(v).to_le_bytes())
        .collect();
    Ok((shape.to_vec(), "int64", PyBytes::new(py, &bytes))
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
    let padded = PaddedSamples::to_limits(&samples, &features).map_err(value_error)?;
    let (a, b, l) = (padded.agents, padded.neighbors, padded.polylines);
    let (t, p, f) = (
        features.history_steps,
        features.segments_per_polyline,
        features.segment_features(),
    );
    let six = AGENT_FEATURES;
    let inputs = PyDict::new(py);
    inputs.set_item("history", float_array(py, &[a, t, six], &padded.history)?)?;
    inputs.set_item(
        "history_mask",
        float_array(py, &[a, t], &padded.history_mask)?,
    )?;
    inputs.set_item(
        "neighbors",
        float_array(py, &[a, b, t, six], &padded.neighbor_states)?,
    )?;
    inputs.set_item(
        "neighbor_mask",
        float_array(py, &[a, b, t], &padded.neighbor_mask)?,
    )?;
    inputs.set_item(
        "neighbor_valid",
        float_array(py, &[a, b], &padded.neighbor_valid)?,
    )?;
    inputs.set_item(
        "neighbor_types",
        index_array(py, &[a, b], &padded.neighbor_types)?,
    )?;
    inputs.set_item("target_types", index_array(py, &[a], &padded.target_types)?)?;
    if !features.map_free() {
        inputs.set_item(
            "polylines",
            float_array(py, &[a, l, p, f], &padded.polyline_segments)?,
        )?;
        inputs.set_item(
            "polyline_valid",
            float_array(py, &[a, l], &padded.polyline_valid)?,
        )?;
        inputs.set_item(
            "polyline_kinds",
            index_array(py, &[a, l], &padded.polyline_kinds)?,
        )?;
        let lanes = index_array(py, &[a, l], &padded.polyline_lane_types)?;
        inputs.set_item("polyline_lane_types", lanes)?;
        inputs.set_item(
            "polyline_marks",
            index_array(py, &[a, l], &padded.polyline_marks)?,
        )?;
        let crossings = index_array(py, &[a, l], &padded.polyline_intersections)?;
        inputs.set_item("polyline_intersections", crossings)?;
    }
    let agents = PyList::empty(py);
    for meta in &padded.meta {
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
