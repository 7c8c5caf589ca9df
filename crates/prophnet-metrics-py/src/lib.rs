//! `import prophnet_metrics`: the official AV2 motion-forecasting metrics of the
//! `prophnet-metrics` crate for Python evaluation scripts — the same numbers as the
//! Rust crate and `prophnet-cli evaluate`, with SPEC's semantics (top-k by
//! probability, renormalised; j* = argmin FDE; minADE = ADE(j*); MR at > 2.0 m;
//! brier-minFDE = FDE(j*) + (1 − p_j*)²).
//!
//! Arrays are anything that iterates like numpy arrays of the documented shapes
//! (numpy arrays, nested lists); values are read as float64.

use std::collections::BTreeMap;
use std::path::PathBuf;

use ::prophnet_metrics as metrics;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn to_py_err(error: metrics::MetricsError) -> PyErr {
    PyValueError::new_err(error.to_string())
}

/// (K, H, 2) trajectories.
fn trajectories(value: &Bound<'_, PyAny>) -> PyResult<Vec<Vec<[f64; 2]>>> {
    let raw: Vec<Vec<Vec<f64>>> = value.extract()?;
    raw.into_iter().map(points).collect()
}

/// (H, 2) points.
fn points(raw: Vec<Vec<f64>>) -> PyResult<Vec<[f64; 2]>> {
    raw.into_iter()
        .map(|p| match p.as_slice() {
            [x, y] => Ok([*x, *y]),
            other => Err(PyValueError::new_err(format!(
                "a point has {} coordinates, expected 2",
                other.len()
            ))),
        })
        .collect()
}

fn agent_dict<'py>(py: Python<'py>, m: &metrics::AgentMetrics) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("minADE", m.min_ade)?;
    d.set_item("minFDE", m.min_fde)?;
    d.set_item("MR", f64::from(u8::from(m.miss)))?;
    d.set_item("brier_minFDE", m.brier_min_fde)?;
    d.set_item("minADE_best", m.min_ade_best)?;
    d.set_item("p_minFDE", m.p_min_fde)?;
    d.set_item("probability", m.probability)?;
    Ok(d)
}

/// Metrics of one agent at k: `trajectories` (K, H, 2), `probabilities` (K,),
/// `ground_truth` (H, 2) → dict with minADE, minFDE, MR, brier_minFDE,
/// minADE_best (the smallest ADE, as some peers report) and probability (of j*).
#[pyfunction]
#[pyo3(signature = (trajectories, probabilities, ground_truth, k = 6))]
fn agent_metrics<'py>(
    py: Python<'py>,
    trajectories: &Bound<'py, PyAny>,
    probabilities: Vec<f64>,
    ground_truth: Vec<Vec<f64>>,
    k: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let trajectories = self::trajectories(trajectories)?;
    let truth = points(ground_truth)?;
    let m = metrics::agent_metrics(&trajectories, &probabilities, &truth, k, "agent")
        .map_err(to_py_err)?;
    agent_dict(py, &m)
}

/// Dataset means over agents at several k (default 1 and 6): `update(...)` per
/// agent, `compute()` → {"minADE_1": …, "minFDE_6": …, "count": n}.
#[pyclass]
struct MetricsAccumulator {
    inner: metrics::MetricsAccumulator,
}

#[pymethods]
impl MetricsAccumulator {
    #[new]
    #[pyo3(signature = (ks = vec![1, 6]))]
    fn new(ks: Vec<usize>) -> Self {
        Self {
            inner: metrics::MetricsAccumulator::new(&ks),
        }
    }

