"""Control-step throughput of a DynaGrasp-32 task, per core, measured side by side in one run.

Prints steps/s (median of --repeats blocks) for:
  full        env.step: IK (mink) + 17 physics steps + 3 renders at 256x256  (the number that matters)
  phys+render the same physics and renders with the joint targets held, no IK
  physics     physics alone;  render  three renders alone;  ik  one controller step alone
and the ratios full / (phys+render) and quality / fast. Run it pinned to one core for a per-core figure:

    taskset -c 0 .venv/bin/python bench/bench_env.py            # LP_NUM_THREADS=1 is set below
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software rasterizer: one thread = one core

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dynagrasp_data.features import CAMERAS  # noqa: E402
from dynagrasp_data.sim.env import SUBSTEPS, make_env  # noqa: E402


def rate(fn, n: int, repeats: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        out.append(n / (time.perf_counter() - t))
    return statistics.median(out)


def measure(task: str, quality: bool, n: int, repeats: int) -> dict[str, float]:
    env = make_env(task, quality=quality)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(4096, 7)) * [0.004, 0.004, 0.004, 0.02, 0.02, 0.02, 0.0]
    k = iter(range(10**9))

    def full():
        _, _, term, trunc, _ = env.step(actions[next(k) % len(actions)])
        if term or trunc:
            env.reset(seed=0)

    def physics():
        mujoco.mj_step(env.model, env.data, nstep=SUBSTEPS)

    def render():
        for cam in CAMERAS:
            env.render_camera(cam)

    def phys_render():
        physics()
        render()

    def ik():
        env.controller.step(actions[next(k) % len(actions)], env.data.site_xpos[env.ids.ee_site].copy())

    res = {"full": rate(full, n, repeats)}
    env.reset(seed=0)
    res["phys+render"] = rate(phys_render, n, repeats)
    env.reset(seed=0)
    res["physics"] = rate(physics, n, repeats)
    res["render"] = rate(render, n, repeats)
    res["ik"] = rate(ik, n, repeats)
    env.close()
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="obstacle-2")
    p.add_argument("--steps", type=int, default=150, help="control steps per timed block")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-quality", action="store_true", help="skip the full-mesh/shadow comparison")
    a = p.parse_args()
    print(
        f"task {a.task}, {a.repeats} blocks of {a.steps} steps, LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}, "
        f"affinity={sorted(os.sched_getaffinity(0))}"
    )
    fast = measure(a.task, False, a.steps, a.repeats)
    rows = [("fast (default)", fast)]
    if not a.no_quality:
        rows.append(("quality", measure(a.task, True, max(20, a.steps // 5), a.repeats)))
    print(f"{'mode':16s}" + "".join(f"{k:>13s}" for k in fast) + "   (control steps/s; render = 3 views)")
    for name, r in rows:
        print(f"{name:16s}" + "".join(f"{v:13.1f}" for v in r.values()))
    print(f"ratio full / (physics+render), fast: {fast['full'] / fast['phys+render']:.3f}")
    if len(rows) > 1:
        q = rows[1][1]
        print(f"ratio fast / quality, full step: {fast['full'] / q['full']:.2f}x")
    print(f"target: >= 50 control steps/s per core -> {'MET' if fast['full'] >= 50 else 'NOT MET'} ({fast['full']:.0f})")


if __name__ == "__main__":
    main()
