"""prophnet_metrics from Python: the same numbers as av2's own functions where av2 is
installed, and as the reference computed here with numpy (SPEC's semantics) always."""

import numpy as np
import pytest

import prophnet_metrics as pm

try:  # av2-api, where installed
    from av2.datasets.motion_forecasting.eval import metrics as av2_metrics
except ImportError:  # pragma: no cover - depends on the machine
    av2_metrics = None


def reference(trajectories, probabilities, truth, k):
    """Top-k by probability (stable), renormalised; j* = argmin FDE."""
    order = np.argsort(-probabilities, kind="stable")[:k]
    kept = trajectories[order]
    p = probabilities[order] / probabilities[order].sum()
    errors = np.linalg.norm(kept - truth[None], axis=-1)  # (k, H)
    fde = errors[:, -1]
    j = int(np.argmin(fde))
    return {
        "minADE": errors[j].mean(),
        "minFDE": fde[j],
        "MR": float(fde[j] > 2.0),
        "brier_minFDE": fde[j] + (1.0 - p[j]) ** 2,
        "minADE_best": errors.mean(axis=1).min(),
    }


def random_case(rng, modes=6, steps=60):
    truth = np.cumsum(rng.normal(1.0, 0.3, size=(steps, 2)), axis=0)
    trajectories = truth[None] + rng.normal(0.0, 1.5, size=(modes, steps, 2)).cumsum(axis=1) * 0.1
    raw = rng.random(modes) + 1e-3
    return trajectories, raw / raw.sum(), truth


@pytest.mark.parametrize("k", [1, 6])
def test_agent_metrics_match_the_reference(k):
    rng = np.random.default_rng(7)
    for _ in range(200):
        trajectories, probabilities, truth = random_case(rng)
        got = pm.agent_metrics(trajectories, probabilities, truth, k=k)
        want = reference(trajectories, probabilities, truth, k)
        for key, value in want.items():
            assert got[key] == pytest.approx(value, abs=1e-9), key


def test_float32_arrays_and_lists_are_accepted():
    rng = np.random.default_rng(8)
    trajectories, probabilities, truth = random_case(rng)
    a = pm.agent_metrics(trajectories.astype(np.float32), probabilities, truth.astype(np.float32))
    b = pm.agent_metrics(trajectories.astype(np.float32).tolist(), list(probabilities), truth.astype(np.float32).tolist())
    assert a == b


@pytest.mark.skipif(av2_metrics is None, reason="av2 is not installed: compared with the numpy reference only")
def test_agent_metrics_match_av2():  # pragma: no cover - needs av2
    rng = np.random.default_rng(9)
    trajectories, probabilities, truth = random_case(rng)
    ade = av2_metrics.compute_ade(trajectories, truth)
    fde = av2_metrics.compute_fde(trajectories, truth)
    j = int(np.argmin(fde))
    got = pm.agent_metrics(trajectories, probabilities, truth, k=6)
    assert got["minFDE"] == pytest.approx(fde[j])
    assert got["minADE"] == pytest.approx(ade[j])
    missed = av2_metrics.compute_is_missed_prediction(trajectories, truth)
    assert got["MR"] == float(missed[j])


def test_dataset_accumulation_means():
    rng = np.random.default_rng(10)
    dataset = pm.MetricsAccumulator()
    cases = [random_case(rng) for _ in range(25)]
    for case in cases:
        dataset.update(*case)
    result = dataset.compute()
    assert result["count"] == 25
    for k in (1, 6):
        refs = [reference(*case, k) for case in cases]
        assert result[f"minFDE_{k}"] == pytest.approx(np.mean([r["minFDE"] for r in refs]))
        assert result[f"minADE_{k}"] == pytest.approx(np.mean([r["minADE"] for r in refs]))
        assert result[f"MR_{k}"] == pytest.approx(np.mean([r["MR"] for r in refs]))
        assert result[f"brier_minFDE_{k}"] == pytest.approx(np.mean([r["brier_minFDE"] for r in refs]))


