#!/usr/bin/env bash
# The paper's protocol on DynaGrasp-32, from a bare machine to the report, stage by stage:
#   the pretrained start (both parts of a `perceived` checkpoint trained on a separate collection, PRETRAIN_DEMOS per
#   task from seed 500,000: the stand-in for the VLAs' pretraining, which both of the paper's checkpoints share; it
#   trains beside the collection of DynaGrasp-1600) -> the vision-only `perceived` base, one model for all tasks,
#   coarse and fine, both fine-tuned from that start on DynaGrasp-1600 (finetune-base --init-from) -> the 128 px frame
#   cache (zstd) -> per checkpoint: its chunks (cache-chunks, every FRAME_STEP-th frame, one torchrun rank per worker)
#   -> its DynaWM (train, the cpu size over its 4,500-step schedule) -> validation seeds (both arms, K = 0: the numbers
#   choices are made on) -> once every checkpoint's validation row is in, the test split once per checkpoint: both arms
#   at K = 0 (EPISODES per task) and K = 3 (K3_EPISODES per task) -> the privileged `reactive` control rows, coarse and
#   fine, at K = 0 -> the scripted expert on the test split (the ceiling) -> one report over every row.
# Every stage resumes (collect, finetune-base, cache-*, train --resume, eval from its episodes.jsonl); a finished
# stage costs seconds, so the same command continues an interrupted run. A stage's products are small (the start and
# base checkpoints, each DynaWM run's checkpoints and `done`, the results directories: `products` below), and the data
# and stores are collected or built only when a stage still needs them, so a new machine given the products of
# another (RESTORE=<a copy of them>) goes on from the first unfinished stage without collecting anything it does not
# need. The fine base trains beside the coarse base and then the coarse chain (its state policy takes one core). Costs on the 2-core CPU
# machine: docs/results.md.
# Settings (environment variables; the defaults are the protocol):
#   W=outputs/benchmark TASKS=all DEMOS=50 PRETRAIN_DEMOS=20 EPISODES=50 K3_EPISODES=20 VAL_EPISODES=10 CKPTS="coarse fine"
#   REACTIVE="coarse fine" FRAME_STEP=3 WORKERS=(cores) NICE=10
#   RESTORE: a directory of products (the layout of W) copied into W first, never over a file W has
#   STOP_AFTER: "bases" stops once the base checkpoints are trained (a machine's share of the work)
#   DYNAWM_AT=3000: the step of the DynaWM checkpoint the arms use (one of 1500, 3000, 4500)
#   BASE_STEPS, PERCEPTION_EPOCHS, DYNAWM_STEPS (the arms use its last step), MAX_STEPS (eval's episode cap): override
#   the budgets (the suite's tiny run; empty: the recipe's)
# `bash scripts/benchmark.sh products` lists the products of W (what to keep when the machine goes): the finished
# stages' checkpoints and results, the chunk stores of the DynaWMs still to train, and the resume points of a base or
# DynaWM run still training, which go on from there on a machine that collects the same seeds again (a dataset's
# fingerprint is its content, not its files).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}  # idle OpenMP threads sleep: a stage beside another loses less
W=${W:-outputs/benchmark}
TASKS=${TASKS:-all}
DEMOS=${DEMOS:-50}
PRETRAIN_DEMOS=${PRETRAIN_DEMOS:-20}
EPISODES=${EPISODES:-50}
K3_EPISODES=${K3_EPISODES:-20}
VAL_EPISODES=${VAL_EPISODES:-10}
CKPTS=${CKPTS:-"coarse fine"}
REACTIVE=${REACTIVE:-"coarse fine"}
FRAME_STEP=${FRAME_STEP:-3}
WORKERS=${WORKERS:-$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)}
NICE=${NICE:-10}
DYNAWM_AT=${DYNAWM_AT:-3000}
products() (  # what each stage leaves that the next machine needs: copy them there and RESTORE from them
  cd "$W" || exit 0
  # finished stages: the start's and the bases' checkpoints, the DynaWM runs' checkpoints, the results (a row's
  # episodes.jsonl included: an interrupted row goes on from its last episode)
  ls -d {pretrain,checkpoints}/*/*/{pretrained_model,training_record.json} results/ 2>/dev/null || true
  # a base still training: its setting and resume points (its label and frame stores are rebuilt from the data); a
  # finished state policy by its checkpoint and record alone (its resume point holds 4x the weights)
  for b in checkpoints/*/*/; do
    [ -f "$b"training_record.json ] && continue
    ls -d "$b"run/{setting.json,perception} 2>/dev/null || true
    if [ -f "$b"run/state/record.json ]; then ls -d "$b"run/state/{record.json,pretrained_model} 2>/dev/null || true
    else ls -d "$b"run/state 2>/dev/null || true; fi
  done
  # a DynaWM still to train: its base's chunk store (cache-chunks checks it and goes on; the frame cache is rebuilt)
  for c in caches/*.zarr; do
    n=${c#caches/}; n=${n%.zarr}
    [[ "$n" == frames-* || -f "runs/d$n/done" || ! -d "$c" ]] || echo "$c"
  done
  # a DynaWM run: finished, `done` and the checkpoint the arms use (at DYNAWM_AT; where it has none, its last); still
  # training, all of it (train --resume goes on from it)
  for r in runs/*/; do
    if [ -f "$r"done ]; then
      at="$r"checkpoints/step-$(printf %07d "$DYNAWM_AT")
      [ -d "$at" ] || at=$(ls -d "$r"checkpoints/step-* | tail -1)
      ls -d "$r"done "${at%/}"/
    elif [ -f "$r"run.json ]; then ls -d "$r"; fi
  done 2>/dev/null || true
)
if [ "${1:-}" = products ]; then products; exit 0; fi
[ -x .venv/bin/dynagrasp ] || scripts/setup.sh
dg() { nice -n "$NICE" ${LAUNCH:-} .venv/bin/dynagrasp "$@"; }
stage() { echo "== [$(date +%H:%M:%S)] $* =="; }
data="$W/data"; ckpts="$W/checkpoints"; res="$W/results"
base_budget=(); [ -n "${BASE_STEPS:-}" ] && base_budget+=(--steps "$BASE_STEPS")
[ -n "${PERCEPTION_EPOCHS:-}" ] && base_budget+=(--perception-epochs "$PERCEPTION_EPOCHS")
# DynaWM on 32 tasks: the `cpu` size's whole 4,500-step schedule (its checkpoints at 1,500, 3,000 and 4,500 kept), the
# arms using the one at DYNAWM_AT, chosen on validation seeds (docs/results.md; the `cpu` recipe's own 1,500 steps
# are ~0.6 of a pass over the 32 tasks' chunks)
dynawm_budget=(--steps 4500 --schedule-steps 4500 --warmup-steps 200 --save-every 1500 --val-every 1500 \
  --keep-checkpoints 3)
