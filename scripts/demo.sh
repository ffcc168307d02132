#!/usr/bin/env bash
# The whole pipeline at smoke scale on the embedded default (2 tasks, a few episodes, a few optimiser steps):
# collect -> finetune-base (ACT, coarse) -> cache-chunks -> cache-frames -> train DynaWM (cpu) -> eval both arms -> report.
# It shows every stage working end to end on a 2-core CPU machine with no network; those numbers mean nothing. Then a
# result that does: the DynaWM trained by the recipe on the privileged `reactive` coarse base (its checkpoint ships in
# docs/records/), base vs base + DynaWM on the same tasks, a few development episodes each. The full-scale recipe (GPU,
# 32 tasks x 50 episodes, the VLAs) is docs/reproduce.md.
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
echo "== a trained DynaWM: the reactive coarse row's (a privileged control base, not a VLA; docs/results.md) =="
$dg eval --vla reactive --ckpt coarse --dynawm docs/records/dynawm-reactive-coarse/direct-start-K0 --also-base \
  --task "$TASKS" --episodes "${EPISODES:-6}" --workers 2 --envs-per-worker 4 --out "$D/results-reactive"
$dg report --results "$D/results-reactive" --out "$D/report-reactive" --no-plots
echo "== demo done: everything is under $D (the smoke chain's numbers mean nothing; the reactive row's are 6 episodes a"
echo "   task of the development split; the full recipe is docs/reproduce.md) =="
