"""Closed-loop ablation of the perceived base's velocity estimate (diagnosis only)."""
import json
import sys

import numpy as np

from dynagrasp_data.eval.loop import LoopConfig, run_episode
from dynagrasp_data.policies.lerobot import with_target
from dynagrasp_data.policies.perceived import PerceivedStateBase, chosen_goals
from dynagrasp_data.sim.env import make_env

ck, mode, tasks, seeds = sys.argv[1], sys.argv[2], sys.argv[3].split(","), [int(s) for s in sys.argv[4].split(",")]
base0 = PerceivedStateBase(ck)
lag = base0.perception.lag
out = []
npts = []
for task in tasks:
    env = make_env(task)
    for seed in seeds:
        base = base0.fork()
        orig = base._inputs
        errs = []
        def inputs(env_, obs, base=base, orig=orig, errs=errs):
            tgt, st = orig(env_, obs)
            t = int(env_.steps)
            true = with_target(obs, env_)["target"]
            if mode == "truevel":
                tgt[:, 2:4] = true[2:4]
            elif mode.startswith("lsfit"):
                span = int(mode[5:] or 2 * lag)
                cur = base._seen[t]
                k = int(chosen_goals(cur.placed[None], cur.present[None])[0])
                pts = [(s, p.pos[k, :2]) for s, p in sorted(base._seen.items()) if t - span <= s <= t]
                npts.append(len(pts))
                if len(pts) >= 3:
                    x = np.array([s for s, _ in pts], float)
                    y = np.stack([p for _, p in pts])
                    xc = x - x.mean()
                    slope = (xc[:, None] * (y - y.mean(0))).sum(0) / (xc ** 2).sum()
                    def at(s):
                        return y.mean(0) + slope * (s - x.mean())
                    tgt[1, :2], tgt[0, :2] = at(t), at(t - lag)
                    tgt[1, 2:4] = tgt[0, 2:4] = slope * 30.0
            elif mode == "truepos":
                tgt[1, :2] = true[:2]
                tgt[0, :2] = true[:2] - true[2:4] * lag / 30.0
            elif mode == "truestate":
                tgt[1, :4] = true[:4]
                tgt[0, :2] = true[:2] - true[2:4] * lag / 30.0
                tgt[0, 2:4] = true[2:4]
            elif mode in ("fit20", "ls"):
                cur = base._seen[t]
                k = int(chosen_goals(cur.placed[None], cur.present[None])[0])
                if mode == "fit20":
                    s0 = max(0, t - 2 * lag)
                    pts = [(s0, base._seen[s0].pos[k, :2]), (t, cur.pos[k, :2])] if s0 < t else []
                else:
                    pts = [(s, p.pos[k, :2]) for s, p in sorted(base._seen.items()) if t - 2 * lag <= s <= t]
                if len(pts) >= 2 and pts[-1][0] > pts[0][0]:
                    x = np.array([s for s, _ in pts], float) / 30.0
                    y = np.stack([p for _, p in pts])
                    xc = x - x.mean()
                    v = (xc[:, None] * (y - y.mean(0))).sum(0) / (xc ** 2).sum()
                    tgt[1, 2:4] = v
            errs.append(float(np.linalg.norm(tgt[1, :2] - true[:2])))
            return tgt, st
        base._inputs = inputs
        r = run_episode(env, base, seed, LoopConfig(base_gripper="release"))
        out.append({"task": task, "seed": seed, "success": bool(r.success), "pos_err_median_mm": 1000 * float(np.median(errs))})
        print(json.dumps(out[-1]), flush=True)
print("points per fit", np.bincount(npts) if npts else None)
print(mode, "successes", sum(o["success"] for o in out), "of", len(out))
