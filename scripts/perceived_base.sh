#!/usr/bin/env bash
# The learned, vision-only Diffusion base in two parts (`--vla perceived`: a perception net in front of a Diffusion
# policy on the task state; dynagrasp_data/policies/perceived.py), end to end on Base + Speed, stage by stage:
#   collect 50 demos per task -> finetune-base --vla perceived (targets, state policy, 96 px frames, perception net)
#   -> validation check (10 per task, gripper as a decision with its planned release run at once, `--base-gripper
#      release`: chosen there, with the checkpoint's held basket)
#   -> the base alone on development seeds, latency 0, 50 per task, raw (the paper's arm)
#   -> its chunks cached -> DynaWM (the recipe of scripts/learned_base.sh) -> base vs base + DynaWM at every latency
#   -> report.
# Every stage resumes (finetune-base from its stage's last checkpoint, eval from its episodes.jsonl, cache-chunks from
# its last shard); a finished stage costs seconds. Run it again after an interruption.
# Cost on the 2-core CPU machine, measured: see docs/results.md.
# Settings (environment variables): W=outputs/perceived CKPT=fine|coarse EPISODES=50 LATENCIES="0 3" WORKERS=(cores)
#   NICE=10 STOP_AFTER_BASE=0 (1: stop after the base's evaluations)
#   WAIT_HISTORY=0 (1: DynaWM regenerates only once its frame history is real, `eval --wait-history`; the base's chunks
#   run before that. The rows' names end in -waithist)
#   PRETRAIN_TASKS=objects,obstacle,environment (first train a `perceived` checkpoint on those families, 1.5 epochs
#   of the state policy and 1 of the perception net, into $W/pretrain, and start from it, --init-from: the pretrained
#   start both checkpoints of the paper's VLAs have; on validation the fine state policy from it got 37.50 % on the
#   true state vs 27.50 from scratch, docs/results.md; PRETRAIN_TASKS="" trains from scratch)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# idle OpenMP threads sleep instead of spinning: a 2-thread stage beside another job then loses less
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
W=${W:-outputs/perceived}
CKPT=${CKPT:-fine}
EPISODES=${EPISODES:-50}
LATENCIES=${LATENCIES:-"0 3"}
WORKERS=${WORKERS:-$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)}
NICE=${NICE:-10}
STOP_AFTER_BASE=${STOP_AFTER_BASE:-0}
WAIT_HISTORY=${WAIT_HISTORY:-0}
PRETRAIN_TASKS=${PRETRAIN_TASKS-objects,obstacle,environment}
TASKS=base,speed
NAME=perceived-$CKPT
[ -x .venv/bin/dynagrasp ] || scripts/setup.sh
dg() { nice -n "$NICE" ${LAUNCH:-} .venv/bin/dynagrasp "$@"; }
stage() { echo "== [$(date +%H:%M:%S)] $* =="; }
ckpts="$W/checkpoints"
res="$W/results"

init=()
if [ -n "$PRETRAIN_TASKS" ]; then
  # the pretraining's data first; then its training (the state policy on 1 thread) beside the collection of $TASKS
  # on one worker: each stage reads only its own datasets, so the weights are those of the stages run one by one
  # (this rebuilds the pretrained start to the same hash), in ~25 min less
  pre="$W/pretrain"
  stage "pretraining: collect 50 per task of $PRETRAIN_TASKS, then a perceived checkpoint on them -> $pre"
  dg collect --task "$PRETRAIN_TASKS" --episodes 50 --workers "$WORKERS" --root "$W/data"
  stage "collect 50 demonstrations per task of $TASKS (1 worker) beside the pretraining"
  dg collect --task "$TASKS" --episodes 50 --workers 1 --root "$W/data" > "$W/collect-$TASKS.log" 2>&1 &
  collecting=$!
  if [ ! -f "$pre/perceived/fine/training_record.json" ]; then
    dg finetune-base --vla perceived --ckpt fine --task "$PRETRAIN_TASKS" --root "$W/data" --batch-size 16 \
      --epochs 1.5 --perception-epochs 1 --out "$pre"
  fi
  wait "$collecting" || { echo "collect $TASKS failed: $W/collect-$TASKS.log" >&2; exit 1; }
  init=(--init-from "$pre/perceived/fine")
else
  stage "collect 50 demonstrations per task of $TASKS"
  dg collect --task "$TASKS" --episodes 50 --workers "$WORKERS" --root "$W/data"
