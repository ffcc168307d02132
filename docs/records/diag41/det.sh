#!/bin/bash
# Session 41: is DynaWM's training bit-reproducible on one machine? Two fresh runs of chain6's command, stopped at
# step 100 (saved there), compared by checkpoint hash; then the chain's step-750 checkpoint against a third run to 750.
set -u
W=/work/m/w35; cd /work/main
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1
t() { nice -n 15 .venv/bin/dynagrasp train --vla perceived --ckpt fine --root $W/data --task base,speed \
  --cache $W/caches-held-perceived-fine/perceived-fine.zarr --frames $W/caches/frames-128px.zarr --size cpu \
  --variant direct-start --frame-stride 3 --steps 4500 --stop-after $1 --batch-size 32 --lr 3e-4 --warmup-steps 200 \
  --val-every 750 --val-samples 512 --save-every $1 --keep-checkpoints 6 --num-workers 0 --torch-threads 1 --out $2; }
h() { .venv/bin/python -c "from dynagrasp_data.policies.base import checkpoint_hash as h; print(h('$1'))"; }
for r in a b; do [ -d /work/m/exp41/det-$r/checkpoints/step-0000100 ] || t 100 /work/m/exp41/det-$r > /work/m/exp41/det-$r.log 2>&1; done
echo "step 100: $(h /work/m/exp41/det-a/checkpoints/step-0000100) $(h /work/m/exp41/det-b/checkpoints/step-0000100)"
