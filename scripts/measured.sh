#!/usr/bin/env bash
# One base policy's chain, for any registered base (the published VLAs on a GPU, `reactive` on these CPUs), stage by
# stage: collect demos -> [finetune-base, bases with weights] -> its chunks (cache-chunks, every FRAME_STEP-th frame)
# -> the frame cache at the DynaWM size's input (zstd) -> DynaWM (train's defaults: the measured recipe of the device,
# the `cpu` size without CUDA, `paper` with it) -> validation seeds, both arms (the check choices are made on) -> the
# test split once, both arms, at every latency -> report.
# Every stage resumes: run the script again after an interruption (or on a bigger machine with the same W) and it
# continues where it stopped; a finished stage costs seconds. `scripts/benchmark.sh` is the protocol on all 32 tasks
# with the learned `perceived` base; this script is the same chain for one base of your choice.
# Settings (environment variables):
#   VLA=reactive|smolvla|pi0|pi05|xvla|act|diffusion|...  CKPT=coarse|fine  TASKS=base,speed  DEMOS=50 (per task)
#   EPISODES=50 VAL_EPISODES=10 (per task)  LATENCIES="0 3"  FRAME_STEP=3  WORKERS=(the cores)  DEVICE=cpu|cuda
#   W=outputs/measured  FT_SAVE_EVERY=300 (fine-tune checkpoint interval)
#   BASE_STEPS, DYNAWM_STEPS, MAX_STEPS (eval's episode cap): override the budgets (the suite's tiny run)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}
VLA=${VLA:-reactive}
CKPT=${CKPT:-coarse}
TASKS=${TASKS:-base,speed}
DEMOS=${DEMOS:-50}
EPISODES=${EPISODES:-50}
VAL_EPISODES=${VAL_EPISODES:-10}
LATENCIES=${LATENCIES:-"0 3"}
FRAME_STEP=${FRAME_STEP:-3}
WORKERS=${WORKERS:-$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)}  # the cores (nproc alone obeys OMP_NUM_THREADS=1)
FT_SAVE_EVERY=${FT_SAVE_EVERY:-300}
DEVICE=${DEVICE:-cpu}
W=${W:-outputs/measured}
dg=.venv/bin/dynagrasp
[ -x "$dg" ] || scripts/setup.sh
tag="$VLA-$CKPT"
run="$W/runs/d$tag"
stage() { echo "== [$(date +%H:%M:%S)] $* =="; }
base_budget=(); [ -n "${BASE_STEPS:-}" ] && base_budget=(--steps "$BASE_STEPS")
dynawm_budget=(); [ -n "${DYNAWM_STEPS:-}" ] && dynawm_budget=(--steps "$DYNAWM_STEPS" --save-every "$DYNAWM_STEPS" \
  --val-every "$DYNAWM_STEPS")
cap=(); [ -n "${MAX_STEPS:-}" ] && cap=(--max-steps "$MAX_STEPS")

stage "collect $DEMOS demonstrations per task of $TASKS"
$dg collect --task "$TASKS" --episodes "$DEMOS" --workers "$WORKERS" --root "$W/data"
weights=$(.venv/bin/python -c "from dynagrasp_data.policies import POLICIES; print(int(POLICIES.get('$VLA').weights))")
if [ "$weights" = 1 ] && [ ! -f "$W/checkpoints/$VLA/$CKPT/training_record.json" ]; then  # written last
  stage "finetune-base $VLA ($CKPT budget)"
  $dg finetune-base --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --out "$W/checkpoints" \
    --device "$DEVICE" --save-every "$FT_SAVE_EVERY" "${base_budget[@]}"  # a killed fine-tune resumes
fi
stage "cache-chunks $tag, every $FRAME_STEP frames"
$dg cache-chunks --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --checkpoints "$W/checkpoints" \
  --frame-step "$FRAME_STEP" --out "$W/caches/$tag.zarr"
SIZE=$([ "$DEVICE" = cpu ] && echo cpu || echo paper)  # train's default size on the device
PX=$(.venv/bin/python -c "from dynagrasp_data.model import make_config; print(make_config('$SIZE').video.crop_size)")
stage "cache-frames ${PX} px, zstd (train reads them instead of decoding video)"
$dg cache-frames --size "$PX" --compression zstd --root "$W/data" --task "$TASKS" --out "$W/caches" --workers "$WORKERS"
stage "train DynaWM (the recipe of $DEVICE) on $tag's chunks"
resume=()
if [ -f "$run/checkpoints/last/training_state.pt" ]; then
  resume=(--resume)
elif [ -d "$run" ] && ! ls "$run"/checkpoints/step-* >/dev/null 2>&1; then
  rm -rf "$run"  # a run killed before its first checkpoint: nothing in it to keep
fi
if [ ! -f "$run/done" ]; then
  $dg train --vla "$VLA" --ckpt "$CKPT" --root "$W/data" --task "$TASKS" --cache "$W/caches/$tag.zarr" \
    --frames "$W/caches/frames-${PX}px.zarr" --num-workers 0 --out "$run" "${dynawm_budget[@]}" "${resume[@]}"
  touch "$run/done"
fi
d=$(ls -d "$run"/checkpoints/step-* | tail -1)
ev=(eval --vla "$VLA" --ckpt "$CKPT" --checkpoints "$W/checkpoints" --dynawm "$d" --also-base --task "$TASKS" \
    --workers "$WORKERS" --device "$DEVICE" "${cap[@]}")
stage "eval $tag, both arms, validation seeds, latency 0"
$dg "${ev[@]}" --split val --episodes "$VAL_EPISODES" --out "$W/results/val-$tag-K0"
for K in $LATENCIES; do
  stage "eval $tag, both arms, the test split, $EPISODES episodes per task, latency $K"
  # the DynaWM trained for K = 0 under every latency: --allow-loop-mismatch says so (and the results record it)
  mismatch=(); [ "$K" = 0 ] || mismatch=(--allow-loop-mismatch)
  $dg "${ev[@]}" --split test --episodes "$EPISODES" --latency-steps "$K" "${mismatch[@]}" \
    --out "$W/results/test-$tag-K$K"
done
$dg report --results "$W/results" --out "$W/report-$tag"
stage "done: $W/report-$tag/report.md"
