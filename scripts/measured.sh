#!/usr/bin/env bash
# The measured protocol of docs/results.md (issue 6) for one frozen base policy, stage by stage:
#   collect demos -> [finetune-base, lerobot policies only] -> cache-chunks -> train DynaWM -> eval both arms at
#   every latency -> report.
# Every stage resumes: run the script again after an interruption (or on a bigger machine with the same W) and it
# continues where it stopped; a finished stage costs a few seconds. Nothing here is smoke scale: on the 2-core CPU
# machine the reactive base takes ~2.5 h at the defaults, ACT ~7 h (measured: its ResNet-18 costs 0.24 s per chunk
# on one core, a fine-tune step of 8 samples 3 s); on one GPU both take well under an hour. Settings (environment variables):
#   VLA=reactive|act|smolvla|...  CKPT=coarse|fine  TASKS=base,speed  DEMOS=20 (per task)  EPISODES=50 (per task)
#   LATENCIES="0 3"  STEPS=600 (DynaWM optimiser steps)  BATCH=8  WORKERS=$(nproc)  DEVICE=cpu|cuda  W=outputs/measured
#   FT_SAVE_EVERY=300 (fine-tune checkpoint interval: an ACT checkpoint with its optimiser state is ~0.6 GB)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}
VLA=${VLA:-reactive}
CKPT=${CKPT:-coarse}
TASKS=${TASKS:-base,speed}
DEMOS=${DEMOS:-20}
EPISODES=${EPISODES:-50}
LATENCIES=${LATENCIES:-"0 3"}
STEPS=${STEPS:-600}
BATCH=${BATCH:-8}
WORKERS=${WORKERS:-$(nproc)}
FT_SAVE_EVERY=${FT_SAVE_EVERY:-300}
DEVICE=${DEVICE:-cpu}
W=${W:-outputs/measured}
dg=.venv/bin/dynagrasp
[ -x "$dg" ] || scripts/setup.sh
tag="$VLA-$CKPT"
run="$W/runs/$tag-full"
stage() { echo "== [$(date +%H:%M:%S)] $* =="; }

stage "collect $DEMOS demonstrations per task of $TASKS"
$dg collect --task "$TASKS" --episodes "$DEMOS" --workers "$WORKERS" --root "$W/data"
case "$VLA" in
  reactive|expert|random) ;;  # built-in bases: nothing to fine-tune
  *)
    if [ ! -f "$W/checkpoints/$VLA/$CKPT/training_record.json" ]; then  # written last, after the model
      stage "finetune-base $VLA ($CKPT budget)"
      $dg finetune-base --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --out "$W/checkpoints" \
        --device "$DEVICE" --save-every "$FT_SAVE_EVERY"  # a killed fine-tune resumes from its last checkpoint
    fi ;;
esac
stage "cache-chunks $tag"
$dg cache-chunks --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --checkpoints "$W/checkpoints" \
  --out "$W/caches"
stage "train DynaWM (small, $STEPS steps x $BATCH) on $tag's chunks"
resume=""
if [ -f "$run/run.json" ] && [ -f "$run/checkpoints/last/training_state.pt" ]; then
  resume=--resume
elif [ -d "$run" ] && ! ls "$run"/checkpoints/step-* >/dev/null 2>&1; then
  rm -rf "$run"  # a run killed before its first checkpoint: nothing in it to keep
fi
$dg train --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --cache "$W/caches/$tag.zarr" --size small \
  --steps "$STEPS" --batch-size "$BATCH" --val-every 200 --val-samples 128 --save-every 200 --num-workers 1 \
  --out "$run" ${resume:+"$resume"}
for K in $LATENCIES; do
  stage "eval $tag, both arms, $EPISODES episodes per task, latency $K"
  $dg eval --vla "$VLA" --ckpt "$CKPT" --checkpoints "$W/checkpoints" --dynawm "$run" --also-base --task "$TASKS" \
    --episodes "$EPISODES" --latency-steps "$K" --workers "$WORKERS" --device "$DEVICE" \
    --out "$W/results/$tag-dynawm-K$K"
  $dg report --results "$W/results/$tag-dynawm-K$K" --out "$W/report-$tag-K$K"
done
stage "done: tables in $W/report-$tag-K*/report.md"
