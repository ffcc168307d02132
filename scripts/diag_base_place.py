"""Where does a base fail a placing task: the grasp, or the basket? (issue 18)

Runs closed-loop episodes of a base checkpoint on placing tasks (validation seeds, latency 0, the gripper executed as
a decision unless ``--raw``) and follows the target: whether it was lifted (5 cm above where it started), and where
it was let go of (the last lifted position before it fell back, or where it is at the end): inside the instructed
basket, inside the other basket, or neither, and its distance to each basket's centre. A base that grasps and then
drops the object between the baskets, or in the other one, cannot tell which basket the task asks for (a policy
without the instruction sees two baskets and nothing that says which).

    MUJOCO_GL=egl PYTHONPATH=. .venv/bin/python -u scripts/diag_base_place.py CHECKPOINT TASKS [--episodes 4]
"""

import argparse

import numpy as np
import torch

from dynagrasp_data.eval.loop import LoopConfig, run_episode
from dynagrasp_data.policies.lerobot import LeRobotPolicy
from dynagrasp_data.seeds import VALIDATION_SEEDS
from dynagrasp_data.sim.env import make_env

LIFTED = 0.05  # m above the target's starting height


class Follow:
    """Per-step callback: the target's height rise, the last lifted position, the baskets' centres."""

    def __init__(self, target: int):
        self.target, self.z0, self.max_rise, self.release, self.last, self.baskets = target, None, 0.0, None, None, None

    def __call__(self, obs: dict, info: dict) -> None:
        p = np.asarray(info["objects"][self.target]["pos"], float)
        if self.z0 is None:
            self.z0 = p[2]
            self.baskets = [(b["color"], np.asarray(b["pos"], float)) for b in info["baskets"]]
        rise = p[2] - self.z0
        self.max_rise = max(self.max_rise, rise)
        if rise >= LIFTED:
            self.release = p.copy()  # the last lifted position: where it was let go of, once it falls
        self.last = p.copy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="lerobot checkpoint dir (a pretrained_model)")
    ap.add_argument("tasks", help="comma-separated placing tasks, e.g. speed-1,speed-2")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--raw", action="store_true", help="execute the base's gripper commands as they are")
    args = ap.parse_args()
    torch.set_num_threads(1)
    pol = LeRobotPolicy(args.checkpoint)
    cfg = LoopConfig(base_gripper="raw" if args.raw else "hysteresis")
    totals = {"episodes": 0, "lifted": 0, "goal": 0, "other": 0, "neither": 0, "success": 0}
    for task in args.tasks.split(","):
        env = make_env(task, render_images=pol.needs_images)
        spec = env.spec_task
        if spec.success.kind != "place":
            raise SystemExit(f"{task} is a {spec.success.kind} task: this diagnosis is for placing tasks")
        goal = spec.success.goals[0].basket
        for i in range(args.episodes):
            seed = VALIDATION_SEEDS.start + i
            f = Follow(spec.targets[0])
            r = run_episode(env, pol, seed, cfg, on_frame=f)
            lifted = f.max_rise >= LIFTED
            at = f.release if lifted else f.last
            d = [float(np.linalg.norm(at[:2] - c[:2])) for _, c in f.baskets]
            half = [b.inner / 2 for b in spec.baskets]
            inside = [bool(np.all(np.abs(at[:2] - c[:2]) < h)) for (_, c), h in zip(f.baskets, half, strict=True)]
            where = ("goal" if inside[goal] else "other" if any(inside) else "neither") if lifted else "-"
            totals["episodes"] += 1
            totals["lifted"] += lifted
            totals["success"] += r.success
            if lifted:
                totals[where] += 1
            names = " ".join(f"{c} {1e3 * x:.0f} mm" for (c, _), x in zip(f.baskets, d, strict=True))
            print(f"{task} seed {seed}: success {r.success} lifted {lifted} (max rise {1e3 * f.max_rise:.0f} mm) "
                  f"let go over: {where}; instructed {spec.baskets[goal].color}; distance to {names}", flush=True)
        env.close()
    n = totals["lifted"] or 1
    print(f"all: {totals['success']}/{totals['episodes']} succeed, {totals['lifted']} lifted; of the lifted, let go "
          f"over the instructed basket {totals['goal']}, the other {totals['other']}, neither {totals['neither']} "
          f"({100 * totals['goal'] / n:.0f} / {100 * totals['other'] / n:.0f} / {100 * totals['neither'] / n:.0f} %)")


if __name__ == "__main__":
    main()
