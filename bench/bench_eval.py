"""Where a closed-loop evaluation's time goes, and what stepping episodes in lockstep buys.

For two base policies, each with DynaWM regenerating its chunks (the DynaWM arm of ``dynagrasp eval``):

  reactive   the privileged reactive base (no network: its chunk costs nothing) + DynaWM
  perceived  the learned vision-only base at its recipe's size (perception net 32 keypoints x 32 channels at 96 px,
             Diffusion state policy (64, 128, 256) with 20 DDIM steps, held basket; random weights: the cost, not the
             skill) + DynaWM

it runs the same episodes (tasks x seeds) serially (E = 1, the loop of ``--envs-per-worker 1``) and with E = 4, 8, 16
episodes in lockstep in one process (``--envs-per-worker E``: the base and DynaWM called once per control step for all
episodes that replan), interleaved round by round so that load from other jobs hits every loop alike. DynaWM is of
``--size`` with random weights and fitted normalisers. It prints, per loop:

* episodes per core-second (one process, one torch thread, Mesa on one thread: run it pinned to one core),
* the per-step split of the time: rendering the three views, physics + IK (the rest of ``env.step``), the base
  policy and DynaWM (per step, over all steps of all episodes),
* the share of episodes whose outcome and step count equal the serial loop's (a batched forward pass may sum in
  another order than a batch of one),

and the speed-up of the best E over the serial loop. Per core::

    LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python bench/bench_eval.py
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


class Timers:
    """Seconds in ``env.step`` and in ``render_camera`` (rendering happens inside the step)."""

    def __init__(self):
        from dynagrasp_data.sim.env import DynaGraspEnv

        self.step = self.render = 0.0
        step, render = DynaGraspEnv.step, DynaGraspEnv.render_camera
        timers = self

        def timed_step(env, action):
            t0 = time.perf_counter()
            try:
                return step(env, action)
            finally:
                timers.step += time.perf_counter() - t0

        def timed_render(env, cam):
            t0 = time.perf_counter()
            try:
                return render(env, cam)
            finally:
                timers.render += time.perf_counter() - t0

        DynaGraspEnv.step, DynaGraspEnv.render_camera = timed_step, timed_render

    def read(self) -> tuple[float, float]:
        return self.step, self.render


def run_loop(envs, base, regen, episodes, slots, loop, timers) -> dict:
    """``episodes`` ((task, seed) pairs) in lockstep ``slots`` at a time; wall seconds, per-step split, outcomes."""
    from dynagrasp_data.eval.loop import Episode, run_lockstep
    from dynagrasp_data.policies import fork_policy

    todo = list(episodes)
    free = {t: list(es) for t, es in envs.items()}
    results: dict[tuple[str, int], tuple[bool, int]] = {}
    acc = {"steps": 0, "base": 0.0, "dynawm": 0.0}

    def next_episode(idle):
        if not todo:
            return None
        task, seed = todo.pop(0)
        env = free[task].pop()
        env.render_images = True
        return Episode(env, fork_policy(base), seed, loop, regen)

    def done(ep, r):
        free[r.task].append(ep.env)
        results[(r.task, r.seed)] = (r.success, r.steps)
        acc["steps"] += r.steps
        acc["base"] += sum(ep.base_s)
        acc["dynawm"] += sum(ep.dynawm_s)

    step0, render0 = timers.read()
    t0 = time.perf_counter()
    run_lockstep(next_episode, slots, done)
    wall = time.perf_counter() - t0
    step1, render1 = timers.read()
    render = render1 - render0
    return {"wall": wall, "episodes": len(results), "steps": acc["steps"], "render": render,
            "physics": (step1 - step0) - render, "base": acc["base"], "dynawm": acc["dynawm"], "results": results}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bases", default="reactive,perceived")
    ap.add_argument("--tasks", default="base-1,speed-3")
    ap.add_argument("--episodes", type=int, default=8, help="episodes (seeds) per task")
    ap.add_argument("--max-steps", type=int, default=90, help="step limit per episode (0: the task's own)")
    ap.add_argument("--envs", default="1,4,8,16", help="episodes in lockstep per loop (1: the serial loop)")
    ap.add_argument("--rounds", type=int, default=1, help="interleaved rounds (medians over rounds)")
    ap.add_argument("--size", default="cpu", help="DynaWM size")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--device", default="cpu", help="torch device of the base policies and DynaWM (cpu, cuda)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()

    import torch

    from dynagrasp_data.eval.loop import DynaWMRef, LoopConfig, Regenerator
    from dynagrasp_data.model import DynaWM, make_config
    from dynagrasp_data.policies import resolve_policy
    from dynagrasp_data.seeds import DEV_SEEDS
    from dynagrasp_data.sim.env import make_env
    from dynagrasp_data.testing.checkpoints import init_perceived_checkpoint

    torch.set_num_threads(args.threads)
    timers = Timers()
    tmp = Path(tempfile.mkdtemp(prefix="bench_eval_"))
    torch.manual_seed(0)
    model = DynaWM(make_config(args.size))
    g = torch.Generator().manual_seed(0)
    chunks = torch.randn(256, 10, 7, generator=g) * 0.01
    model.fit_normalizers(chunks, chunks, torch.randn(256, 9, generator=g) * 0.3)
    regen = Regenerator(DynaWMRef.resolve(model.save_pretrained(tmp / "dynawm")), args.device)
    sizes = [int(e) for e in args.envs.split(",")]
    tasks = args.tasks.split(",")
    episodes = [(t, DEV_SEEDS.start + i) for t in tasks for i in range(args.episodes)]
    envs = {t: [make_env(t, render_images=True, max_steps=args.max_steps or None) for _ in range(max(sizes))]
            for t in tasks}
    loop = LoopConfig()
    bases = {}
    for name in args.bases.split(","):
        path = init_perceived_checkpoint(tmp / "perceived") if name == "perceived" else None
        bases[name] = resolve_policy(name, "coarse", policy_path=path).build(args.device)
    for base in bases.values():  # warm-up: renderer contexts, torch kernels
        run_loop(envs, base, regen, episodes[:2], 2, loop, timers)

    runs: dict[tuple[str, int], list[dict]] = {}
    t_all = time.perf_counter()
    for _ in range(args.rounds):
        for name, base in bases.items():
            for e in sizes:
                runs.setdefault((name, e), []).append(run_loop(envs, base, regen, episodes, e, loop, timers))
    total = time.perf_counter() - t_all
    for es in envs.values():
        for env in es:
            env.close()

    print(f"{len(episodes)} episodes per loop ({','.join(tasks)} x {args.episodes}, step limit "
          f"{args.max_steps or 'own'}), {args.rounds} round(s), DynaWM {args.size}, device {args.device}, torch threads "
          f"{args.threads}; "
          f"{total:.0f} s in all")
    print(f"{'base + DynaWM':<14} {'E':>3} {'episodes/core-s':>16} {'x serial':>9} {'ms/step':>8} {'render':>7} "
          f"{'physics+IK':>11} {'base':>7} {'DynaWM':>7} {'same as serial':>15}")
    out = []
    for name in bases:
        serial = statistics.median(r["episodes"] / r["wall"] for r in runs[(name, 1)]) if 1 in sizes else None
        ref = runs[(name, 1)][0]["results"] if 1 in sizes else None
        best = (0.0, None)
        for e in sizes:
            rs = runs[(name, e)]
            rate = statistics.median(r["episodes"] / r["wall"] for r in rs)
            r = rs[0]
            per = {k: 1e3 * statistics.median(x[k] / x["steps"] for x in rs)
                   for k in ("render", "physics", "base", "dynawm")}
            same = sum(r["results"][k] == ref[k] for k in ref) if ref else None
            speedup = rate / serial if serial else None
            if speedup and speedup > best[0]:
                best = (speedup, e)
            print(f"{name:<14} {e:>3} {rate:>16.3f} {speedup or 0:>8.2f}x "
                  f"{1e3 * statistics.median(x['wall'] / x['steps'] for x in rs):>8.2f} {per['render']:>7.2f} "
                  f"{per['physics']:>11.2f} {per['base']:>7.2f} {per['dynawm']:>7.2f} "
                  f"{same if same is not None else '-':>8}/{len(r['results'])}")
            out.append({"base": name, "E": e, "episodes_per_core_s": rate, "speedup": speedup, "ms_per_step": per,
                        "same_as_serial": same, "episodes": len(r["results"])})
        if best[1] is not None:
            print(f"{name} + DynaWM: best E = {best[1]}, {best[0]:.2f}x the serial loop's episodes per core-second "
                  f"(ms per step: render / physics+IK / base / DynaWM as above)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
