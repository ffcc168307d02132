#!/bin/bash
# Session 38: the rows of the adopted base (held basket + planned release; checkpoints-held), one stage at a time, each
# resumable: rerun this. Order: the fine and coarse base rows (K = 0), then per checkpoint its chunk cache, its DynaWM,
# + DynaWM K = 0, and K = 3 with both arms. Both arms execute the gripper with `release`.
set -u
W=/work/m/w35; E=/work/m/exp38; C=$W/checkpoints-held
cd /work/main
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
dg() { nice -n 10 .venv/bin/dynagrasp "$@"; }
ev() { local ck=$1; shift; dg eval --vla perceived --ckpt $ck --checkpoints $C --task base,speed --episodes 50 --workers 2 "$@"; }
for CK in fine coarse; do
  echo "[$(date +%T)] $CK base K0"; ev $CK --latency-steps 0 --base-gripper release --out $W/results/perceived-$CK-held-release-K0 || exit 1
done
for CK in fine coarse; do
  NAME=held-perceived-$CK; run=$W/runs/d$NAME
  echo "[$(date +%T)] cache-chunks $CK"
  nice -n 10 .venv/bin/torchrun --standalone --nproc_per_node 2 .venv/bin/dynagrasp cache-chunks --vla perceived --ckpt $CK \
    --checkpoints $C --root $W/data --task base,speed --out $W/caches-$NAME --batch-size 16 --num-workers 1 > $E/cache-$NAME.log 2>&1 || exit 1
  echo "[$(date +%T)] DynaWM $CK"
  resume=""; [ -f $run/run.json ] && [ -f $run/checkpoints/last/training_state.pt ] && resume=--resume
  if [ ! -d $run/checkpoints/step-0001500 ]; then
    dg train --vla perceived --ckpt $CK --root $W/data --task base,speed \
      --cache $W/caches-$NAME/perceived-$CK.zarr --frames $W/caches/frames-128px.zarr --size cpu \
      --variant direct-start --frame-stride 3 --steps 4500 \
      --stop-after 1500 --batch-size 32 --lr 3e-4 --warmup-steps 200 --val-every 750 --val-samples 512 \
      --save-every 750 --keep-checkpoints 6 --num-workers 0 --torch-threads 1 --out $run $resume > $E/dwm-$NAME.log 2>&1 || exit 1
  fi
  d=$run/checkpoints/step-0001500
  echo "[$(date +%T)] $CK + DynaWM K0"; ev $CK --latency-steps 0 --dynawm $d --gripper release --out $W/results/dheld-perceived-$CK-K0 || exit 1
  echo "[$(date +%T)] $CK K3 both arms"; ev $CK --latency-steps 3 --dynawm $d --gripper release --also-base --base-gripper release \
    --out $W/results/dheld-perceived-$CK-K3 || exit 1
done
echo "chain4 done $(date)"