if [ -n "${DYNAWM_STEPS:-}" ]; then
  dynawm_budget=(--steps "$DYNAWM_STEPS" --save-every "$DYNAWM_STEPS" --val-every "$DYNAWM_STEPS")
  DYNAWM_AT=$DYNAWM_STEPS
fi


if [ -n "${RESTORE:-}" ]; then
  stage "restore the products in $RESTORE"
  mkdir -p "$W" && cp -rn "$RESTORE"/. "$W"/
fi

collected=""
need_data() {  # DynaGrasp-1600, collected (or finished) the first time a stage needs it
  [ -n "$collected" ] && return 0
  stage "collect $DEMOS demonstrations per task of $TASKS"
  dg collect --task "$TASKS" --episodes "$DEMOS" --workers "$@" --root "$data"
  collected=1
}
framed=""
need_frames() {
  [ -n "$framed" ] && return 0
  need_data "$WORKERS"
  stage "cache-frames 128 px, zstd (DynaWM's training reads them instead of decoding video)"
  dg cache-frames --size 128 --compression zstd --root "$data" --task "$TASKS" --out "$W/caches" --workers "$WORKERS"
  framed=1
}

start="$W/pretrain/perceived/fine/pretrained_model"
if [ ! -f "$W/pretrain/perceived/fine/training_record.json" ]; then
  stage "the pretrained start: $PRETRAIN_DEMOS demonstrations per task from seed 500,000, both parts trained on them"
  dg collect --task "$TASKS" --episodes "$PRETRAIN_DEMOS" --seed-start 500000 --workers "$WORKERS" --root "$W/pretrain-data"
  dg finetune-base --vla perceived --ckpt fine --task "$TASKS" --root "$W/pretrain-data" --batch-size 16 --epochs 1.5 \
    --perception-epochs 4 --out "$W/pretrain" "${base_budget[@]}" > "$W/pretrain.log" 2>&1 &
  pretraining=$!
  need_data 1  # one worker: the start's state policy has the other core
  wait "$pretraining" || { echo "the pretrained start failed: $W/pretrain.log" >&2; exit 1; }
fi

