#!/usr/bin/env bash
# Leave-one-city-out evaluation of fine-tuning on traffic simulated on real maps
# (issue #29; docs/benchmarks.md, "Real roads").
#
#   scripts/real-roads-loco.sh SHARED_FIXTURES OUT [CITY ...]
#
# For each held-out city (default: austin pittsburgh washington-dc): simulate traffic
# on every real map of the *other* cities (scenario maps and sensor-log maps; a city's
# maps are all left out, so none can overlap its scenes) plus a share of the
# procedural world, fine-tune the main job's procedural model ($INIT, default
# fixtures/model-procedural: the model shipped before real roads) on it for at most
# $FOLD_SECONDS (default 900; its 4 epochs, $FOLD_EPOCHS, take about 10 minutes)
# with validation on synthetic scenes only (the epoch chosen never sees a real scene), then score the held-out city's real scenes —
# every focal and scored track with a full future — against the shipped model,
# constant velocity and lane following (`prophnet-cli compare`, bootstrap intervals).
#
# With AV1_DIR set (a folder of AV1 sequence CSVs, e.g. the Miami ones of
# ../shared/data/av1/train.tar.zst unpacked: AV1 also has Pittsburgh, a held-out city), their real
# motion is mixed into every fold's training split, placed on AV2's timeline
# (`train --av1-in-av2-timeline`).
#
# With REAL_TRACKS=K, the real tracks of the *other* cities' shared scenes join every
# fold's training split, each K times: every track observed over all 11 s that is
# neither focal nor scored becomes the focal target of a derived scene
# (scripts/real-track-scenes.py, written to OUT/<city>/real-tracks), so the held-out
# city's scenes and every scene's focal and scored tracks stay out of training.
# With REAL_SHIFTS=S1,S2,... each such track gives one derived scene per shift (its
# scene moved S steps later, so t0 falls S/10 s earlier in the real drive:
# `real-track-scenes.py --shifts`), each linked K times; default 0 alone.
#
# With FOLD_SEED=S (default 29), the folds simulate their scenes from seed S (a
# second seed tells how much of a difference between recipes is the draw of the world).
#
# With CROSSWALKS=calibrated the folds simulate the world the behaviour test holds
# (`synth --crosswalks`; default any-pedestrian, the world the shipped model saw).
# With SIGNALS=F, that share of the real-map scenes that are not all-way stops have
# traffic signals (`synth --signals`; default 0, the shipped model's world), and with
# INTERSECTION_SPEED=F drivers ease to between F and all of their speed through
# intersections (`synth --intersection-speed`; default 1: no easing); KEEP_DRAWN_SPEED=1
# passes `synth --keep-drawn-speed`; SPEED_CHANGES=F gives that share of vehicles a
# change of desired speed for no cause on the map (`synth --speed-changes`; unset:
# synth's default 0.35, the shipped model's world).
#
# With FOLD_CONFIG=FILE, each fold trains with that model config.json instead of
# $INIT's (the same architecture, e.g. another `mode_target`: docs/design.md). With
# FOLD_TRAIN_CONFIG=FILE, its training config fields (e.g. `static_target_keep`)
# override the defaults; the flags below (epochs, lr, schedule, time) override it.
#
# Each fold's featurized training cache (≈ 0.8 GB, OUT/<city>/data/.prophnet-cache) is
# removed once the fold is scored — a few draws would otherwise fill a disk; KEEP_CACHE=1
# keeps it (a rerun of the fold's training then skips featurizing). The scenes and the
# fold's run folder stay.
#
# OUT must lie outside the repository: scenes made on real maps are licensed data.
set -euo pipefail
shared=$(realpath "$1")
out=$2
shift 2
cities=("$@")
[ ${#cities[@]} -eq 0 ] && cities=(austin pittsburgh washington-dc)
cli=${PROPHNET_CLI:-target/release/prophnet-cli}
scenes=${FOLD_SCENES:-6000}
seed=${FOLD_SEED:-29}
crosswalks=${CROSSWALKS:-any-pedestrian}
signals=${SIGNALS:-0}
intersection_speed=${INTERSECTION_SPEED:-1}
keep_speed=()
[ -n "${KEEP_DRAWN_SPEED:-}" ] && keep_speed=(--keep-drawn-speed)
speed_changes=()
[ -n "${SPEED_CHANGES:-}" ] && speed_changes=(--speed-changes "$SPEED_CHANGES")
share=${PROCEDURAL_SHARE:-0.3}
seconds=${FOLD_SECONDS:-900}
epochs=${FOLD_EPOCHS:-4}
lr=${FOLD_LR:-1e-4}
init=${INIT:-fixtures/model-procedural}
config=${FOLD_CONFIG:-$init/config.json}
av1_dir=${AV1_DIR:-}
mix=()
[ -n "$av1_dir" ] && mix=(--av1-in-av2-timeline)
train_config=()
[ -n "${FOLD_TRAIN_CONFIG:-}" ] && train_config=(--train-config "$FOLD_TRAIN_CONFIG")
mkdir -p "$out"
for city in "${cities[@]}"; do
  fold="$out/$city"
  mkdir -p "$fold/held-out"
  # The held-out city's real scenes, linked in place (never copied).
  for scene in "$shared"/av2/*/; do
    parquet=$(ls "$scene"/scenario_*.parquet)
    if "$cli" inspect "$parquet" 2>/dev/null | sed -n 1p | grep -q "($city)"; then
      ln -sfn "$scene" "$fold/held-out/$(basename "$scene")"
    fi
  done
  if [ ! -d "$fold/data/train" ]; then
    "$cli" synth --maps "$shared" --leave-out-city "$city" --procedural-share "$share" \
      --scenes "$scenes" --crosswalks "$crosswalks" --signals "$signals" \
      --intersection-speed "$intersection_speed" "${keep_speed[@]}" "${speed_changes[@]}" --split-val 200 --seed "$seed" --out "$fold/data"
  fi
  if [ -n "${REAL_TRACKS:-}" ]; then
    python3 "$(dirname "$0")/real-track-scenes.py" "$shared/av2" "$fold/real-tracks" \
      --leave-out-city "$city" --link-into "$fold/data/train" --copies "$REAL_TRACKS" --shifts "${REAL_SHIFTS:-0}" | tail -n 1
  fi
  if [ -n "$av1_dir" ]; then
    ln -sfn "$(realpath "$av1_dir")" "$fold/data/train/av1"
  fi
  if [ ! -f "$fold/run/best/model.safetensors" ]; then
    "$cli" train --data "$fold/data" --out "$fold/run" --config "$config" \
      --init-from "$init" --epochs "$epochs" --lr "$lr" --schedule cosine \
      --max-seconds "$seconds" --val-scenes 200 "${mix[@]}" "${train_config[@]}"
  fi
  "$cli" compare "$fold/held-out" --model "procedural=$init" --model "fine-tuned=$fold/run/best" \
    | tee "$fold/compare.txt"
  "$cli" compare "$fold/held-out" --model "procedural=$init" --model "fine-tuned=$fold/run/best" --json \
    > "$fold/compare.json"
  [ -n "${KEEP_CACHE:-}" ] || rm -rf "$fold/data/.prophnet-cache"
done
