#!/usr/bin/env bash
# The measured protocol of docs/results.md for one frozen base policy, stage by stage:
#   collect demos -> [finetune-base, lerobot policies only] -> cache-chunks -> cache-frames -> train DynaWM (size
#   cpu, variant residual, closed-loop validation on the validation seeds choosing checkpoints/best) -> eval both
#   arms at every latency -> report.
# Every stage resumes: run the script again after an interruption (or on a bigger machine with the same W) and it
# continues where it stopped; a finished stage costs a few seconds. Nothing here is smoke scale: on the 2-core CPU
# machine the reactive base takes ~2.5 h at the defaults (the DynaWM fit ~1 h of it), ACT ~7 h (measured: its ResNet-18 costs 0.24 s per chunk
# on one core, a fine-tune step of 8 samples 3 s); on one GPU both take well under an hour. Settings (environment variables):
#   VLA=reactive|act|smolvla|...  CKPT=coarse|fine  TASKS=base,speed  DEMOS=50 (per task)  EPISODES=50 (per task)
#   LATENCIES="0 3"  SIZE=cpu  VARIANT=residual  STRIDE=3 (history frame stride; 1 = the paper)  STEPS=4500
#   BATCH=32  LR=3e-4  WORKERS=(the cores)  DEVICE=cpu|cuda  W=outputs/measured
#   FT_SAVE_EVERY=300 (fine-tune checkpoint interval: an ACT checkpoint with its optimiser state is ~0.6 GB)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}
VLA=${VLA:-reactive}
CKPT=${CKPT:-coarse}
TASKS=${TASKS:-base,speed}
DEMOS=${DEMOS:-50}
EPISODES=${EPISODES:-50}
LATENCIES=${LATENCIES:-"0 3"}
STEPS=${STEPS:-4500}
BATCH=${BATCH:-32}
LR=${LR:-3e-4}
SIZE=${SIZE:-cpu}
VARIANT=${VARIANT:-residual}
STRIDE=${STRIDE:-3}
WORKERS=${WORKERS:-$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)}  # the cores (nproc alone obeys OMP_NUM_THREADS=1)
FT_SAVE_EVERY=${FT_SAVE_EVERY:-300}
DEVICE=${DEVICE:-cpu}
W=${W:-outputs/measured}
dg=.venv/bin/dynagrasp
[ -x "$dg" ] || scripts/setup.sh
tag="$VLA-$CKPT"
run="$W/runs/$tag-$VARIANT-$SIZE"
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
PX=$(.venv/bin/python -c "from dynagrasp_data.model import make_config; print(make_config('$SIZE').video.crop_size)")
stage "cache-frames ${PX} px (train reads them instead of decoding video)"
$dg cache-frames --size "$PX" --root "$W/data" --task "$TASKS" --out "$W/caches" --workers "$WORKERS"
stage "train DynaWM ($SIZE, $VARIANT, $STEPS steps x $BATCH) on $tag's chunks"
resume=""
if [ -f "$run/run.json" ] && [ -f "$run/checkpoints/last/training_state.pt" ]; then
  resume=--resume
elif [ -d "$run" ] && ! ls "$run"/checkpoints/step-* >/dev/null 2>&1; then
  rm -rf "$run"  # a run killed before its first checkpoint: nothing in it to keep
fi
$dg train --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --cache "$W/caches/$tag.zarr" --size "$SIZE" \
  --variant "$VARIANT" --frame-stride "$STRIDE" --steps "$STEPS" --batch-size "$BATCH" --lr "$LR" --warmup-steps 200 \
  --val-every 750 --val-samples 512 --save-every 750 --keep-checkpoints 6 --closed-loop-every 1500 \
  --closed-loop-episodes 10 --num-workers 0 --out "$run" ${resume:+"$resume"}
for K in $LATENCIES; do
  stage "eval $tag, both arms, $EPISODES episodes per task, latency $K"
  # the DynaWM trained for K = 0 under every latency: --allow-loop-mismatch says so (and the results record it)
  mismatch=(); [ "$K" = 0 ] || mismatch=(--allow-loop-mismatch)
  $dg eval --vla "$VLA" --ckpt "$CKPT" --checkpoints "$W/checkpoints" --dynawm "$run" --also-base --task "$TASKS" \
    --episodes "$EPISODES" --latency-steps "$K" --workers "$WORKERS" --device "$DEVICE" "${mismatch[@]}" \
    --out "$W/results/$tag-dynawm-K$K"
  $dg report --results "$W/results/$tag-dynawm-K$K" --out "$W/report-$tag-K$K"
done
stage "done: tables in $W/report-$tag-K*/report.md"