    /// Adds one agent; returns its metrics per k as a list of dicts.
    #[pyo3(signature = (trajectories, probabilities, ground_truth, context = "agent"))]
    fn update<'py>(
        &mut self,
        py: Python<'py>,
        trajectories: &Bound<'py, PyAny>,
        probabilities: Vec<f64>,
        ground_truth: Vec<Vec<f64>>,
        context: &str,
    ) -> PyResult<Vec<Bound<'py, PyDict>>> {
        let trajectories = self::trajectories(trajectories)?;
        let truth = points(ground_truth)?;
        let per_k = self
            .inner
            .update(&trajectories, &probabilities, &truth, context)
            .map_err(to_py_err)?;
        per_k.iter().map(|m| agent_dict(py, m)).collect()
    }

    /// The means so far, keyed like `prophnet-cli evaluate --json`.
    fn compute(&self) -> BTreeMap<String, f64> {
        let result = self.inner.compute();
        let mut flat = result.to_flat();
        flat.insert("count".into(), result.count as f64);
        flat
    }
}

/// Joint (multi-agent) metrics of one scenario at k: `agents` (A, W, H, 2) — agent
/// a's trajectory in world w —, `world_probabilities` (W,), `ground_truth`
/// (A, H, 2) → dict with avgMinADE, avgMinFDE, actorMR, avgBrierMinFDE (over the
/// world with the lowest mean FDE).
#[pyfunction]
#[pyo3(signature = (agents, world_probabilities, ground_truth, k = 6))]
fn joint_metrics<'py>(
    py: Python<'py>,
    agents: &Bound<'py, PyAny>,
    world_probabilities: Vec<f64>,
    ground_truth: &Bound<'py, PyAny>,
    k: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let raw: Vec<Bound<'py, PyAny>> = agents.try_iter()?.collect::<PyResult<_>>()?;
    let agents: Vec<Vec<Vec<[f64; 2]>>> = raw
        .iter()
        .map(|a| self::trajectories(a))
        .collect::<PyResult<_>>()?;
    let truth: Vec<Vec<[f64; 2]>> = self::trajectories(ground_truth)?;
    let m = metrics::joint_metrics(&agents, &world_probabilities, &truth, k, "scenario")
        .map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("avgMinADE", m.avg_min_ade)?;
    d.set_item("avgMinFDE", m.avg_min_fde)?;
    d.set_item("actorMR", m.actor_miss_rate)?;
    d.set_item("avgBrierMinFDE", m.avg_brier_min_fde)?;
    Ok(d)
}

type PySubmission = BTreeMap<String, BTreeMap<String, (Vec<Vec<[f64; 2]>>, Vec<f64>)>>;

/// Reads and validates an AV2 submission parquet → {scenario_id: {track_id:
/// (trajectories (K, H, 2) as nested lists, probabilities (K,))}}.
#[pyfunction]
#[pyo3(signature = (path, horizon = 60))]
fn read_submission(path: PathBuf, horizon: usize) -> PyResult<PySubmission> {
    let submission = metrics::columnar::read_parquet(&path, horizon).map_err(to_py_err)?;
    Ok(submission
        .scenarios
        .into_iter()
        .map(|(sid, s)| {
            let tracks = s
                .tracks
                .into_iter()
                .map(|(tid, t)| (tid, (t.trajectories, t.probabilities)))
                .collect();
            (sid, tracks)
        })
        .collect())
}

