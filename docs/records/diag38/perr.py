"""Session 38 diagnostic (not package code): the fine perceived base in closed loop, K0, validation seeds, with the
perceived target/basket logged against the simulator's per chunk; optionally the simulator's values substituted
(an oracle) everywhere, only near the target (EE within R), or only far from it.
usage: perr.py MODE CKPT TASKS N [START] > out.jsonl   MODE: perceived | oracle | near | far | basket | target | bfirst"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)
from dynagrasp_data.eval.job import EpisodeRunner, EvalConfig, Job, prepare_eval
from dynagrasp_data.policies.lerobot import history_frames, with_target
from dynagrasp_data.policies.perceived import PERCEIVED_INDEX

W = "/work/m/w35"
R = 0.06
import os

RELEASE = os.environ.get("RELEASE") == "1"
FREEZE = os.environ.get("FREEZE") == "1"
early = []
mode, ckpt, tasks, n = sys.argv[1], sys.argv[2], sys.argv[3].split(","), int(sys.argv[4])
start = int(sys.argv[5]) if len(sys.argv) > 5 else 0
cfg = EvalConfig(
    vla="perceived",
    ckpt=ckpt,
    tasks=tasks,
    episodes=n,
    checkpoint_root=Path(W + "/checkpoints"),
    split="val",
    out=Path(f"/tmp/perr-{mode}"),
    latency_steps=0,
    base_gripper="hysteresis",
)
plan = prepare_eval(cfg)
runner = EpisodeRunner(plan)
base = runner.base
log, truth = [], {}
first = np.zeros(4, np.float32)
orig_chunk = base.chunk


def chunk(env, obs, info):
    t = int(env.steps)
    base.observe(t, obs)
    true = with_target(obs, env)["target"][PERCEIVED_INDEX].astype(np.float32)
    truth[t] = true
    ee = env.data.site_xpos[env.ids.ee_site].copy()
    tgt = env.object_states()[env.spec_task.targets[0]]["pos"]
    d = float(np.linalg.norm(ee - tgt))
    per = base._pos[t].copy()
    if t == 0:
        first[:] = per
    log.append(
        {
            "t": t,
            "d": round(d, 4),
            "err_t": round(float(np.linalg.norm(per[:2] - true[:2])), 4),
            "err_b": round(float(np.linalg.norm(per[2:] - true[2:])), 4),
            "z": round(float(tgt[2]), 4),
            "db": round(float(np.linalg.norm(ee[:2] - true[2:])), 4),
            "ez": round(float(ee[2]), 4),
            "fw": round(float(np.asarray(obs["agent_pos"])[7:9].sum()), 4),
        }
    )
    if FREEZE:  # the basket is static in an episode: the median of its first 5 perceptions (steps 0-20), then held
        if t <= 20:
            early.append(base._pos[t][2:].copy())
        med = np.median(np.stack(early), axis=0)
        for s in history_frames(t, base.frame_offsets):
            base._pos[s] = np.concatenate([base._pos[s][:2], med]).astype(np.float32)
    use = mode in ("oracle", "basket", "target", "bfirst") or (mode == "near" and d < R) or (mode == "far" and d >= R)
    if use:
        want = history_frames(t, base.frame_offsets)
        saved = {s: base._pos[s] for s in want}
        for s in want:
            tr, p = truth.get(s, truth[min(truth)]), base._pos[s].copy()
            if mode == "basket":
                p[2:] = tr[2:]
            elif mode == "target":
                p[:2] = tr[:2]
            elif mode == "bfirst":
                p[2:] = first[2:]
            else:
                p = tr
            base._pos[s] = p
        try:
            return orig_chunk(env, obs, info)
        finally:
            base._pos.update(saved)
    return orig_chunk(env, obs, info)


def chunk_logged(env, obs, info):
    base.gripper = "raw"
    c = chunk(env, obs, info)
    log[-1]["g"] = [round(float(v), 3) for v in c[0, :, 6]]
    c[..., 6] = (c[..., 6] >= 0.5).astype(c.dtype)
    if RELEASE and c[0, 0, 6] >= 0.5 and (c[0, :, 6] < 0.5).any():
        c[0, :, 6] = 0.0  # the release the chunk plans, executed now
    return c


base.chunk = chunk_logged
for task in tasks:
    for i in range(start, start + n):
        seed = cfg.seed_start + i
        log, truth = [], {}
        early.clear()
        t0 = time.perf_counter()
        out = runner.run(Job(0, "base", task, seed, i, False))
        rec = out["record"]
        print(
            json.dumps(
                {
                    "mode": mode,
                    "task": task,
                    "seed": seed,
                    "success": rec["success"],
                    "steps": rec["steps"],
                    "wall": round(time.perf_counter() - t0, 1),
                    "chunks": log,
                }
            ),
            flush=True,
        )
