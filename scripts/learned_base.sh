#!/usr/bin/env bash
# The learned, vision-only Diffusion base on Base + Speed, end to end, stage by stage (docs/results.md):
#   collect 50 demos per task -> finetune-base Diffusion at the CPU setting (64 px, U-Net 64/128/256, 2 observation
#   steps 10 apart, DDIM 5, batch 16; the instruction as a bag of words) -> where it fails a placing task
#   (scripts/diag_base_place.py, validation seeds) -> the base alone, 50 per task, gripper as a decision and raw ->
#   its chunks cached -> DynaWM (size cpu, direct-start, 1,500 of 4,500 steps x 32)
#   -> base vs base + DynaWM at every latency (both arms with the decision) -> report -> the success curve (last: it
#   informs, the reported rows do not depend on it).
# Every stage resumes: run the script again after an interruption and it continues where it stopped (lerobot-train
# from its last whole checkpoint, eval from its episodes.jsonl, cache-chunks from its last shard); a finished stage
# costs seconds. The weights of every KEEP_EVERY-th fine-tune step are copied to $W/keep/$NAME/ (lerobot keeps only
# the newest checkpoints), for a success curve on validation seeds along the run.
# Cost on the 2-core CPU machine, measured: fine (4.5 epochs, 13,429 steps) ~0.75-1.0 s a step alone, i.e. 2.8-3.7 h;
# coarse (0.5 epoch, 1,493 steps) ~25 min; each 400-episode evaluation ~25 min; chunks ~27 min; DynaWM ~20 min.
# Settings (environment variables):
#   W=outputs/learned  CKPT=fine|coarse  NAME=diffusion-$CKPT (names the checkpoint, cache, run and results dirs)
#   INIT= (a pretrained start for finetune-base --init-from; empty: from scratch)  INSTRUCTION=1 (0: blind to it)
#   EPISODES=50 (per task)  LATENCIES="0 3"  WORKERS=(the cores)  KEEP_EVERY=2000  NICE=10  STOP_AFTER_FINETUNE=0
#   CURVE=1 (the kept steps on validation seeds, 10 per task with the decision, and diag_base_place.py: when success
#     appears along the run; informational: the checkpoint is the budget's last step, nothing is chosen on it)
#   PRETRAIN_STEPS=0 (> 0: first pretrain the same setting, blind to the instruction, for that many steps on the
#     other four families (objects, obstacle, amount, environment: 1,200 demos, none of Base + Speed) and start from
#     it, as the paper's coarse and fine checkpoints share one pretrained model; sets INIT. Measured: collection 41
#     min, lerobot's aggregate of the 24 datasets 10 min, ~1.05 s a step)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
W=${W:-outputs/learned}
CKPT=${CKPT:-fine}
NAME=${NAME:-diffusion-$CKPT}
INIT=${INIT:-}
INSTRUCTION=${INSTRUCTION:-1}
EPISODES=${EPISODES:-50}
LATENCIES=${LATENCIES:-"0 3"}
WORKERS=${WORKERS:-$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)}  # the cores (nproc alone obeys OMP_NUM_THREADS=1)
KEEP_EVERY=${KEEP_EVERY:-2000}
NICE=${NICE:-10}
STOP_AFTER_FINETUNE=${STOP_AFTER_FINETUNE:-0}
PRETRAIN_STEPS=${PRETRAIN_STEPS:-0}
CURVE=${CURVE:-1}
TASKS=base,speed
PLACING=speed-1,speed-2,speed-3,speed-4,speed-5,speed-6
[ -x .venv/bin/dynagrasp ] || scripts/setup.sh
dg() { nice -n "$NICE" .venv/bin/dynagrasp "$@"; }
stage() { echo "== [$(date +%H:%M:%S)] $* =="; }
ckpts="$W/checkpoints-$NAME"
model="$ckpts/diffusion/$CKPT/pretrained_model"
run="$W/runs/d$NAME"
res="$W/results"

stage "collect 50 demonstrations per task of $TASKS"
dg collect --task "$TASKS" --episodes 50 --workers "$WORKERS" --root "$W/data"

setting=(--resize 64 --down-dims 64,128,256 --obs-steps 2 --obs-stride 10 --sampler ddim --inference-steps 5)
if ((PRETRAIN_STEPS > 0)); then
  pre="$W/checkpoints-pretrain-$PRETRAIN_STEPS"
  OTHER=objects,obstacle,amount,environment
  stage "pretraining: collect 50 per task of $OTHER, then $PRETRAIN_STEPS steps of the same setting -> $pre"
  dg collect --task "$OTHER" --episodes 50 --workers "$WORKERS" --root "$W/data"
  if [ ! -f "$pre/diffusion/fine/training_record.json" ]; then
    dg finetune-base --vla diffusion --ckpt fine --task "$OTHER" --root "$W/data" "${setting[@]}" \
      --steps "$PRETRAIN_STEPS" --batch-size 16 --num-workers 1 --torch-threads 2 --keep-checkpoints 2 \
      --save-every 500 --out "$pre"
  fi
  INIT="$pre/diffusion/fine/pretrained_model"
fi

