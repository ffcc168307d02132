"""Where a closed-loop arm sits and aims relative to its target, against the scripted expert's goal (issue 13).

Runs the DynaWM arm of a checkpoint (or, with ``base`` as the 4th argument, the frozen base arm) on one task and
seeds (use validation seeds, 900,000..), exactly as ``dynagrasp eval`` executes it, and at every replan records,
in cm [along, across] the target's direction of motion from the target: the end effector (``ee``), the expert's goal
at that state (``goal``: its interception law from privileged state, the interception point when far, the target's
lead when near), its interception point (``q``) and the end of the plan about to run (``plan_end``), with the
plan's height change (``plan_dz``, cm) and the end effector's height. Prints one line per episode (outcome), then
every third replan.

    PYTHONPATH=. .venv/bin/python scripts/diag_lead.py RUN_OR_CHECKPOINT speed-2 900000,900001 [dynawm|base]
"""

import json
import sys

import numpy as np
import torch

from dynagrasp_data.collect.experts import make_expert
from dynagrasp_data.eval.loop import DynaWMRef, FrameHistory, LoopConfig, Regenerator, next_plan
from dynagrasp_data.policies import resolve_policy
from dynagrasp_data.sim.env import make_env


def frame(p: np.ndarray, v: np.ndarray):
    """x -> [cm along, cm across] the target's planar velocity, from the target at ``p``."""
    u = v[:2] / max(float(np.linalg.norm(v[:2])), 1e-6)
    n = np.array([-u[1], u[0]])
    return lambda x: [round(float(np.dot(x[:2] - p[:2], u)) * 100, 1), round(float(np.dot(x[:2] - p[:2], n)) * 100, 1)]


def episode(task: str, seed: int, base, regen: Regenerator | None, stride: int, cfg: LoopConfig) -> tuple[dict, list]:
    env = make_env(task)
    expert = make_expert(env)  # queried for its goal only; it never acts
    obs, info = env.reset(seed=seed)
    base.reset(env, seed)
    expert.reset(obs, info)
    history = None
    if regen is not None:
        regen.reset(seed)
        history = FrameHistory(cfg.history, stride)
        history.reset(obs)
    gripper, t, done, rows = 0.0, 0, False, []
    while not done:
        ids = env.ids
        obj = expert._obj()
        p = env.data.xpos[ids.object_bodies[obj]].copy()
        v = env.data.qvel[ids.object_dof[obj]:ids.object_dof[obj] + 3].copy()
        cmd = env.controller.target_pos.copy()
        ee = env.data.site_xpos[ids.ee_site].copy()
        expert._predict()
        expert.track_t = 0
        q = expert._intercept(cmd, obj)
        w = float(np.clip((np.linalg.norm(p[:2] - ee[:2]) - 0.03) / 0.06, 0.0, 1.0))  # the expert's far/near blend
        goal = w * q[:2] + (1 - w) * (p[:2] + v[:2] * 0.05)
        plan, _, _ = next_plan(env, obs, info, base, cfg, gripper, regen, history)
        move = np.sum(np.array(plan)[:, :3], 0)
        rel = frame(p, v)
        rows.append({"t": t, "speed": round(float(np.linalg.norm(v[:2])), 3), "ee": rel(ee), "ee_z": round(float(ee[2]), 3),
                     "goal": rel(goal), "q": rel(q), "plan_end": rel(cmd + move), "plan_dz": round(float(move[2]) * 100, 1),
                     "grip": float(plan[-1][6])})
        for a in plan:
            obs, _, terminated, truncated, info = env.step(np.asarray(a, np.float32))
            t += 1
            gripper = float(np.clip(a[6], 0.0, 1.0))
            if history is not None:
                history.push(obs)
            if terminated or truncated:
                done = True
                break
    env.close()
    return {"task": task, "seed": seed, "success": bool(info["success"]), "steps": t}, rows


def main() -> None:
    torch.set_num_threads(1)
    run, task, seeds = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")]
    arm = sys.argv[4] if len(sys.argv) > 4 else "dynawm"
    ref = DynaWMRef.resolve(run)
    regen = Regenerator(ref, "cpu") if arm == "dynawm" else None
    base = resolve_policy("reactive", "coarse", None, "checkpoints").build("cpu")
    for seed in seeds:
        outcome, rows = episode(task, seed, base, regen, ref.frame_stride, LoopConfig())
        print(json.dumps(outcome), flush=True)
        for row in rows[::3]:
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
