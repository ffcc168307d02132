#!/usr/bin/env bash
# The whole pipeline at smoke scale on the embedded default (2 tasks, a few episodes, a few optimiser steps):
# collect -> finetune-base (ACT, coarse) -> cache-chunks -> cache-frames -> train DynaWM (cpu) -> eval both arms -> report.
# It shows every stage working end to end on a 2-core CPU machine with no network in ~10-15 minutes; its numbers
# mean nothing. The full-scale recipe (GPU, 32 tasks x 50 episodes, the VLAs) is docs/reproduce.md.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
D=${OUT:-outputs/demo}
TASKS=${TASKS:-base-2,speed-1}
dg=.venv/bin/dynagrasp
rm -rf "$D"
echo "== dynagrasp demo (SMOKE SCALE: numbers are not results; see docs/reproduce.md for the full run) =="
$dg tasks --task "$TASKS"
$dg render --task obstacle-2 --seed 0 --out "$D/obstacle-2.png"
$dg collect --task "$TASKS" --episodes 2 --root "$D/data"
$dg info --root "$D/data"
$dg finetune-base --vla act --ckpt coarse --root "$D/data" --task "$TASKS" --out "$D/checkpoints" --steps 10 --batch-size 4
$dg cache-chunks --vla act --ckpt coarse --root "$D/data" --task "$TASKS" --checkpoints "$D/checkpoints" --out "$D/caches"
$dg cache-frames --size 128 --root "$D/data" --task "$TASKS" --out "$D/caches"   # train reads it: no video decoding
$dg train --vla act --ckpt coarse --root "$D/data" --task "$TASKS" --cache "$D/caches/act-coarse.zarr" --size cpu \
  --steps 30 --batch-size 4 --val-every 30 --val-samples 32 --save-every 30 --num-workers 0 --out "$D/runs/act-coarse-direct-start"
$dg eval --vla act --ckpt coarse --checkpoints "$D/checkpoints" --dynawm "$D/runs/act-coarse-direct-start" --also-base \
  --task "$TASKS" --episodes 2 --max-steps 150 --workers 2 --out "$D/results"
$dg report --results "$D/results" --out "$D/report"
echo "== demo done: everything is under $D (SMOKE SCALE; the full recipe is docs/reproduce.md) =="