def test_joint_metrics_take_the_world_with_the_lowest_mean_fde():
    rng = np.random.default_rng(11)
    agents, worlds, steps = 3, 6, 60
    truth = np.cumsum(rng.normal(1.0, 0.3, size=(agents, steps, 2)), axis=1)
    predictions = truth[:, None] + rng.normal(0.0, 2.0, size=(agents, worlds, steps, 2))
    raw = rng.random(worlds) + 1e-3
    p = raw / raw.sum()
    got = pm.joint_metrics(predictions, p, truth, k=6)
    errors = np.linalg.norm(predictions - truth[:, None], axis=-1)  # (A, W, H)
    mean_fde = errors[:, :, -1].mean(axis=0)
    w = int(np.argmin(mean_fde))
    assert got["avgMinFDE"] == pytest.approx(mean_fde[w])
    assert got["avgMinADE"] == pytest.approx(errors[:, w].mean())
    assert got["actorMR"] == pytest.approx((errors[:, w, -1] > 2.0).mean())
    assert got["avgBrierMinFDE"] == pytest.approx(mean_fde[w] + (1 - p[w]) ** 2)


def test_submission_round_trip_and_validation(tmp_path):
    rng = np.random.default_rng(12)
    trajectories, probabilities, _ = random_case(rng)
    submission = {"scene-1": {"17": (trajectories, probabilities)}}
    path = tmp_path / "sub.parquet"
    pm.write_submission(submission, str(path))
    back = pm.read_submission(str(path))
    got_t, got_p = back["scene-1"]["17"]
    np.testing.assert_allclose(np.array(got_t), trajectories)
    np.testing.assert_allclose(got_p, probabilities)
    # Probabilities that do not sum to 1: an error, and no file.
    bad = tmp_path / "bad.parquet"
    with pytest.raises(ValueError, match="sum to"):
        pm.write_submission({"s": {"1": (trajectories, probabilities * 0.5)}}, str(bad))
    assert not bad.exists()
    with pytest.raises(ValueError, match="not a readable parquet"):
        bad.write_bytes(b"junk")
        pm.read_submission(str(bad))


def test_bad_inputs_are_value_errors():
    with pytest.raises(ValueError):
        pm.agent_metrics([[[0.0, 0.0]]], [1.5], [[0.0, 0.0]])
    with pytest.raises(ValueError):
        pm.agent_metrics([[[0.0, 0.0, 1.0]]], [1.0], [[0.0, 0.0]])


def test_score_submission_is_the_library_loop_single_and_multi_agent():
    rng = np.random.default_rng(3)
    submission, truth, accumulator = {}, {}, pm.MetricsAccumulator()
    for s in range(5):
        trajectories, probabilities, future = random_case(rng)
        other_trajectories, _, other_future = random_case(rng)
        sid = f"scene-{s}"
        submission[sid] = {
            "focal": (trajectories, probabilities),
            "other": (other_trajectories, probabilities),
        }
        truth[sid] = {"focal_track_id": "focal", "tracks": {"focal": future, "other": other_future}}
        accumulator.update(trajectories, probabilities, future)
    # A test-split scene: no future, not scored.
    submission["test"] = {"focal": (trajectories, probabilities)}
    truth["test"] = {"focal_track_id": "focal", "tracks": {"focal": None}}
    single = pm.score_submission(submission, truth)
    expected = accumulator.compute()
    for key, value in expected.items():
        assert single[key] == pytest.approx(value, abs=1e-12), key
    assert single["scenes_without_ground_truth"] == 1
    multi = pm.score_submission(submission, truth, multi_agent=True)
    assert multi["count"] == 5 and multi["avgMinFDE_6"] > 0
    # A scenario without a prediction is an error unless allowed.
    truth["unpredicted"] = {"focal_track_id": "focal", "tracks": {"focal": future}}
    with pytest.raises(ValueError, match="no prediction"):
        pm.score_submission(submission, truth)
    assert pm.score_submission(submission, truth, allow_missing=True)["count"] == 5
