"""DynaWM training steps per second against torch's thread count, alone and beside other CPU-bound processes.

Measured side by side in one run: the ``cpu`` DynaWM (variant ``residual``, 128 px, batch 32, synthetic batches of
the real shapes, the real training step ``DynaWM.loss`` + AdamW) timed for ``--steps`` steps with torch on 1 thread
and on all cores, first alone, then beside ``--hogs`` busy processes (each one python loop on one core, the way
an evaluation worker or a second training sits beside a run on a shared machine). The settings alternate
``--rounds`` times; medians. Printed: samples/s of each setting and the ratios

    beside / alone, per thread count        (how much a neighbour costs)
    1 thread / all cores, beside the hogs   (> 1: the full pool loses to one thread when the cores are shared)
    passive / default, all cores            (> 1: OMP_WAIT_POLICY=PASSIVE, idle threads sleeping instead of
                                             spinning, wins; alone and beside the hogs)

Why: torch's OpenMP pool spin-waits at the end of each parallel region for threads the OS has descheduled; on
an oversubscribed machine most of a step goes to that wait. ``train --torch-threads 1`` and ``finetune-base
--torch-threads 1`` are the remedy for runs that share the cores; ``OMP_WAIT_POLICY=PASSIVE`` (set before torch is
imported: the pool then sleeps instead of spinning) is the other, for a run that needs its thread count (a
checkpoint to reproduce bit for bit: a reduction over another count of threads may round differently).

    .venv/bin/python bench/bench_threads.py            # 20 steps, 3 rounds, 1 hog
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time


def _hog(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _steps_per_s(threads: int, steps: int, batch: int, queue, wait_policy: str | None = None) -> None:
    """In a fresh process (a thread pool cannot shrink and grow reliably in one): samples/s of ``steps`` steps,
    OpenMP's wait policy ``wait_policy`` (None: its default)."""
    os.environ.pop("OMP_WAIT_POLICY", None)
    if wait_policy:
        os.environ["OMP_WAIT_POLICY"] = wait_policy  # read once, as torch loads its OpenMP runtime
    import torch

    from dynagrasp_data.model import DynaWM, make_config

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = DynaWM(make_config("cpu", "residual", frame_stride=3))
    g = torch.Generator().manual_seed(0)
    base = torch.randn(batch, 10, 7, generator=g) * 0.01
    action = base + torch.randn(batch, 10, 7, generator=g) * 0.005
    state = torch.randn(batch, 9, generator=g)
    video = torch.randint(0, 256, (batch, 3, 5, 3, 128, 128), dtype=torch.uint8, generator=g)
    model.fit_normalizers(base, action, state)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step() -> None:
        loss = model.loss(base, video, state, action, generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    queue.put(steps * batch / (time.perf_counter() - t0))


def measure(threads: int, hogs: int, steps: int, batch: int, wait_policy: str | None = None) -> float:
    ctx = mp.get_context("spawn")
    stop, queue = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_hog, args=(stop,), daemon=True) for _ in range(hogs)]
    for p in procs:
        p.start()
    try:
        worker = ctx.Process(target=_steps_per_s, args=(threads, steps, batch, queue, wait_policy))
        worker.start()
        rate = queue.get(timeout=3600)  # raises queue.Empty instead of hanging if the worker died
        worker.join()
    finally:
        stop.set()
        for p in procs:
            p.join()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--hogs", type=int, default=1)
    args = ap.parse_args()
    cores = len(os.sched_getaffinity(0))
    # (threads, hogs, wait policy): the passive pool only where it can differ, with more than one thread
    settings = [(t, h, None) for h in sorted({0, args.hogs}) for t in sorted({1, cores})]
    settings += [(cores, h, "PASSIVE") for h in sorted({0, args.hogs}) if cores > 1]
    rates: dict[tuple, list[float]] = {s: [] for s in settings}
    for r in range(args.rounds):
        for t, h, w in settings:
            rates[(t, h, w)].append(measure(t, h, args.steps, args.batch, w))
            print(f"round {r + 1}: {t} thread(s), {h} hog(s), wait policy {w or 'default'}: "
                  f"{rates[(t, h, w)][-1]:.1f} samples/s", flush=True)
    med = {s: statistics.median(v) for s, v in rates.items()}
    print(f"\n{cores} cores; medians of {args.rounds} rounds, {args.steps} steps x {args.batch} samples")
    for t, h, w in settings:
        print(f"  torch threads {t}, {h} busy neighbour(s), wait policy {w or 'default'}: {med[(t, h, w)]:.1f} samples/s")
    for t in sorted({1, cores}):
        print(f"  beside / alone, {t} thread(s): {med[(t, args.hogs, None)] / med[(t, 0, None)]:.2f}")
    if cores > 1:
        print(f"  1 thread / {cores} threads beside {args.hogs} neighbour(s): "
              f"{med[(1, args.hogs, None)] / med[(cores, args.hogs, None)]:.2f}  (> 1: use --torch-threads 1 on a "
              "shared machine)")
        for h in sorted({0, args.hogs}):
            print(f"  passive / default wait policy, {cores} threads, {h} neighbour(s): "
                  f"{med[(cores, h, 'PASSIVE')] / med[(cores, h, None)]:.2f}")


if __name__ == "__main__":
    main()
