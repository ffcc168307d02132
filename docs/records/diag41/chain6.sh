#!/bin/bash
# Session 41: chain5 for a DynaWM trained again on this machine. The fine DynaWM of sessions 38-40's rows
# (377a82cbfa82) was lost with its machine; retrained by the same command on the rebuilt (hash-identical) base, it
# came out another checkpoint, so its rows are new rows (prefix dheld41-), and the start (ungated or --wait-history)
# is chosen again on validation, for this checkpoint, by the same rule (diag39/pick.py). Per checkpoint (fine, then
# coarse), one stage at a time, each resumable (rerun this): base K = 0 (done rows skip); cache; DynaWM;
# validation pair; pick; + DynaWM K = 0 of the choice; K = 3 both arms of the choice. `release` in both arms.
set -u
W=/work/m/w35; E=/work/m/exp41; C=$W/checkpoints-held; R=/work/main/docs/records/diag39
cd /work/main
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
dg() { nice -n 10 .venv/bin/dynagrasp "$@"; }
ev() { local ck=$1; shift; dg eval --vla perceived --ckpt $ck --checkpoints $C --task base,speed --workers 2 "$@"; }
for CK in ${CKS:-fine coarse}; do
  NAME=held-perceived-$CK; run=$W/runs/d$NAME; d=$run/checkpoints/step-0001500; P=dheld41
  echo "[$(date +%T)] $CK base K0"; ev $CK --episodes 50 --latency-steps 0 --base-gripper release --out $W/results/perceived-$CK-held-release-K0 || exit 1
  echo "[$(date +%T)] cache-chunks $CK"
  nice -n 10 .venv/bin/torchrun --standalone --nproc_per_node 2 .venv/bin/dynagrasp cache-chunks --vla perceived --ckpt $CK \
    --checkpoints $C --root $W/data --task base,speed --out $W/caches-$NAME --batch-size 16 --num-workers 1 >> $E/cache-$NAME.log 2>&1 || exit 1
  if [ ! -d $d ]; then
    echo "[$(date +%T)] DynaWM $CK"
    resume=""; [ -f $run/run.json ] && [ -f $run/checkpoints/last/training_state.pt ] && resume=--resume
    dg train --vla perceived --ckpt $CK --root $W/data --task base,speed \
      --cache $W/caches-$NAME/perceived-$CK.zarr --frames $W/caches/frames-128px.zarr --size cpu \
      --variant direct-start --frame-stride 3 --steps 4500 \
      --stop-after 1500 --batch-size 32 --lr 3e-4 --warmup-steps 200 --val-every 750 --val-samples 512 \
      --save-every 750 --keep-checkpoints 6 --num-workers 0 --torch-threads 1 --out $run $resume >> $E/dwm-$NAME.log 2>&1 || exit 1
  fi
  echo "[$(date +%T)] $CK validation: + DynaWM ungated, then --wait-history"
  ev $CK --split val --episodes 20 --latency-steps 0 --dynawm $d --gripper release --out $W/results-val/$P-$CK-K0 || exit 1
  ev $CK --split val --episodes 20 --latency-steps 0 --dynawm $d --gripper release --wait-history --out $W/results-val/$P-$CK-waithist-K0 || exit 1
  choice=$(.venv/bin/python $R/pick.py $W/results-val/$P-$CK-K0 $W/results-val/$P-$CK-waithist-K0 $E/pick-$CK.json) || exit 1
  echo "[$(date +%T)] $CK choice: $choice ($(cat $E/pick-$CK.json | tr -d '\n ' | cut -c1-120))"
  if [ $choice = wait ]; then flag=--wait-history; tag=-waithist; else flag=""; tag=""; fi
  if [ $CK = fine ] && [ $choice = ungated ]; then
    # measured in session 39 with the first checkpoint (377a82cbfa82; docs/records/dheld-perceived-fine-K0), which
    # validation finds the same policy as this one (95 = 95 of 160, 6 episodes apart): K = 3 first, this one's K = 0
    # row as a replicate at the end
    echo "[$(date +%T)] $CK + DynaWM K0: session 39's row (377a82cbfa82); this checkpoint's at the end"
  else
    echo "[$(date +%T)] $CK + DynaWM K0$tag"; ev $CK --episodes 50 --latency-steps 0 --dynawm $d --gripper release $flag --out $W/results/$P-perceived-$CK$tag-K0 || exit 1
  fi
  echo "[$(date +%T)] $CK K3 both arms$tag"; ev $CK --episodes 50 --latency-steps 3 --dynawm $d --gripper release $flag --also-base --base-gripper release \
    --out $W/results/$P-perceived-$CK$tag-K3 || exit 1
done
if [ "$(.venv/bin/python -c "import json;print(json.load(open('$E/pick-fine.json'))['choice'])")" = ungated ]; then
  d=$W/runs/dheld-perceived-fine/checkpoints/step-0001500
  echo "[$(date +%T)] fine + DynaWM K0, this checkpoint (replicate of session 39's row)"
  ev fine --episodes 50 --latency-steps 0 --dynawm $d --gripper release --out $W/results/dheld41-perceived-fine-K0 || exit 1
fi
echo "chain6 done $(date)"
