"""Closed-loop evaluation speed: episodes/s of the reactive base alone and with DynaWM, and DynaWM's share of the loop.

Four loops over the same episodes (tasks x seeds, the reactive ``coarse`` base, M = 5 actions per chunk), run
interleaved episode by episode so that load from other jobs hits all four alike:

  base          the base policy alone; nothing reads pixels, so the env does not render (the eval job's fast path)
  base+views    the same, rendering the three views only for the observations a chunk is planned from (what the
                base arm of a lerobot base policy costs in ``dynagrasp eval``)
  base+frames   rendering the three views every step (what DynaWM's 5-frame history or a rollout video needs;
                the base arm of a lerobot base cost this before the loop rendered only where it plans)
  base+dynawm   with a DynaWM of ``--size`` (random weights, fitted normalisers: the cost, not the skill), which
                reads the last 5 frames of the three views at every replanning point

It prints episodes/s and steps/s per loop, ms per chunk of the base and of DynaWM, DynaWM's share of the loop's
wall time, and the slow-down of the DynaWM loop against the other two. An untrained DynaWM fails every episode,
so its episodes run to ``--max-steps`` while the base loop's may end early on success: compare steps/s (and the
ratios, which are per step), not episodes/s, across loops. Per core (one torch thread, Mesa on one thread)::

    LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python bench/bench_eval.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="base-1,speed-3,obstacle-2")
    ap.add_argument("--episodes", type=int, default=2, help="episodes (seeds) per task")
    ap.add_argument("--max-steps", type=int, default=120, help="step limit per episode (0: the task's own)")
    ap.add_argument("--size", default="small", help="DynaWM size (small, debug)")
    ap.add_argument("--n-action-steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args()

    import torch

    from dynagrasp_data.eval.loop import DynaWMRef, LoopConfig, Regenerator, run_episode
    from dynagrasp_data.features import FPS
    from dynagrasp_data.model import DynaWM, make_config
    from dynagrasp_data.policies.reactive import ReactivePolicy
    from dynagrasp_data.seeds import DEV_SEEDS
    from dynagrasp_data.sim.env import make_env

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = DynaWM(make_config(args.size))
    g = torch.Generator().manual_seed(0)
    chunks = torch.randn(256, 10, 7, generator=g) * 0.01
    model.fit_normalizers(chunks, chunks, torch.randn(256, 9, generator=g) * 0.3)
    tmp = tempfile.mkdtemp(prefix="bench_eval_")
    regen = Regenerator(DynaWMRef.resolve(model.save_pretrained(f"{tmp}/dynawm")))
    params = sum(p.numel() for p in regen.model.parameters())

    loop = LoopConfig(n_action_steps=args.n_action_steps)
    tasks = args.tasks.split(",")
    envs = {t: make_env(t, render_images=False, max_steps=args.max_steps or None) for t in tasks}
    base = ReactivePolicy(0.01)
    arms = {"base": (False, None, None), "base+views": (True, None, None),
            "base+frames": (True, None, lambda obs, info: None), "base+dynawm": (True, regen, None)}
    eps: dict[str, list] = {a: [] for a in arms}  # per episode: (wall s, steps, chunks, base s, DynaWM s, success)
    for t in tasks:  # warm-up: renderer contexts, torch kernels
        envs[t].render_images = True
        run_episode(envs[t], base, DEV_SEEDS.start, LoopConfig(), regen)
    t_all = time.perf_counter()
    for t in tasks:
        for i in range(args.episodes):
            seed = DEV_SEEDS.start + 1 + i
            for arm, (render, rg, on_frame) in arms.items():
                envs[t].render_images = render
                t0 = time.perf_counter()
                r = run_episode(envs[t], base, seed, loop, rg, on_frame=on_frame)
                eps[arm].append((time.perf_counter() - t0, r.steps, r.chunks, r.base_ms * r.chunks / 1e3,
                                 (r.dynawm_ms or 0.0) * r.chunks / 1e3, r.success))
    total = time.perf_counter() - t_all
    for e in envs.values():
        e.close()

    def med(xs):
        return statistics.median(xs)

    print(f"reactive coarse base, M={args.n_action_steps}, tasks {','.join(tasks)} x {args.episodes} episodes, step "
          f"limit {args.max_steps or 'own'}; DynaWM {args.size} ({params / 1e6:.2f} M parameters), torch threads "
          f"{args.threads}; {total:.1f} s in all")
    print(f"{'loop':<12} {'episodes/s':>10} {'steps/s':>8} {'ms/step':>8} {'base ms/chunk':>14} {'DynaWM ms/chunk':>16} "
          f"{'DynaWM share':>13} {'success':>8}")
    per_step = {}
    for arm, rows in eps.items():
        wall, steps, chunks = (sum(r[k] for r in rows) for k in range(3))
        per_step[arm] = [r[0] / r[1] for r in rows]
        dyn = f"{med([1e3 * r[4] / r[2] for r in rows]):.1f}" if rows[0][4] else "-"
        share = f"{100 * med([r[4] / r[0] for r in rows]):.0f} %" if rows[0][4] else "-"
        print(f"{arm:<12} {len(rows) / wall:>10.2f} {steps / wall:>8.1f} {1e3 * med(per_step[arm]):>8.2f} "
              f"{med([1e3 * r[3] / r[2] for r in rows]):>14.2f} {dyn:>16} {share:>13} "
              f"{sum(r[5] for r in rows):>4}/{len(rows)}")

    def ratio(a, b):  # median over episodes of the per-step time ratio (episodes paired by task and seed)
        return med([x / y for x, y in zip(per_step[a], per_step[b], strict=True)])

    print(f"per step (median over paired episodes): base+dynawm / base = {ratio('base+dynawm', 'base'):.1f}x, "
          f"base+dynawm / base+frames = {ratio('base+dynawm', 'base+frames'):.2f}x, "
          f"rendering every step: base+frames / base = {ratio('base+frames', 'base'):.1f}x, "
          f"only where it plans: base+views / base = {ratio('base+views', 'base'):.1f}x "
          f"(base+frames / base+views = {ratio('base+frames', 'base+views'):.2f}x)")
    chunk_ms = med([1e3 * r[4] / r[2] for r in eps["base+dynawm"]])
    budget = args.n_action_steps * 1000 / FPS
    print(f"DynaWM {chunk_ms:.0f} ms per chunk against the {budget:.0f} ms its {args.n_action_steps} executed actions "
          f"last at {FPS} Hz: ratio {chunk_ms / budget:.2f} (< 1 keeps up in real time on one core)")


if __name__ == "__main__":
    main()
