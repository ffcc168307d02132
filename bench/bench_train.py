"""``dynagrasp train``'s input pipeline, measured side by side in one run; prints two ratios.

1. throughput: training samples/s of one DynaWM (``--size``, variant ``full``) fed by the real loader (the LeRobot
   datasets + the chunk store, ``--workers`` spawned DataLoader workers with prefetch) against the same model fed
   synthetic batches already in memory (same shapes and dtypes), the same training step (``TrainJob.update``).
   The two arms alternate ``--rounds`` times; each timed block is ``--steps`` steps after one warm-up step (a fresh
   loader per real block, so no batches are banked while the synthetic arm runs), and the ratio is of the medians.
   Target real / synthetic >= 0.9: the loader is never the bottleneck. The machines are shared, so wall-clock rates
   swing with other people's jobs; printed beside them: samples per CPU-second of the process and its workers (the
   ratio a quiet machine would show when the cores are the limit), the real arm's time spent waiting for batches,
   and the loader alone (no model).
2. memory: peak RSS of a short ``dynagrasp train`` run (the process plus its loader workers, summed, sampled every
   20 ms) on a dataset and on the same tasks with twice the episodes. Target doubled / single < 1.2: nothing loads
   the dataset into memory.

Data: base-2 and speed-1, ``--episodes`` per task (single) and twice that (doubled), collected with the scripted
expert and cached with the privileged ``reactive`` base policy under ``--work`` on first use (a few minutes; later
runs reuse it).

    .venv/bin/python bench/bench_train.py            # size small, batch 8, 2 workers
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = ["base-2", "speed-1"]
REPO = Path(__file__).resolve().parents[1]


def build(work: Path, episodes: int) -> tuple[Path, Path]:
    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.collect.runner import CollectConfig, collect

    root, store = work / f"data-{episodes}", work / f"cache-{episodes}" / "reactive-coarse.zarr"
    collect(CollectConfig(tasks=TASKS, episodes=episodes, root=root, workers=2))
    run_cache(CacheConfig(vla="reactive", ckpt="coarse", root=root, tasks=TASKS, out=store, rows_per_shard=256))
    return root, store


def frames(root: Path) -> int:
    from dynagrasp_data.datasets import dataset_refs

    return sum(r.frames for r in dataset_refs(root, TASKS))


# ---------------------------------------------------------------------------------------------- throughput
def cpu_seconds() -> float:
    """User + system CPU time of this process and its live children (the DataLoader workers)."""
    import psutil

    me = psutil.Process()
    total = sum(me.cpu_times()[:2])
    for child in me.children(recursive=True):
        try:
            total += sum(child.cpu_times()[:2])
        except psutil.Error:
            pass
    return total


def throughput(root: Path, store: Path, args) -> tuple[list[float], list[float], float]:
    import torch

    from dynagrasp_data.features import ACTION, OBS_STATE
    from dynagrasp_data.model.data import ACTION_IS_PAD, BASE_CHUNK, VIDEO
    from dynagrasp_data.model.train import TrainConfig, TrainJob

    total = 2 * args.rounds * (args.steps + 1)
    with tempfile.TemporaryDirectory() as tmp:
        job = TrainJob(TrainConfig(vla="reactive", root=root, cache=store, size=args.size, variant="full",
                                   steps=10 * total, batch_size=args.batch_size, num_workers=args.workers,
                                   out=Path(tmp) / "run"))
        b, cfg = args.batch_size, job.model.config
        g = torch.Generator().manual_seed(0)
        synthetic = [{BASE_CHUNK: torch.randn(b, cfg.horizon, cfg.action_dim, generator=g) * 0.01,
                      ACTION: torch.randn(b, cfg.horizon, cfg.action_dim, generator=g) * 0.01,
                      ACTION_IS_PAD: torch.zeros(b, cfg.horizon, dtype=torch.bool),
                      OBS_STATE: torch.randn(b, cfg.state_dim, generator=g),
                      VIDEO: torch.randint(0, 256, (b, 3, 5, 3, 256, 256), dtype=torch.uint8, generator=g)}
                     for _ in range(2)]

        def block(next_batch) -> tuple[float, float, float]:
            """(samples/s, samples per CPU-second of this process and its loader workers, fraction of the time spent
            waiting for batches) over ``args.steps`` steps after a warm-up step."""
            job.update(next_batch())  # warm-up step (for the real arm: waits for the workers to start)
            c, t, wait = cpu_seconds(), time.perf_counter(), 0.0
            for _ in range(args.steps):
                w = time.perf_counter()
                batch = next_batch()
                wait += time.perf_counter() - w
                job.update(batch)
            wall, cpu = time.perf_counter() - t, cpu_seconds() - c
            return args.steps * b / wall, args.steps * b / cpu, wait / wall

        real, synth = [], []
        for r in range(args.rounds):  # alternate, so both arms see similar machine load
            synth.append(block(lambda: synthetic[job.step % 2]))
            loader = iter(job.loader(job.step, job.step + args.steps + 1))  # a fresh loader: no banked batches
            real.append(block(loader.__next__))
            del loader
            print(f"  round {r + 1}: synthetic {synth[-1][0]:.2f} samples/s ({synth[-1][1]:.2f} per CPU-s), "
                  f"real {real[-1][0]:.2f} samples/s ({real[-1][1]:.2f} per CPU-s, {100 * real[-1][2]:.1f} % of the "
                  "time waiting for data)", flush=True)
        batches = iter(job.loader(0, 2 * args.workers + 4 * args.steps))
        for _ in range(2 * args.workers):  # every worker started and delivered
            next(batches)
        t = time.perf_counter()
        n = sum(len(x[ACTION]) for x in batches)
        alone = n / (time.perf_counter() - t)
        del batches
    med = [[statistics.median(x[k] for x in arm) for k in range(3)] for arm in (real, synth)]
    return med[0], med[1], alone


# ---------------------------------------------------------------------------------------------- memory
def peak_rss(cmd: list[str]) -> tuple[float, float]:
    """(peak summed RSS of the process tree in bytes, seconds) of ``cmd``."""
    import psutil

    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak, stop = 0, threading.Event()

    def sample() -> None:
        nonlocal peak
        root = psutil.Process(proc.pid)
        while not stop.is_set():
            try:
                tree = [root, *root.children(recursive=True)]
                peak = max(peak, sum(p.memory_info().rss for p in tree if p.is_running()))
            except psutil.Error:
                pass
            time.sleep(0.02)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    _, err = proc.communicate()
    stop.set()
    th.join()
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{err[-3000:]}")
    return peak, time.perf_counter() - t


def memory(root: Path, store: Path, args) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "cli.main", "train", "--vla", "reactive", "--root", str(root), "--cache", str(store),
               "--size", args.mem_size, "--steps", str(args.mem_steps), "--batch-size", str(args.batch_size),
               "--num-workers", str(args.workers), "--val-every", str(args.mem_steps), "--val-samples", "64",
               "--log-every", "5", "--out", str(Path(tmp) / "run")]
        return peak_rss(cmd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dynagrasp-bench-train")
    ap.add_argument("--episodes", type=int, default=4, help="per task in the single dataset (doubled: twice)")
    ap.add_argument("--size", default="small", help="DynaWM size of the throughput arms")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4, help="timed steps per block")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--mem-size", default="debug", help="DynaWM size of the memory runs")
    ap.add_argument("--mem-steps", type=int, default=30)
    ap.add_argument("--skip", choices=["throughput", "memory"], action="append", default=[])
    args = ap.parse_args()

    single = build(args.work, args.episodes)
    double = build(args.work, 2 * args.episodes)
    n1, n2 = frames(single[0]), frames(double[0])
    print(f"data: {TASKS}, single {n1} frames ({args.episodes} episodes per task), doubled {n2} frames; "
          f"{os.cpu_count()} CPUs", flush=True)
    if "throughput" not in args.skip:
        print(f"throughput: size {args.size}, batch {args.batch_size}, {args.workers} workers", flush=True)
        real, synth, alone = throughput(*single, args)
        print(f"throughput (medians): real loader {real[0]:.2f} samples/s vs synthetic in-memory {synth[0]:.2f} "
              f"samples/s: ratio {real[0] / synth[0]:.3f} (target >= 0.9); per CPU-second (process + workers, "
              f"insensitive to other load on the machine) {real[1]:.2f} vs {synth[1]:.2f}: ratio "
              f"{real[1] / synth[1]:.3f}; waiting for data {100 * real[2]:.1f} % of the real arm's time; the loader "
              f"alone, no model: {alone:.1f} samples/s", flush=True)
    if "memory" not in args.skip:
        (m1, t1), (m2, t2) = memory(*single, args), memory(*double, args)
        print(f"memory: size {args.mem_size}, {args.mem_steps} steps, batch {args.batch_size}, {args.workers} workers: "
              f"peak RSS single {m1 / 2**30:.2f} GiB ({t1:.0f} s), doubled {m2 / 2**30:.2f} GiB ({t2:.0f} s): "
              f"ratio {m2 / m1:.3f} (target < 1.2)", flush=True)


if __name__ == "__main__":
    main()
