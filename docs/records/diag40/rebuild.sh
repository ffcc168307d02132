#!/bin/bash
# Session 40: /work/m was gone; rebuild the held base bit for bit (session 35's recipe and thread counts), stages
# overlapped on the 2 cores, every stage resumable (rerun this). Then check the hashes against the records.
set -u
W=/work/m/w35; E=/work/m/exp40; mkdir -p $E
cd /work/main
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
dg() { nice -n 10 .venv/bin/dynagrasp "$@"; }
PRE=objects,obstacle,environment
echo "[$(date +%T)] collect $PRE (2 workers)"
dg collect --task $PRE --episodes 50 --workers 2 --root $W/data >> $E/collect-pre.log 2>&1 || exit 1
echo "[$(date +%T)] pretraining beside collect base,speed (1 worker)"
( if [ ! -f $W/pretrain/perceived/fine/training_record.json ]; then
    dg finetune-base --vla perceived --ckpt fine --task $PRE --root $W/data --batch-size 16 \
      --epochs 1.5 --perception-epochs 1 --out $W/pretrain >> $E/pretrain.log 2>&1 || exit 1
  fi ) &
pre=$!
( dg collect --task base,speed --episodes 50 --workers 1 --root $W/data >> $E/collect-bs.log 2>&1 || exit 1
  dg cache-frames --size 128 --root $W/data --task base,speed --out $W/caches --workers 1 >> $E/frames.log 2>&1 || exit 1 ) &
bs=$!
wait $pre || { echo pretrain failed; exit 1; }
wait $bs || { echo collect base,speed failed; exit 1; }
init=(--init-from $W/pretrain/perceived/fine)
echo "[$(date +%T)] coarse (1 thread) beside fine"
( if [ ! -f $W/checkpoints/perceived/coarse/training_record.json ]; then
    dg finetune-base --vla perceived --ckpt coarse --task base,speed --root $W/data --batch-size 16 --out $W/checkpoints \
      "${init[@]}" --torch-threads 1 >> $E/coarse.log 2>&1 || exit 1
  fi ) &
co=$!
if [ ! -f $W/checkpoints/perceived/fine/training_record.json ]; then
  dg finetune-base --vla perceived --ckpt fine --task base,speed --root $W/data --batch-size 16 --out $W/checkpoints \
    "${init[@]}" >> $E/fine.log 2>&1 || exit 1
fi
wait $co || { echo coarse failed; exit 1; }
[ -e $W/checkpoints-held ] || ln -s $W/checkpoints $W/checkpoints-held
grep -h '"hash"' $W/checkpoints/perceived/*/training_record.json | tail -n 4
echo "[$(date +%T)] rebuild done"
