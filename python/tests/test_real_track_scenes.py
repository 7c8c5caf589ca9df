"""``scripts/real-track-scenes.py`` (issue #29: real tracks as training targets) on the
real AV2 scenes: each derived scene makes one fully observed, unscored track the focal
target, its own focal and scored tracks unscored, the rest unchanged, and its map a
link to the original; the held-out city never appears; an output folder inside the
repository is refused. Needs PROPHNET_REAL_DATA and pyarrow; skipped, saying so,
without them. The derived scenes are licensed data: written to a temporary folder.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "real-track-scenes.py"
REAL = os.environ.get("PROPHNET_REAL_DATA")

pq = pytest.importorskip("pyarrow.parquet", reason="SKIPPED: pyarrow is not installed")
needs_real = pytest.mark.skipif(
    not REAL, reason="SKIPPED: needs PROPHNET_REAL_DATA (.ci/run sets it)"
)


def run_script(*args):
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True
    )


@needs_real
def test_each_derived_scene_targets_one_unscored_fully_observed_track(tmp_path):
    scenes = Path(REAL) / "av2"
    done = run_script(scenes, tmp_path / "out", "--leave-out-city", "austin")
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    summary, derived = lines[-1], lines[:-1]
    assert summary["derived_scenes"] == len(derived) > 0
    assert all(d["city"] != "austin" for d in derived)
    for d in derived:
        new_id = f"{d['scene']}-track-{d['track']}"
        folder = tmp_path / "out" / new_id
        table = pq.read_table(folder / f"scenario_{new_id}.parquet").to_pydict()
        original = pq.read_table(
            scenes / d["scene"] / f"scenario_{d['scene']}.parquet"
        ).to_pydict()
        assert len(table["track_id"]) == len(original["track_id"])
        assert set(table["scenario_id"]) == {new_id}
        assert set(table["focal_track_id"]) == {d["track"]}
        before = dict(zip(original["track_id"], original["object_category"]))
        after = dict(zip(table["track_id"], table["object_category"]))
        # The target was neither focal nor scored, and is observed at every step.
        assert before[d["track"]] < 2
        assert table["track_id"].count(d["track"]) == 110
        for track, category in after.items():
            if track == d["track"]:
                assert category == 3
            elif before[track] >= 2:
                assert category == 1, "a focal or scored track stays a target"
            else:
                assert category == before[track]
        # Positions are the original's, row for row.
        assert table["position_x"] == original["position_x"]
        link = folder / f"log_map_archive_{new_id}.json"
        assert link.is_symlink()
        assert link.resolve() == (scenes / d["scene"] / f"log_map_archive_{d['scene']}.json").resolve()


@needs_real
def test_an_output_folder_inside_the_repository_is_refused():
    done = run_script(Path(REAL) / "av2", ROOT / "real-tracks-must-not-exist")
    assert done.returncode == 2
    assert "inside the repository" in done.stderr
    assert not (ROOT / "real-tracks-must-not-exist").exists()


@needs_real
def test_a_shifted_window_moves_the_scene_later_and_keeps_the_target_future(tmp_path):
    scenes = Path(REAL) / "av2"
    done = run_script(scenes, tmp_path / "out", "--leave-out-city", "austin", "--shifts", "0,20")
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    derived = lines[:-1]
    assert sorted({d["shift"] for d in derived}) == [0, 20]
    assert sum(d["shift"] == 20 for d in derived) == sum(d["shift"] == 0 for d in derived)
    for d in (d for d in derived if d["shift"] == 20):
        new_id = f"{d['scene']}-track-{d['track']}-shift-20"
        table = pq.read_table(tmp_path / "out" / new_id / f"scenario_{new_id}.parquet").to_pydict()
        original = pq.read_table(
            scenes / d["scene"] / f"scenario_{d['scene']}.parquet"
        ).to_pydict()
        rows = zip(table["track_id"], table["timestep"], table["position_x"], table["observed"])
        shifted = {(track, step): (x, observed) for track, step, x, observed in rows}
        for track, step, x in zip(
            original["track_id"], original["timestep"], original["position_x"]
        ):
            if step + 20 < 110:
                # Every row moved 20 steps later; the history is the rows up to step 49.
                assert shifted[(track, step + 20)] == (x, step + 20 <= 49)
        assert all(step >= 20 for step in table["timestep"])
        assert len(table["timestep"]) == sum(step + 20 < 110 for step in original["timestep"])
        # The target is observed from step 20 to the horizon: its 6 s future is whole.
        target_steps = [s for t, s in zip(table["track_id"], table["timestep"]) if t == d["track"]]
        assert sorted(target_steps) == list(range(20, 110))
        assert set(table["focal_track_id"]) == {d["track"]}


@needs_real
def test_a_shift_past_t0_is_refused(tmp_path):
    done = run_script(Path(REAL) / "av2", tmp_path / "out", "--shifts", "0,50")
    assert done.returncode == 2
    assert "0-49" in done.stderr
    assert not (tmp_path / "out").exists()