keep_checkpoints() {  # copy every KEEP_EVERY-th whole checkpoint's weights aside while lerobot-train runs
  local d step
  for d in "$ckpts/diffusion/$CKPT/run/checkpoints"/[0-9]*; do
    [ -f "$d/pretrained_model/model.safetensors" ] || continue
    step=$((10#$(basename "$d")))
    if ((step % KEEP_EVERY == 0)) && [ ! -d "$W/keep/$NAME/$(basename "$d")" ]; then
      mkdir -p "$W/keep/$NAME" && cp -r "$d/pretrained_model" "$W/keep/$NAME/.tmp" \
        && mv "$W/keep/$NAME/.tmp" "$W/keep/$NAME/$(basename "$d")"
    fi
  done
}
if [ ! -f "$ckpts/diffusion/$CKPT/training_record.json" ]; then  # written last, after the model
  stage "finetune-base diffusion ($CKPT budget) -> $ckpts"
  instr=""; [ "$INSTRUCTION" = 1 ] && instr=--instruction
  dg finetune-base --vla diffusion --ckpt "$CKPT" --task "$TASKS" --root "$W/data" "${setting[@]}" \
    ${instr:+"$instr"} ${INIT:+--init-from "$INIT"} --batch-size 16 --num-workers 1 --torch-threads 2 \
    --keep-checkpoints 2 --save-every 200 --out "$ckpts" &
  ft=$!
  while kill -0 "$ft" 2>/dev/null; do keep_checkpoints; sleep 30; done
  wait "$ft"
  keep_checkpoints
fi
[ "$STOP_AFTER_FINETUNE" = 1 ] && { stage "stopped after the fine-tune (STOP_AFTER_FINETUNE=1)"; exit 0; }

log="$W/diag-place-$NAME.log"
if [ ! -s "$log" ]; then
  stage "where it fails a placing task: 3 validation seeds per Speed task -> $log"
  nice -n "$NICE" .venv/bin/python -u scripts/diag_base_place.py "$model" "$PLACING" --episodes 3 > "$log.tmp"
  mv "$log.tmp" "$log"
fi
evalb() { dg eval --vla diffusion --ckpt "$CKPT" --checkpoints "$ckpts" --task "$TASKS" --workers "$WORKERS" "$@"; }
stage "the base alone, latency 0, raw (the paper's base arm)"
evalb --episodes "$EPISODES" --latency-steps 0 --out "$W/results-base/$NAME-K0"  # beside the paired rows below

stage "cache-chunks -> $W/caches-$NAME"
dg cache-chunks --vla diffusion --ckpt "$CKPT" --checkpoints "$ckpts" --root "$W/data" --task "$TASKS" \
  --out "$W/caches-$NAME" --batch-size 16 --num-workers 1
stage "cache-frames 128 px (DynaWM's training reads them instead of decoding video)"
dg cache-frames --size 128 --root "$W/data" --task "$TASKS" --out "$W/caches" --workers "$WORKERS"

stage "train DynaWM (cpu, direct-start, 1,500 of 4,500 steps x 32) -> $run"
resume=""
if [ -f "$run/run.json" ] && [ -f "$run/checkpoints/last/training_state.pt" ]; then
  resume=--resume
elif [ -d "$run" ] && ! ls "$run"/checkpoints/step-* >/dev/null 2>&1; then
  rm -rf "$run"  # killed before its first checkpoint: nothing in it to keep
fi
if [ ! -d "$run/checkpoints/step-0001500" ]; then
  dg train --vla diffusion --ckpt "$CKPT" --root "$W/data" --task "$TASKS" \
    --cache "$W/caches-$NAME/diffusion-$CKPT.zarr" --frames "$W/caches/frames-128px.zarr" --size cpu \
    --variant direct-start --frame-stride 3 --steps 4500 \
    --stop-after 1500 --batch-size 32 --lr 3e-4 --warmup-steps 200 --val-every 750 --val-samples 512 \
    --save-every 750 --keep-checkpoints 6 --num-workers 0 --torch-threads 1 --out "$run" ${resume:+"$resume"}
fi
for K in $LATENCIES; do
  stage "base + DynaWM vs the base, both with the gripper decision, latency $K"
  # both arms in one run (--also-base); the DynaWM trained for K = 0 runs under every latency (--allow-loop-mismatch)
  mismatch=(); [ "$K" = 0 ] || mismatch=(--allow-loop-mismatch)
  evalb --episodes "$EPISODES" --latency-steps "$K" --dynawm "$run/checkpoints/step-0001500" --also-base \
    --base-gripper hysteresis "${mismatch[@]}" --out "$res/d$NAME-K$K"
done
dg report --results "$res" --out "$W/report-$NAME"
if [ "$CURVE" = 1 ]; then
  for d in "$W/keep/$NAME"/[0-9]*; do
    [ -d "$d" ] || continue
    step=$(basename "$d")
    stage "success curve: step $step on validation seeds (10 per task, decision) and where it fails to place"
    evalb --policy-path "$d" --split val --episodes 10 --latency-steps 0 --base-gripper hysteresis \
      --out "$W/results-val/$NAME-$step"
    log="$W/diag-place-$NAME-$step.log"
    if [ ! -s "$log" ]; then
      nice -n "$NICE" .venv/bin/python -u scripts/diag_base_place.py "$d" "$PLACING" --episodes 3 > "$log.tmp"
      mv "$log.tmp" "$log"
    fi
  done
fi
stage "done: $W/report-$NAME/report.md"
