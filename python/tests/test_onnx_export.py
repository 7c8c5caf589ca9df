"""The exported ONNX model checked by runtimes that are not ours: ``onnx.checker``
and ONNX Runtime (CPU) against candle's answers, and the Python post-processing
against the Rust one. ``.ci/run`` writes the models and candle's answers with
``cargo run -p prophnet-onnx --example onnx_reference`` into the folder named by
PROPHNET_ONNX_REFERENCE (one subfolder per model: ``model.onnx`` +
``reference.json``); without it every test here is skipped, saying so.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from prophnet import Selection, forecast_agents, mode_ranking, rank_modes, select_candidates, to_map_frame

TOLERANCE = 1e-4
REFERENCE_ENV = "PROPHNET_ONNX_REFERENCE"


def reference_folders():
    root = os.environ.get(REFERENCE_ENV)
    if not root:
        return []
    folders = sorted(p for p in Path(root).iterdir() if (p / "model.onnx").is_file())
    assert folders, f"{REFERENCE_ENV}={root} holds no model.onnx folders"
    return folders


FOLDERS = reference_folders()
needs_reference = pytest.mark.skipif(
    not FOLDERS,
    reason=f"SKIPPED: {REFERENCE_ENV} is not set (.ci/run writes the exported models and candle's answers)",
)
parametrize = pytest.mark.parametrize("folder", FOLDERS, ids=[p.name for p in FOLDERS])


def load(folder):
    reference = json.loads((folder / "reference.json").read_text())

    def array(entry):
        dtype = np.int64 if entry["dtype"] == "int64" else np.float32
        return np.asarray(entry["data"], dtype).reshape(entry["shape"])

    inputs = {name: array(entry) for name, entry in reference["inputs"].items()}
    outputs = {name: array(entry) for name, entry in reference["outputs"].items()}
    return reference, inputs, outputs


def session(folder):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    return ort.InferenceSession(str(folder / "model.onnx"), options, providers=["CPUExecutionProvider"])


def run_all(folder, inputs):
    """Every output of the model in ``folder`` by name."""
    sess = session(folder)
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(None, inputs)))


@needs_reference
@parametrize
def test_onnx_checker_accepts_the_model(folder):
    import onnx

    model = onnx.load(str(folder / "model.onnx"))
    onnx.checker.check_model(model, full_check=True)
    assert [op.version for op in model.opset_import if op.domain in ("", "ai.onnx")] == [17]
    assert all(node.domain in ("", "ai.onnx") for node in model.graph.node), "custom operators"
    metadata = {p.key: p.value for p in model.metadata_props}
    assert json.loads(metadata["prophnet.config"])["num_modes"] == int(metadata["prophnet.num_modes"])
    agents_axis = model.graph.input[0].type.tensor_type.shape.dim[0]
    assert agents_axis.dim_param == "agents"


@needs_reference
@parametrize
def test_onnx_runtime_equals_candle(folder):
    _, inputs, expected = load(folder)
    got = run_all(folder, inputs)
    for name, want in expected.items():
        assert got[name].shape == want.shape, name
        diff = float(np.max(np.abs(got[name] - want)))
        assert diff < TOLERANCE, f"{folder.name}: {name}: max |ORT - candle| = {diff}"


@needs_reference
@parametrize
def test_one_agent_alone_equals_it_in_a_batch(folder):
    # The agents axis is dynamic and agents do not interact inside the graph.
    _, inputs, _ = load(folder)
    sess = session(folder)
    full = sess.run(["trajectories"], inputs)[0]
    last = {name: value[-1:] for name, value in inputs.items()}
    alone = sess.run(["trajectories"], last)[0]
    assert float(np.max(np.abs(alone[0] - full[-1]))) < TOLERANCE


@needs_reference
@parametrize
def test_python_nms_selects_what_rust_selects(folder):
    reference, _, outputs = load(folder)
    config = reference["config"]
    heads, keep = config["num_hydra_heads"], config["num_modes"]
    for agent, want in enumerate(reference["agents"]):
        selection = select_candidates(
            outputs["trajectories"][agent], outputs["probabilities"][agent], keep, heads > 1, config["nms_threshold"]
        )
        assert selection.indices == want["nms_indices"], f"agent {agent}"
        np.testing.assert_allclose(selection.probabilities, want["nms_probabilities"], atol=1e-6)
        kept = outputs["trajectories"][agent][want["indices"]]
        assert float(np.max(np.abs(kept - np.asarray(want["trajectories"], np.float32)))) < 1e-5


@needs_reference
@parametrize
def test_onnx_runtime_then_nms_gives_what_predict_gives(folder):
    from prophnet import read_metadata

    reference, inputs, _ = load(folder)
    outputs = run_all(folder, inputs)
    metadata = read_metadata(folder / "model.onnx")
    for agent, (forecast, want) in enumerate(zip(forecast_agents(outputs, metadata, inputs), reference["agents"])):
        assert forecast["indices"] == want["indices"], f"agent {agent}"
        np.testing.assert_allclose(forecast["probabilities"], want["probabilities"], atol=TOLERANCE)
        diff = float(np.max(np.abs(forecast["trajectories"] - np.asarray(want["trajectories"], np.float32))))
        assert diff < TOLERANCE, f"agent {agent}: {diff}"
        if "map_frame" in want:
            mapped = to_map_frame(np.asarray(want["trajectories"], np.float32), want["origin"], want["heading"])
            np.testing.assert_allclose(mapped, np.asarray(want["map_frame"]), atol=1e-6)


@needs_reference
@parametrize
def test_featurize_gives_the_exact_inputs_of_the_rust_pipeline(folder):
    import prophnet

    reference, inputs, _ = load(folder)
    if reference["scenes"] is None:
        pytest.skip(f"{folder.name}: random inputs, no scenes to featurize")
    config_json = json.dumps(reference["config"])
    featurized = [
        prophnet.featurize(scene, config_json, reference["multi_agent"])
        for scene in prophnet.scene_paths(reference["scenes"])
    ]
    names = [i.name for i in session(folder).get_inputs()]
    assert sorted(featurized[0]["inputs"]) == sorted(names)
    for name in names:
        ours = np.concatenate([f["inputs"][name] for f in featurized])
        assert ours.dtype == inputs[name].dtype and ours.shape == inputs[name].shape, name
        assert np.array_equal(ours, inputs[name]), f"{folder.name}: {name} differs"
    agents = [a for f in featurized for a in f["agents"]]
    assert [a["track_id"] for a in agents] == [a["track_id"] for a in reference["agents"]]
    assert [a["origin"] for a in agents] == [a["origin"] for a in reference["agents"]]


def test_nms_keeps_distant_endpoints_and_fills_up_with_suppressed_ones():
    # Candidates 0 and 1 end 1 m apart (threshold 2 m): 1 is suppressed, then used to fill up.
    trajectories = np.zeros((4, 3, 2), np.float32)
    trajectories[:, -1, :] = [[0, 0], [1, 0], [10, 0], [20, 0]]
    probabilities = np.asarray([0.4, 0.3, 0.2, 0.1], np.float32)
    assert select_candidates(trajectories, probabilities, 2, True, 2.0).indices == [0, 2]
    assert select_candidates(trajectories, probabilities, 4, True, 2.0).indices == [0, 1, 2, 3]
    # Without NMS the most probable; ties go to the earlier index.
    tied = np.asarray([0.25, 0.25, 0.25, 0.25], np.float32)
    chosen = select_candidates(trajectories, tied, 2, False, 2.0)
    assert chosen.indices == [0, 1]
    np.testing.assert_allclose(chosen.probabilities, [0.5, 0.5])


def test_the_constant_velocity_prior_promotes_the_mode_that_carries_on():
    # The Rust test's case (crates/prophnet-model/tests/mode_ranking.rs): 10 m/s for
    # 6 s ends at (60, 0); the classifier prefers a stop at (20, 0).
    steps = np.arange(1, 61, dtype=np.float32)[:, None] / 60
    trajectories = np.stack([steps * [20.0, 0.0], steps * [59.0, 0.0]]).astype(np.float32)
    chosen = Selection(indices=[0, 1], probabilities=np.asarray([0.7, 0.3], np.float32))
    ranked = rank_modes(chosen, trajectories, [10.0, 0.0], 4.0)
    assert ranked.indices == [1, 0]
    first, second = 0.3 * np.exp(-1 / 32), 0.7 * np.exp(-1600 / 32)
    np.testing.assert_allclose(ranked.probabilities[0], first / (first + second), atol=1e-6)
    assert rank_modes(chosen, trajectories, [10.0, 0.0], None) is chosen
    # Weights that all underflow keep the order of the distances.
    far = np.stack([steps * [x, 0.0] for x in (500.0, 300.0, 400.0)]).astype(np.float32)
    three = Selection(indices=[0, 1, 2], probabilities=np.asarray([0.5, 0.2, 0.3], np.float32))
    assert rank_modes(three, far, [0.0, 0.0], 1.0).indices == [1, 2, 0]
    assert mode_ranking({}) is None
    assert mode_ranking({"mode_ranking": {"constant_velocity_prior": {"sigma": 4.0}}}) == 4.0
    with pytest.raises(ValueError, match="mode_ranking"):
        mode_ranking({"mode_ranking": "lottery"})
