#!/usr/bin/env bash
# Trains the shipped AV2 model (fixtures/model) on traffic simulated on every real
# map in ../shared (issue #29; fixtures/model/TRAINING.md):
#
#   scripts/train-real-roads.sh SHARED_FIXTURES OUT [--install]
#
# Simulates $SCENES scenes (default 6000) on all 11 real maps plus a $PROCEDURAL_SHARE
# (default 0.3) of the procedural world, fine-tunes the main job's procedural model
# from $INIT (default fixtures/model-procedural) for $EPOCHS epochs (default 4) with a cosine
# schedule from $LR (default 1e-4), validating on 200 synthetic scenes only — no real
# scene chooses the epoch. With --install the best checkpoint replaces fixtures/model
# (weights, config, coverage, the validation log) with a provenance.json that names this
# script, so `cargo xtask train --update-default-model` will not overwrite it.
#
# With AV1_DIR (a folder of AV1 sequence CSVs) their real motion is mixed into the
# training split on AV2's timeline (`train --av1-in-av2-timeline`), as the folds do.
#
# With REAL_TRACKS=K (the shipped model: 40) the real tracks of the shared AV2 scenes
# join the training split, each K times, as in the folds: every track observed over
# all 11 s that is neither focal nor scored becomes the target of a derived scene
# (scripts/real-track-scenes.py, written to OUT/real-tracks). No focal or scored
# track is ever a target, so the shared scenes' focal and scored tracks still score
# the model (though it has seen their scenes' other tracks and maps). REAL_SHIFTS
# (default 0) passes `real-track-scenes.py --shifts`, as the folds do.
#
# SEED (default 2029, the shipped model's) is the data seed: another draw of the
# simulated world (docs/benchmarks.md "Real roads" compares three, and their weights
# averaged with scripts/average-checkpoints.py).
#
# CROSSWALKS (default any-pedestrian: the world the shipped model saw and the folds
# chose) is `synth --crosswalks`; `calibrated` is the world the behaviour test holds.
# SIGNALS (default 0: none, the shipped model's world) is `synth --signals`,
# INTERSECTION_SPEED (default 1: no easing) `synth --intersection-speed`, and
# KEEP_DRAWN_SPEED=1 `synth --keep-drawn-speed`, SPEED_CHANGES (unset: synth's default
# 0.35, the shipped model's world) `synth --speed-changes`.
#
# OUT must lie outside the repository: scenes made on real maps are licensed data.
# The recipe of the leave-one-city-out folds (scripts/real-roads-loco.sh) on every
# map; about 15 minutes on the 2-core machine.
set -euo pipefail
shared=$(realpath "$1")
out=$2
install=${3:-}
cli=${PROPHNET_CLI:-target/release/prophnet-cli}
scenes=${SCENES:-6000}
share=${PROCEDURAL_SHARE:-0.3}
epochs=${EPOCHS:-4}
lr=${LR:-1e-4}
init=${INIT:-fixtures/model-procedural}
av1_dir=${AV1_DIR:-}
crosswalks=${CROSSWALKS:-any-pedestrian}
signals=${SIGNALS:-0}
intersection_speed=${INTERSECTION_SPEED:-1}
keep_speed=()
[ -n "${KEEP_DRAWN_SPEED:-}" ] && keep_speed=(--keep-drawn-speed)
speed_changes=()
[ -n "${SPEED_CHANGES:-}" ] && speed_changes=(--speed-changes "$SPEED_CHANGES")
seed=${SEED:-2029}
mix=()
mkdir -p "$out"
if [ ! -d "$out/data/train" ]; then
  "$cli" synth --maps "$shared" --procedural-share "$share" --scenes "$scenes" \
    --crosswalks "$crosswalks" --signals "$signals" \
    --intersection-speed "$intersection_speed" "${keep_speed[@]}" "${speed_changes[@]}" --split-val 200 --seed "$seed" --out "$out/data"
fi
real_tracks=${REAL_TRACKS:-}
if [ -n "$real_tracks" ]; then
  python3 "$(dirname "$0")/real-track-scenes.py" "$shared/av2" "$out/real-tracks" \
    --link-into "$out/data/train" --copies "$real_tracks" --shifts "${REAL_SHIFTS:-0}" | tail -n 1
fi
if [ -n "$av1_dir" ]; then
  ln -sfn "$(realpath "$av1_dir")" "$out/data/train/av1"
  mix=(--av1-in-av2-timeline)
fi
if [ ! -f "$out/run/best/model.safetensors" ]; then
  resume=()
  [ -f "$out/run/checkpoint.json" ] && resume=(--resume)
  "$cli" train --data "$out/data" --out "$out/run" --config "$init/config.json" \
    --init-from "$init" --epochs "$epochs" --lr "$lr" --schedule cosine \
    --val-scenes 200 "${resume[@]}" "${mix[@]}"
fi
"$cli" compare "$shared/av2" --model "before=$init" --model "after=$out/run/best" | tee "$out/compare-shared.txt"
if [ "$install" = "--install" ]; then
  real_motion=""
  if [ -n "$real_tracks" ]; then
    real_motion=", plus $(ls "$out/real-tracks" | wc -l) real tracks of the shared AV2 scenes (observed over all 11 s, never a focal or scored one) as targets, each $real_tracks times"
  fi
  if [ -n "$av1_dir" ]; then
    real_motion="$real_motion, plus the real motion of $(ls "$av1_dir" | grep -c '\.csv$') AV1 sequences ($(basename "$(realpath "$av1_dir")")) on AV2's timeline"
  fi
  target=fixtures/model
  best=$out/run/best
  for file in config.json model.safetensors training_coverage.json; do
    cp "$best/$file" "$target/$file"
  done
  # The main job's curves and metrics stay with its model (fixtures/model-procedural).
  rm -f "$target/metrics.json" "$target"/curves*.svg
  cp "$out/run/val_log.jsonl" "$target/val_log.jsonl"
  # The coverage names the data, not this machine's scratch folder.
  sed -i "s|\"source\": \"[^\"]*\"|\"source\": \"$scenes scenes simulated on the 11 real AV2 maps of ../shared (+ a $share share of the procedural world$real_motion)\"|" \
    "$target/training_coverage.json"
  cat > "$target/provenance.json" <<JSON
{
  "made_by": "scripts/train-real-roads.sh",
  "data": "$scenes scenes simulated on the 11 real AV2 maps of ../shared/fixtures (7 scenario maps, 4 sensor-log maps) with a $share share of the procedural world$real_motion, 200 synthetic val scenes",
  "init": "$init (the main job's procedural model)",
  "recipe": "$epochs epochs, cosine from lr $lr"
}
JSON
  echo "installed $best into $target"
fi
