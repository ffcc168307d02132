"""Does a base policy look at the target? Moves the target and watches the chunk (issue 18).

Replays demonstration ``--episode`` of TASK in the simulator up to each frame of ``--at``; there, puts the target
at a 3 x 3 grid of positions around where it is (``--offset`` m apart, its height and orientation kept, at rest),
renders the views and samples the base's chunk with the same seed at every placement. A policy that sees the
target steers towards it: its chunk's net displacement in the table plane turns with the target (cosine to the
gripper-to-target direction near 1) and changes with the placement. A blind one sends the same chunk whatever
the placement. The privileged ``reactive`` base on the same states is the positive control.

A base with an observation history (``frame_offsets``, e.g. the frame 10 steps back) is shown each past frame as
recorded with the target displaced alike (``--move all``: the same motion, displaced), or only the past frames'
target displaced (``--move past``: the same current view, another motion; a one-frame policy cannot tell these
apart, so its spread is 0 by construction; the reactive control reads the current position and moves 0 too).

    PYTHONPATH=. .venv/bin/python scripts/diag_base_target.py CHECKPOINT ROOT TASK [--episode 0] [--at 0,15,30]

Prints, per frame and policy: the mean cosine of displacement and gripper-to-target direction, the spread of
the displacement over placements (mm, how much the chunk changes with the target) and the share of that spread
the target position explains (R^2 of a linear fit).
"""

import argparse

import mujoco
import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dynagrasp_data.datasets import dataset_refs, episode_seeds, repo_id
from dynagrasp_data.features import ACTION
from dynagrasp_data.policies.lerobot import LeRobotPolicy, history_frames, lerobot_batch
from dynagrasp_data.policies.reactive import ReactivePolicy
from dynagrasp_data.sim.env import make_env


def place(env, obj: int, xy: np.ndarray) -> None:
    """Puts object ``obj``'s free joint at ``xy`` (height and orientation kept), at rest; recomputes positions."""
    body = env.ids.object_bodies[obj]
    jnt = env.model.body_jntadr[body]
    qa, va = env.model.jnt_qposadr[jnt], env.model.jnt_dofadr[jnt]
    env.data.qpos[qa:qa + 2] = xy
    env.data.qvel[va:va + 6] = 0.0
    mujoco.mj_forward(env.model, env.data)


def fit_r2(x: np.ndarray, y: np.ndarray) -> float:
    """R^2 of the least-squares fit y ~ [x, 1] (x (N, 2), y (N, 2))."""
    X = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    res = ((y - X @ coef) ** 2).sum()
    tot = ((y - y.mean(0)) ** 2).sum()
    return float(1.0 - res / tot) if tot > 0 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="lerobot checkpoint dir (a pretrained_model)")
    ap.add_argument("root", help="collection root")
    ap.add_argument("task")
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--at", default="0,15,30", help="frames of the demonstration to probe, comma-separated")
    ap.add_argument("--offset", type=float, default=0.08, help="m between placements")
    ap.add_argument("--move", choices=("all", "past"), default="all",
                    help="a base with a history: displace the target in every frame it reads, or in the past ones only")
    args = ap.parse_args()
    torch.set_num_threads(1)
    task, root, ep = args.task, args.root, args.episode
    at = sorted(int(a) for a in args.at.split(","))
    ref = dataset_refs(root, [task])[0]
    ds = LeRobotDataset(repo_id(task), root=f"{root}/{task}")
    first = int(sum(ref.episode_lengths[:ep]))
    pol = LeRobotPolicy(args.checkpoint)
    reactive = ReactivePolicy()
    env = make_env(task)
    obs, info = env.reset(seed=episode_seeds(f"{root}/{task}")[ep])
    obj = env.spec_task.targets[0]
    grid = args.offset * np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], float)  # (9, 2)
    body = env.ids.object_bodies[obj]
    t = 0
    states = {0: (env.data.qpos.copy(), env.data.qvel.copy())}  # step -> the simulator's state (the history's frames)
    for stop in at:
        while t < stop:
            obs, _, _, _, info = env.step(ds[first + t][ACTION].numpy())
            t += 1
            states[t] = (env.data.qpos.copy(), env.data.qvel.copy())
        centre = env.data.xpos[body][:2].copy()
        ee = env.data.site_xpos[env.ids.ee_site][:2].copy()
        rows = {"policy": [], "reactive": []}
        targets = []
        steps = history_frames(t, pol.frame_offsets)  # oldest first; the last is t
        for g in grid:
            frames = []
            for k, s in enumerate(steps):
                env.data.qpos[:], env.data.qvel[:] = states[s]
                mujoco.mj_forward(env.model, env.data)
                if args.move == "all" or k < len(steps) - 1:
                    place(env, obj, env.data.xpos[body][:2] + g)
                frames.append(env._obs())
            targets.append(env.data.xpos[body][:2].copy())  # the current frame's target
            batch = lerobot_batch(frames if len(frames) > 1 else frames[0], info["instruction"])
            rows["policy"].append(pol.chunk_batch(batch, seed=0)[0][:, :2].sum(0))
            rows["reactive"].append(reactive.chunk_from_env(env, info)[0][:, :2].sum(0))
        env.data.qpos[:], env.data.qvel[:] = states[t]
        mujoco.mj_forward(env.model, env.data)
        if args.move == "past":  # the current target is where it is: its spread says what the motion alone does
            targets = [centre - g for g in grid]  # the past displaced by +g reads as a velocity towards -g
        targets = np.array(targets)  # (9, 2)
        to_target = targets - ee
        for name, d in rows.items():
            d = np.array(d)  # (9, 2) net xy displacement of the chunk
            cos = (d * to_target).sum(1) / (np.linalg.norm(d, axis=1) * np.linalg.norm(to_target, axis=1) + 1e-12)
            spread = 1e3 * np.linalg.norm(d - d.mean(0), axis=1).mean()
            print(f"t={stop:3d} {name:8s} cos(chunk, to target) {cos.mean():+.2f} (min {cos.min():+.2f}) | "
                  f"net move {1e3 * np.linalg.norm(d, axis=1).mean():6.1f} mm, spread over placements "
                  f"{spread:5.1f} mm, R^2 on target {fit_r2(targets, d):.2f}")


if __name__ == "__main__":
    main()
