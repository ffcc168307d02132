"""Collection throughput against the raw env step rate of the same task, measured side by side in one run.

Prints, for one task (default obstacle-2):
  raw env      env.step (IK + physics + 3 renders) with small random actions, one process, LP_NUM_THREADS=1
  env+expert   the same with the scripted expert choosing the actions (the simulation a worker runs)
  collect w=1  ``dynagrasp collect`` into a fresh root with one simulation worker (writer in the main process)
  collect w=2  the same with two workers
as control steps/s (all attempts simulated) and images/s written (3 per kept frame), steady state: from the
first finished episode to the end of the run, so the workers' start-up (~3 s of imports) is left out; the
wall-clock rate including start-up is printed beside it. Ratios: collect w=1 / raw (target >= 0.8),
collect w=2 / collect w=1 (target >= 1.7), and each against env+expert (the ceiling a worker can reach).

    .venv/bin/python bench/bench_collect.py --task obstacle-2 --episodes 12
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software rasterizer: one thread = one core

import numpy as np  # noqa: E402

from dynagrasp_data.collect.runner import CollectConfig, collect  # noqa: E402


class Timing:
    """Timestamps of finished attempts, from the collection's progress events (``task`` events: ``steps`` grows when
    an attempt comes back from a worker, ``attempts`` when the writer consumed it)."""

    def __init__(self):
        self.events: list[tuple[float, int]] = []  # (time, steps of the attempt that just finished simulating)
        self.written: list[tuple[float, int]] = []  # (time, frames written so far)
        self._last = {"steps": 0, "attempts": 0}

    def __call__(self, e: dict) -> None:
        if e["event"] == "task":
            now = time.monotonic()
            if e["steps"] > self._last["steps"]:
                self.events.append((now, e["steps"] - self._last["steps"]))
            if e["attempts"] > self._last["attempts"]:
                self.written.append((now, e["frames"]))
            self._last = e
        elif e["event"] == "stop":
            self.t_end = time.monotonic()


def raw_rate(task: str, steps: int) -> float:
    from dynagrasp_data.sim.env import make_env

    env = make_env(task)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, size=(steps, 7)) * [0.004, 0.004, 0.004, 0.02, 0.02, 0.02, 0.0]
    env.step(acts[0])
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=0)
    r = steps / (time.perf_counter() - t)
    env.close()
    return r


def expert_rate(task: str, episodes: int) -> float:
    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.collect.rollout import run_episode
    from dynagrasp_data.sim.env import make_env

    env = make_env(task)
    expert = make_expert(env)
    run_episode(env, expert, 10_000)  # warm-up
    n, t = 0, time.perf_counter()
    for seed in range(episodes):
        n += run_episode(env, expert, 10_000 + seed).steps
    r = n / (time.perf_counter() - t)
    env.close()
    return r


def collect_rate(task: str, episodes: int, workers: int, vcodec: str) -> dict[str, float]:
    root = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    try:
        timing = Timing()
        t0 = time.monotonic()
        self0, kids0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        rep = collect(CollectConfig(tasks=[task], episodes=episodes, root=root, workers=workers, vcodec=vcodec), timing)
        wall = time.monotonic() - t0
        self1, kids1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        (t_first, _), later = timing.events[0], timing.events[1:]
        steady = timing.t_end - t_first
        return {
            "steps/s": sum(n for _, n in later) / steady,
            "images/s": 3 * (rep.frames - timing.written[0][1]) / (timing.t_end - timing.written[0][0]),
            "wall steps/s": rep.steps / wall,
            "attempts": rep.tasks[0].attempts,
            "steps": rep.steps,
            # CPU seconds: the workers' per simulated step (start-up included), the writer's per written frame.
            "sim ms/step": 1000 * _cpu(kids0, kids1) / rep.steps,
            "write ms/frame": 1000 * _cpu(self0, self1) / max(1, rep.frames),
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _cpu(a, b) -> float:
    return (b.ru_utime - a.ru_utime) + (b.ru_stime - a.ru_stime)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="obstacle-2")
    p.add_argument("--episodes", type=int, default=12, help="episodes kept per collection run")
    p.add_argument("--raw-steps", type=int, default=600)
    p.add_argument("--vcodec", default="h264")
    a = p.parse_args()
    print(f"task {a.task}, {a.episodes} episodes per run, cores {sorted(os.sched_getaffinity(0))}, vcodec {a.vcodec}")
    print("load average before: {:.2f} {:.2f} {:.2f} (other processes on these cores skew every number)".format(*os.getloadavg()))
    import lerobot.datasets.lerobot_dataset  # noqa: F401  (its ~4 s import is not the writer's cost)

    raw = raw_rate(a.task, a.raw_steps)
    exp = expert_rate(a.task, 4)
    c1 = collect_rate(a.task, a.episodes, 1, a.vcodec)
    c2 = collect_rate(a.task, a.episodes, 2, a.vcodec)
    head = ("steps/s", "images/s", "wall steps/s", "attempts", "sim ms/step", "write ms/frame")
    print(f"{'':14s}" + "".join(f"{h:>15s}" for h in head) + "   (CPU ms)")
    print(f"{'raw env':14s}{raw:15.1f}")
    print(f"{'env+expert':14s}{exp:15.1f}")
    for name, c in (("collect w=1", c1), ("collect w=2", c2)):
        print(f"{name:14s}" + "".join(f"{c[h]:15.1f}" if h != "attempts" else f"{c[h]:15d}" for h in head))
    r1, r2 = c1["steps/s"] / raw, c2["steps/s"] / c1["steps/s"]
    print(f"ratio collect w=1 / raw env: {r1:.2f}  (target >= 0.8: {'MET' if r1 >= 0.8 else 'NOT MET'})")
    print(f"ratio collect w=1 / env+expert: {c1['steps/s'] / exp:.2f}")
    print(f"speed-up collect w=2 / w=1: {r2:.2f}x  (target >= 1.7: {'MET' if r2 >= 1.7 else 'NOT MET'})")
    print(f"ratio collect w=2 / (2 x env+expert): {c2['steps/s'] / (2 * exp):.2f}")
    sim, wr = c2["sim ms/step"] / 1000, c2["write ms/frame"] / 1000
    print(
        f"CPU budget per step: simulate {1000 * sim:.1f} ms + write {1000 * wr:.1f} ms; on 2 otherwise idle cores that "
        f"bounds w=1 at {min(1 / sim, 2 / (sim + wr)):.0f} and w=2 at {2 / (sim + wr):.0f} steps/s"
    )
    print("load average after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