base() {  # the perceived base of checkpoint kind $1, fine-tuned from the pretrained start
  [ -f "$ckpts/perceived/$1/training_record.json" ] && return 0
  need_data "$WORKERS"
  dg finetune-base --vla perceived --ckpt "$1" --task "$TASKS" --root "$data" --batch-size 16 --init-from "$start" \
    --out "$ckpts" "${base_budget[@]}"
}
first=${CKPTS%% *}
rest=${CKPTS#"$first"}
stage "the perceived base, $first (and$rest beside it, then beside the $first chain)"
pids=()
for CK in $rest; do
  [ -f "$ckpts/perceived/$CK/training_record.json" ] && continue
  need_data "$WORKERS"
  base "$CK" > "$W/base-$CK.log" 2>&1 &
  pids+=("$!")
done
base "$first"
if [ "${STOP_AFTER:-}" = bases ]; then
  for p in "${pids[@]}"; do wait "$p" || { echo "a base failed: $W/base-*.log" >&2; exit 1; }; done
  stage "stopped after the bases (STOP_AFTER=bases); the products: bash scripts/benchmark.sh products"
  exit 0
fi

dynawm() {  # $1 vla, $2 ckpt: its chunks, its DynaWM; sets d to its checkpoint at DYNAWM_AT (no subshell: need_frames
  # is once)
  local run="$W/runs/d$1-$2"
  d=$run/checkpoints/step-$(printf %07d "$DYNAWM_AT")
  if [ ! -f "$run/done" ]; then train_dynawm "$@"; fi
  [ -d "$d" ] || { echo "$run has no checkpoint at step $DYNAWM_AT: set DYNAWM_AT to one it has" >&2; exit 2; }
}
train_dynawm() {  # $1 vla, $2 ckpt: the base's chunk store, then its DynaWM run (resumed where one was interrupted)
  local run="$W/runs/d$1-$2" resume=()
  need_frames
  local ranks=(); [ "$WORKERS" -gt 1 ] && ranks=(.venv/bin/torchrun --standalone --nproc-per-node "$WORKERS")
  nice -n "$NICE" "${ranks[@]}" .venv/bin/dynagrasp cache-chunks --vla "$1" --ckpt "$2" --checkpoints "$ckpts" \
    --root "$data" --task "$TASKS" --frame-step "$FRAME_STEP" --out "$W/caches/$1-$2.zarr"
  if [ -f "$run/checkpoints/last/training_state.pt" ]; then
    resume=(--resume)
  elif [ -d "$run" ] && ! ls "$run"/checkpoints/step-* >/dev/null 2>&1; then
    rm -rf "$run"  # killed before its first checkpoint: nothing in it to keep
  fi
  dg train --vla "$1" --ckpt "$2" --root "$data" --task "$TASKS" --cache "$W/caches/$1-$2.zarr" \
    --frames "$W/caches/frames-128px.zarr" --num-workers 0 --torch-threads 1 --out "$run" "${dynawm_budget[@]}" \
    "${resume[@]}"
  touch "$run/done"
}

arms() {  # $1 vla, $2 ckpt, $3 DynaWM checkpoint, then the arms' gripper flags: sets ev, the eval of both arms
  ev=(eval --vla "$1" --ckpt "$2" --checkpoints "$ckpts" --task "$TASKS" --workers "$WORKERS" --also-base --dynawm "$3")
  ev+=("${@:4}")
  [ -n "${MAX_STEPS:-}" ] && ev+=(--max-steps "$MAX_STEPS")
  return 0
}
val() {  # the validation seeds, both arms, K = 0: the numbers choices are made on
  arms "$@"
  stage "$1 $2: validation, both arms, K = 0"
  dg "${ev[@]}" --split val --episodes "$VAL_EPISODES" --latency-steps 0 --out "$res/val-$1-$2-K0"
}
tests() {  # the test split, once per final setting
  arms "$@"
  stage "$1 $2: test, both arms, K = 0"
  dg "${ev[@]}" --split test --episodes "$EPISODES" --latency-steps 0 --out "$res/test-$1-$2-K0"
  if [ "$1" = perceived ]; then
    stage "$1 $2: test, both arms, K = 3 (the DynaWM trained for K = 0)"
    dg "${ev[@]}" --split test --episodes "$K3_EPISODES" --latency-steps 3 --allow-loop-mismatch \
      --out "$res/test-$1-$2-K3"
  fi
}

# the arms' gripper (chosen on validation seeds, docs/results.md): the decision with its planned release at once;
# coarse DynaWM regenerates once its frame history is real
grip=(--base-gripper release --gripper release)
gate() { flags=("${grip[@]}"); [ "$1" = coarse ] && flags+=(--wait-history); return 0; }
# every checkpoint's validation row before any test row: each choice is made before the test split is run
for CK in $CKPTS; do
  if [ "$CK" != "$first" ] && [ ${#pids[@]} -gt 0 ]; then
    stage "waiting for the $CK base"
    for p in "${pids[@]}"; do wait "$p" || { echo "the $CK base failed: $W/base-$CK.log" >&2; exit 1; }; done
    pids=()
  fi
  stage "perceived $CK: chunks and DynaWM"
  dynawm perceived "$CK"
  gate "$CK"
  val perceived "$CK" "$d" "${flags[@]}"
done
for CK in $CKPTS; do
  dynawm perceived "$CK"  # trained: its checkpoint at DYNAWM_AT
  gate "$CK"
  tests perceived "$CK" "$d" "${flags[@]}"
done
for CK in $REACTIVE; do
  stage "reactive $CK (privileged control): chunks and DynaWM"
  dynawm reactive "$CK"
  val reactive "$CK" "$d"
  tests reactive "$CK" "$d"
done
stage "the scripted expert on the test split: the ceiling beside Tables 1 and 2"
ex=(eval --vla expert --task "$TASKS" --workers "$WORKERS" --split test --episodes "$EPISODES" --out "$res/test-expert")
[ -n "${MAX_STEPS:-}" ] && ex+=(--max-steps "$MAX_STEPS")
dg "${ex[@]}"
stage "report"
dg report --results "$res" --out "$W/report"
stage "done: $W/report/report.md"