/// The submission dict of `write_submission` as the library's type.
fn submission_from_dict(submission: &Bound<'_, PyDict>) -> PyResult<metrics::Submission> {
    let mut out = metrics::Submission::default();
    for (scenario_id, tracks) in submission.iter() {
        let scenario_id: String = scenario_id.extract()?;
        let tracks = tracks.cast::<PyDict>()?;
        for (track_id, value) in tracks.iter() {
            let track_id: String = track_id.extract()?;
            let (raw_trajectories, probabilities): (Bound<'_, PyAny>, Vec<f64>) =
                value.extract()?;
            out.insert(
                &scenario_id,
                &track_id,
                metrics::TrackPrediction {
                    trajectories: trajectories(&raw_trajectories)?,
                    probabilities,
                },
            );
        }
    }
    Ok(out)
}

/// Scores a whole submission against the ground truth with the library's scoring
/// loop (`prophnet_metrics::score`, what `prophnet-cli evaluate` runs).
/// `submission`: {scenario_id: {track_id: (trajectories (K, H, 2), probabilities (K,))}}
/// as `read_submission` returns it; `ground_truth`: {scenario_id: {"focal_track_id":
/// str, "tracks": {track_id: (H, 2) future, or None where the scene lacks it}}} with the
/// focal and scored tracks. → the single-agent means keyed like `evaluate --json`
/// (`minFDE_6`, …, `count`), or with `multi_agent` the joint ones (`avgMinFDE_6`, …),
/// plus `scenes_without_ground_truth`.
#[pyfunction]
#[pyo3(signature = (submission, ground_truth, multi_agent = false, allow_missing = false))]
fn score_submission(
    submission: &Bound<'_, PyDict>,
    ground_truth: &Bound<'_, PyDict>,
    multi_agent: bool,
    allow_missing: bool,
) -> PyResult<BTreeMap<String, f64>> {
    use metrics::score::{ScenarioTruth, ScoreOptions, SubmissionScorer};
    let submission = submission_from_dict(submission)?;
    let options = ScoreOptions {
        multi_agent,
        allow_missing,
    };
    let mut scorer = SubmissionScorer::new(&submission, options);
    for (scenario_id, scenario) in ground_truth.iter() {
        let scenario_id: String = scenario_id.extract()?;
        let scenario = scenario.cast::<PyDict>()?;
        let focal_track_id: String = scenario
            .get_item("focal_track_id")?
            .ok_or_else(|| PyValueError::new_err(format!("scenario {scenario_id}: no focal_track_id")))?
            .extract()?;
        let tracks_value = scenario
            .get_item("tracks")?
            .ok_or_else(|| PyValueError::new_err(format!("scenario {scenario_id}: no tracks")))?;
        let mut tracks = Vec::new();
        for (track_id, future) in tracks_value.cast::<PyDict>()?.iter() {
            let track_id: String = track_id.extract()?;
            let future = if future.is_none() {
                None
            } else {
                Some(points(future.extract()?)?)
            };
            tracks.push((track_id, future));
        }
        scorer
            .add(&ScenarioTruth {
                scenario_id,
                focal_track_id,
                tracks,
            })
            .map_err(to_py_err)?;
    }
    let score = scorer.finish().map_err(to_py_err)?;
    let mut flat = BTreeMap::new();
    if let Some(single) = &score.single {
        flat = single.to_flat();
        flat.insert("count".into(), single.count as f64);
    }
    if let Some(joint) = &score.joint {
        for (k, m) in [(1, joint.at_1), (6, joint.at_6)] {
            flat.insert(format!("avgMinADE_{k}"), m.avg_min_ade);
            flat.insert(format!("avgMinFDE_{k}"), m.avg_min_fde);
            flat.insert(format!("actorMR_{k}"), m.actor_miss_rate);
            flat.insert(format!("avgBrierMinFDE_{k}"), m.avg_brier_min_fde);
        }
        flat.insert("count".into(), joint.count as f64);
    }
    flat.insert(
        "scenes_without_ground_truth".into(),
        score.without_truth.len() as f64,
    );
    Ok(flat)
}

/// Validates and writes an AV2 submission parquet from {scenario_id: {track_id:
/// (trajectories (K, H, 2), probabilities (K,))}} (map frame); nothing is written
/// when it is invalid.
#[pyfunction]
#[pyo3(signature = (submission, path, horizon = 60))]
fn write_submission(submission: &Bound<'_, PyDict>, path: PathBuf, horizon: usize) -> PyResult<()> {
    let out = submission_from_dict(submission)?;
    metrics::columnar::write_parquet(&out, &path, horizon).map_err(to_py_err)
}

#[pymodule]
fn prophnet_metrics(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_function(wrap_pyfunction!(agent_metrics, module)?)?;
    module.add_function(wrap_pyfunction!(joint_metrics, module)?)?;
    module.add_function(wrap_pyfunction!(read_submission, module)?)?;
    module.add_function(wrap_pyfunction!(write_submission, module)?)?;
    module.add_function(wrap_pyfunction!(score_submission, module)?)?;
    module.add_class::<MetricsAccumulator>()?;
    module.add("MISS_THRESHOLD_M", metrics::MISS_THRESHOLD_M)?;
    Ok(())
}
