"""Does a DynaWM checkpoint read the target's motion from its frame history? (issue 13, session 11)

Along the scripted expert's own trajectory (the training distribution; the expert drives, the model is only
queried), at every 5th step of the approach from step 15, the DynaWM plan (the first M = 5 actions of the
regenerated chunk) is computed from the real history, from a static one (the newest frame repeated) and from the
history reversed in time (the target seems to move backwards). One JSON line per query: the plan's end point along
the target's direction of motion (cm ahead of the target) for each, the expert's own next-5-step end point (what
the training target says) and the raw base chunk's. Identical ``real``/``static``/``reversed``: motion ignored.
Training reports the same question sim-free as ``motion_mm`` in every validation record.

    PYTHONPATH=. .venv/bin/python scripts/diag_motion_counterfactual.py RUN_OR_CHECKPOINT speed-2,speed-6 900000,900001
"""

import json
import sys

import numpy as np
import torch

from dynagrasp_data.collect.experts import make_expert
from dynagrasp_data.eval.loop import DynaWMRef, FrameHistory, Regenerator
from dynagrasp_data.model.train import static_history
from dynagrasp_data.policies import resolve_policy
from dynagrasp_data.sim.env import make_env

M = 5  # actions of a plan (eval's default n_action_steps)


def along(x: np.ndarray, p: np.ndarray, v: np.ndarray) -> float:
    """cm from the target ``p`` to ``x`` along the target's planar velocity ``v``."""
    u = v[:2] / max(float(np.linalg.norm(v[:2])), 1e-6)
    return round(float(np.dot(x[:2] - p[:2], u)) * 100, 2)


def episode(task: str, seed: int, regen: Regenerator, base, stride: int) -> list[dict]:
    env = make_env(task)
    expert = make_expert(env)
    obs, info = env.reset(seed=seed)
    base.reset(env, seed)
    expert.reset(obs, info)
    regen.reset(seed)
    history = FrameHistory(5, stride)
    history.reset(obs)
    actions, rows, pending, t = [], [], None, 0
    while True:
        if expert.phase == "approach" and t % 5 == 0 and t >= 15:
            ids = env.ids
            obj = expert._obj()
            p = env.data.xpos[ids.object_bodies[obj]].copy()
            v = env.data.qvel[ids.object_dof[obj]:ids.object_dof[obj] + 3].copy()
            cmd = env.controller.target_pos.copy()
            chunk, video = base.chunk(env, obs, info), history.video()
            variants = {"real": video, "static": static_history(torch.from_numpy(video)).numpy(),
                        "reversed": np.ascontiguousarray(video[:, :, ::-1])}
            ends = {name: cmd[:2] + regen.regenerate(chunk.copy(), vid, obs["agent_pos"])[0, :M, :2].sum(0)
                    for name, vid in variants.items()}
            ends["base"] = cmd[:2] + chunk[0, :M, :2].sum(0)
            pending = (t, p, v, cmd, ends)
        action = np.asarray(expert.act(obs, info), np.float32)
        actions.append(action)
        if pending is not None and t == pending[0] + M - 1:  # the expert's own next M actions are known now
            t0, p, v, cmd, ends = pending
            ends["expert"] = cmd[:2] + np.sum(np.array(actions[-M:])[:, :2], 0)
            rows.append({"task": task, "seed": seed, "t": t0, "speed": round(float(np.linalg.norm(v[:2])), 3),
                         **{k: along(x, p, v) for k, x in ends.items()}})
            pending = None
        obs, _, terminated, truncated, info = env.step(action)
        t += 1
        history.push(obs)
        if terminated or truncated or t > 150:
            break
    env.close()
    return rows


def main() -> None:
    torch.set_num_threads(1)
    run, tasks, seeds = sys.argv[1], sys.argv[2].split(","), [int(s) for s in sys.argv[3].split(",")]
    ref = DynaWMRef.resolve(run)
    regen = Regenerator(ref, "cpu")
    base = resolve_policy("reactive", "coarse", None, "checkpoints").build("cpu")
    for task in tasks:
        for seed in seeds:
            for row in episode(task, seed, regen, base, ref.frame_stride):
                print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