fi
if [ ! -f "$ckpts/perceived/$CKPT/training_record.json" ]; then
  stage "finetune-base perceived ($CKPT budget) -> $ckpts"
  # the perception net's threads: the recorded checkpoints were trained at 2 (fine) and 1 (coarse); a reduction over
  # another count may round differently, so these give their hashes back
  threads=(); [ "$CKPT" = coarse ] && threads=(--torch-threads 1)
  dg finetune-base --vla perceived --ckpt "$CKPT" --task "$TASKS" --root "$W/data" --batch-size 16 --out "$ckpts" \
    "${init[@]}" "${threads[@]}"
fi
evalb() { dg eval --vla perceived --ckpt "$CKPT" --checkpoints "$ckpts" --task "$TASKS" --workers "$WORKERS" "$@"; }
stage "validation check: 10 per task, latency 0, gripper as a decision, a planned release at once"
evalb --split val --episodes 10 --latency-steps 0 --base-gripper release --out "$W/results-val/$NAME-release-K0"
stage "the base alone, latency 0, development seeds, raw (the paper's base arm; beside the paired rows below)"
evalb --episodes "$EPISODES" --latency-steps 0 --out "$W/results-base/$NAME-K0"
[ "$STOP_AFTER_BASE" = 1 ] && { stage "stopped after the base (STOP_AFTER_BASE=1)"; exit 0; }

stage "cache-chunks -> $W/caches-$NAME"
# one torchrun rank per worker, each taking whole shards: the store is byte for byte one process's in
# about half the time on 2 cores; one process uses one core
launch=""
[ "$WORKERS" -gt 1 ] && launch=".venv/bin/torchrun --standalone --nproc-per-node $WORKERS"
LAUNCH="$launch" dg cache-chunks --vla perceived --ckpt "$CKPT" --checkpoints "$ckpts" --root "$W/data" --task "$TASKS" \
  --out "$W/caches-$NAME" --batch-size 16 --num-workers 1
stage "cache-frames 128 px (DynaWM's training reads them instead of decoding video)"
dg cache-frames --size 128 --root "$W/data" --task "$TASKS" --out "$W/caches" --workers "$WORKERS"
run="$W/runs/d$NAME"
stage "train DynaWM (cpu, direct-start, 1,500 of 4,500 steps x 32) -> $run"
resume=""
if [ -f "$run/run.json" ] && [ -f "$run/checkpoints/last/training_state.pt" ]; then
  resume=--resume
elif [ -d "$run" ] && ! ls "$run"/checkpoints/step-* >/dev/null 2>&1; then
  rm -rf "$run"  # killed before its first checkpoint: nothing in it to keep
fi
if [ ! -d "$run/checkpoints/step-0001500" ]; then
  dg train --vla perceived --ckpt "$CKPT" --root "$W/data" --task "$TASKS" \
    --cache "$W/caches-$NAME/perceived-$CKPT.zarr" --frames "$W/caches/frames-128px.zarr" --size cpu \
    --variant direct-start --frame-stride 3 --steps 4500 \
    --stop-after 1500 --batch-size 32 --lr 3e-4 --warmup-steps 200 --val-every 750 --val-samples 512 \
    --save-every 750 --keep-checkpoints 6 --num-workers 0 --torch-threads 1 --out "$run" ${resume:+"$resume"}
fi
for K in $LATENCIES; do
  # both arms in one run (--also-base), episode by episode on the same seeds, so a row's pair is one run's; both
  # execute their gripper alike (the decision, a planned release at once). The DynaWM trained for K = 0 runs under
  # every latency here, which --allow-loop-mismatch says (and the results record)
  stage "base + DynaWM vs the base, both with the same gripper decision, latency $K"
  both=(--also-base --base-gripper release); [ "$K" = 0 ] || both+=(--allow-loop-mismatch)
  gate=(); tag=""; [ "$WAIT_HISTORY" = 1 ] && { gate=(--wait-history); tag=-waithist; }
  evalb --episodes "$EPISODES" --latency-steps "$K" --dynawm "$run/checkpoints/step-0001500" --gripper release "${both[@]}" \
    "${gate[@]}" --out "$res/d$NAME$tag-K$K"
done
dg report --results "$res" --out "$W/report-$NAME"
stage "done: $W/report-$NAME/report.md"
