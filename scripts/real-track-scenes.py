#!/usr/bin/env python3
"""Real AV2 tracks as training targets (issue #29, item 3: "fine-tuning on real tracks").

    python3 scripts/real-track-scenes.py AV2_SCENES OUT [--leave-out-city CITY ...]
        [--link-into SPLIT --copies K] [--shifts 0,4,8,...]

For every real AV2 scene under AV2_SCENES (e.g. ../shared/fixtures/av2) outside the
left-out cities, and every track of it that is observed over all 110 steps and is
neither the focal track nor a scored one, this writes one derived scene into OUT: the
same scene with that track made the focal track (category 3) and the scene's own focal
and scored tracks made unscored (category 1), so that training's targets (focal +
scored) are exactly the new track. The scene's focal and scored tracks stay in as
neighbours (their history only); their futures are never a target, so a model trained
on OUT may still be scored on these scenes' focal and scored tracks.

The map is a symbolic link to the original (read in place). The derived parquet is
licensed data: OUT must lie outside the repository, like every scene made from the
real files. With --link-into, each derived scene is also linked K times into the
training split folder SPLIT (`real-<copy>-<id>`: each copy its own scene and cache
entry), as scripts/real-roads-loco.sh and scripts/train-real-roads.sh do with
REAL_TRACKS=K. Prints one JSON line per scene and a summary line.

With --shifts S1,S2,... each track gives one derived scene per shift S (in steps,
default 0 alone): the whole scene moved S steps later on its timeline, so its t0 falls
S steps (S / 10 s) earlier in the real drive — the first S steps of every track are
missing (the target's history is 5 s − S/10 long) and the rows past the last step are
dropped. The target's 6 s future stays fully known (it is observed over all 110
steps), so every window trains the mode ranking too; a track gives as many distinct
samples of real motion as there are shifts, not copies of one. Shift 0 is the scene
above (same id); shift S > 0 is named `<scene>-track-<id>-shift-<S>`.
"""
import argparse
import json
import os
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

STEPS = 110
T0 = 49
DYNAMIC = {"vehicle", "bus", "cyclist", "motorcyclist", "pedestrian"}


def link_copies(scene: Path, split: Path, copies: int) -> None:
    """`copies` links to `scene` in `split`, named `real-<copy>-<id>` (the copy
    zero-padded to the width of `copies`, as `seq -w` does)."""
    width = len(str(copies))
    for copy in range(1, copies + 1):
        link = split / f"real-{copy:0{width}d}-{scene.name}"
        if link.is_symlink() or link.exists():
            link.unlink()
        os.symlink(scene, link)


def write_derived(derived: pa.Table, shift: int, new_id: str, target: str, map_file: Path, out: Path) -> None:
    """Writes `derived` (the target made focal) as scene `new_id` under `out`, moved
    `shift` steps later on its timeline (rows past the last step dropped), with a link
    to the real map."""
    if shift:
        step_type = derived.schema.field("timestep").type
        timesteps = pc.add(derived.column("timestep"), pa.scalar(shift, step_type))
        derived = derived.set_column(derived.schema.get_field_index("timestep"), "timestep", timesteps)
        derived = derived.filter(pc.less(derived.column("timestep"), pa.scalar(STEPS, step_type)))
        # The history is the rows up to t0, whatever they were before.
        observed = pc.less_equal(derived.column("timestep"), pa.scalar(T0, step_type))
        derived = derived.set_column(derived.schema.get_field_index("observed"), "observed", observed)
    for name, value in (("focal_track_id", target), ("scenario_id", new_id)):
        derived = derived.set_column(
            derived.schema.get_field_index(name),
            name,
            pa.array([value] * derived.num_rows, pa.string()),
        )
    folder = out / new_id
    folder.mkdir(exist_ok=True)
    pq.write_table(derived, folder / f"scenario_{new_id}.parquet")
    link = folder / f"log_map_archive_{new_id}.json"
    if link.is_symlink() or link.exists():
        link.unlink()
    os.symlink(map_file.resolve(), link)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--leave-out-city", action="append", default=[])
    parser.add_argument("--link-into", type=Path, help="a training split folder")
    parser.add_argument("--copies", type=int, default=1, help="links per derived scene")
    parser.add_argument(
        "--shifts", default="0",
        help="comma-separated shifts in steps (0-49): one derived scene per track and shift",
    )
    args = parser.parse_args()
    try:
        shifts = sorted({int(value) for value in args.shifts.split(",")})
    except ValueError:
        print(f"error: --shifts {args.shifts!r}: expected comma-separated integers", file=sys.stderr)
        return 2
    if not shifts or shifts[0] < 0 or shifts[-1] > T0:
        print(f"error: --shifts {args.shifts!r}: each shift must lie in 0-{T0} (t0 is step {T0})", file=sys.stderr)
        return 2
    repo = Path(__file__).resolve().parent.parent
    out = args.out.resolve()
    if out == repo or repo in out.parents:
        print(f"error: {out} is inside the repository; derived real scenes are licensed data", file=sys.stderr)
        return 2
    parquets = sorted(args.scenes.rglob("scenario_*.parquet"))
    if not parquets:
        print(f"error: no scenario_*.parquet under {args.scenes}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    written = 0
    for parquet in parquets:
        scene_id = parquet.stem[len("scenario_"):]
        map_file = parquet.with_name(f"log_map_archive_{scene_id}.json")
        table = pq.read_table(parquet)
        city = table.column("city")[0].as_py()
        if city in args.leave_out_city:
            continue
        tracks = table.column("track_id").to_pylist()
        categories = table.column("object_category").to_pylist()
        types = table.column("object_type").to_pylist()
        steps: dict[str, int] = {}
        for track in tracks:
            steps[track] = steps.get(track, 0) + 1
        category_of = dict(zip(tracks, categories))
        type_of = dict(zip(tracks, types))
        targets = [
            t for t in sorted(steps)
            if steps[t] == STEPS and category_of[t] < 2 and type_of[t] in DYNAMIC
        ]
        for target in targets:
            new_categories = [
                3 if t == target else (1 if c >= 2 else c) for t, c in zip(tracks, categories)
            ]
            derived = table.set_column(
                table.schema.get_field_index("object_category"),
                "object_category",
                pa.array(new_categories, pa.int64()),
            )
            for shift in shifts:
                new_id = f"{scene_id}-track-{target}" + (f"-shift-{shift}" if shift else "")
                write_derived(derived, shift, new_id, target, map_file, out)
                print(json.dumps({"scene": scene_id, "city": city, "track": target, "type": type_of[target], "shift": shift}))
                written += 1
                if args.link_into:
                    link_copies(out / new_id, args.link_into, args.copies)
    print(json.dumps({"derived_scenes": written, "out": str(out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
