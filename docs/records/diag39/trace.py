"""Session 39 diagnostic (not package code): the held fine base and its DynaWM (dheld-perceived-fine step 1500), K0,
both arms with `release`, validation seeds; every step's EE and ball positions, gripper command and finger width logged (WAIT=1: --wait-history).
usage: trace.py ARM TASK N [START] > out.jsonl"""
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)
from dynagrasp_data.eval.job import EpisodeRunner, EvalConfig, Job, prepare_eval

W = "/work/m/w35"
arm, task, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
start = int(sys.argv[4]) if len(sys.argv) > 4 else 0
cfg = EvalConfig(vla="perceived", ckpt="fine", tasks=[task], episodes=n + start, checkpoint_root=Path(W + "/checkpoints-held"),
                 split="val", out=Path("/tmp/trace39"), latency_steps=0, base_gripper="release", gripper="release",
                 dynawm=Path(W + "/runs/dheld-perceived-fine/checkpoints/step-0001500"), also_base=True, wait_history=os.environ.get("WAIT") == "1")
runner = EpisodeRunner(prepare_eval(cfg))
env = runner.env(task)
orig = env.step
log = []
def step(a):
    out = orig(a)
    ee = env.data.site_xpos[env.ids.ee_site].copy()
    tgt = env.object_states()[env.spec_task.targets[0]]["pos"]
    log.append([int(env.steps), *np.round(ee, 3).tolist(), *np.round(tgt, 3).tolist(), round(float(a[6]), 2),
                round(float(np.asarray(out[0]["agent_pos"])[7:9].sum()), 4)])
    return out
env.step = step
for i in range(start, start + n):
    seed = cfg.seed_start + i
    log.clear()
    t0 = time.perf_counter()
    rec = runner.run(Job(0, arm, task, seed, i, False))["record"]
    print(json.dumps({"arm": arm, "task": task, "seed": seed, "success": rec["success"], "steps": rec["steps"],
                      "wall": round(time.perf_counter() - t0, 1), "log": log}), flush=True)
