"""The fast CPU training path (frame cache + size ``cpu``) against today's (videos + size ``small``), side by side.

Prints four ratios, each the median over ``--rounds`` alternating rounds of the ratio within a round:

1. loader: training samples/s of the frame-cache loader alone (no model) vs the video loader alone, the same sample
   table, the same DataLoader settings (``--workers`` spawned workers). Target >= 10.
2. training: samples/s of size ``cpu`` vs size ``small``, both fed synthetic in-memory batches of what their loaders
   deliver (``small``: 256 px clips from the videos; ``cpu``: clips at its 128 px from the frame cache), the same
   training step (``TrainJob.update``), variant ``residual``. Target >= 10.
3. real / synthetic for ``cpu``: the frame-cache loader feeding the model vs synthetic batches. Target >= 0.9.
   Measured with ``--workers`` loader workers and with ``--recipe-workers`` (0: what the CPU recipe trains with,
   ``--num-workers 0``: the frame cache is read in the training process, one ``preadv`` per frame, ~1 % of a step;
   on 2 cores any loader process competes with the training step for the cores).
4. memory: peak RSS of a short ``dynagrasp train --size cpu`` run reading the frame cache, on a dataset and on one
   with twice the episodes. Target < 1.2 (the frame cache is read, not loaded).

Then the chunk latency of size ``cpu`` (batch 1, one thread, from 256 px frames as the closed loop feeds it, 10
Euler steps; target <= 40 ms) next to ``small``'s, and the frame cache's size on disk per frame.

    .venv/bin/python bench/bench_fastpath.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("MUJOCO_GL", "egl")

from bench_train import TASKS, build, frames, peak_rss  # noqa: E402


def frame_cache(root: Path, size: int) -> Path:
    """The frame cache of ``root``, kept away from the chunk store (``train`` would find it there and the video arm
    would read it too); the cache arm names it explicitly."""
    from dynagrasp_data.stores.frames import FramesConfig, run_cache_frames

    return run_cache_frames(FramesConfig(size=size, root=root, tasks=TASKS, out=root.parent / f"{root.name}-frames")).store


def synthetic(b: int, px: int, seed: int = 0) -> list[dict]:
    import torch

    from dynagrasp_data.features import ACTION, OBS_STATE
    from dynagrasp_data.model.data import ACTION_IS_PAD, BASE_CHUNK, VIDEO

    g = torch.Generator().manual_seed(seed)
    return [{BASE_CHUNK: torch.randn(b, 10, 7, generator=g) * 0.01, ACTION: torch.randn(b, 10, 7, generator=g) * 0.01,
             ACTION_IS_PAD: torch.zeros(b, 10, dtype=torch.bool), OBS_STATE: torch.randn(b, 9, generator=g),
             VIDEO: torch.randint(0, 256, (b, 3, 5, 3, px, px), dtype=torch.uint8, generator=g)} for _ in range(2)]


def job_for(root: Path, store: Path, size: str, args, tmp: Path, frames_path: Path | None, workers: int | None = None):
    """A training job reading ``frames_path``, or decoding the videos when it is None."""
    from dynagrasp_data.model.train import TrainConfig, TrainJob

    total = 20 * args.rounds * (args.steps + 1)
    return TrainJob(TrainConfig(vla="reactive", root=root, cache=store, size=size, variant="residual",
                                steps=10 * total, batch_size=args.batch_size,
                                num_workers=args.workers if workers is None else workers,
                                frames=frames_path, frame_cache=frames_path is not None,
                                out=tmp / f"run-{size}-{frames_path is not None}-{workers}"))


def timed(job, next_batch, steps: int, b: int, warm: int = 1) -> float:
    for _ in range(warm):  # untimed: a loader's workers deliver their first batches after their start
        job.update(next_batch())
    t = time.perf_counter()
    for _ in range(steps):
        job.update(next_batch())
    return steps * b / (time.perf_counter() - t)


def loader_alone(job, seconds: float, workers: int) -> float:
    """Samples/s of ``job``'s DataLoader alone over at least ``seconds`` (and 4 batches), after every worker has
    delivered 4 batches (a worker's first batches pay its start: imports, opening the datasets)."""
    batches = iter(job.loader(0, 100_000))
    for _ in range(4 * workers):
        next(batches)
    n, k, t = 0, 0, time.perf_counter()
    while k < 4 or time.perf_counter() - t < seconds:
        n, k = n + len(next(batches)["row"]), k + 1
    rate = n / (time.perf_counter() - t)
    del batches
    return rate


def chunk_ms(size: str, repeats: int = 9) -> float:
    import torch

    from dynagrasp_data.model import DynaWM, make_config

    torch.manual_seed(0)
    model = DynaWM(make_config(size)).eval()
    model.fit_normalizers(torch.randn(64, 10, 7), torch.randn(64, 7), torch.randn(64, 9))
    ins = (torch.randn(1, 10, 7), torch.randint(0, 256, (1, 3, 5, 3, 256, 256), dtype=torch.uint8), torch.randn(1, 9))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = []
    with torch.inference_mode():
        model.generate(*ins)
        for _ in range(repeats):
            t = time.perf_counter()
            model.generate(*ins)
            out.append(1e3 * (time.perf_counter() - t))
    torch.set_num_threads(threads)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dynagrasp-bench-train")
    ap.add_argument("--episodes", type=int, default=4, help="per task in the single dataset (doubled: twice)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--recipe-workers", type=int, default=0, help="loader workers of the recipe's real-batch arm")
    ap.add_argument("--steps", type=int, default=4, help="timed steps per block")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--loader-seconds", type=float, default=4.0, help="per loader block")
    ap.add_argument("--mem-steps", type=int, default=40)
    args = ap.parse_args()

    from dynagrasp_data.model import make_config

    px = make_config("cpu").video.crop_size
    single, double = build(args.work, args.episodes), build(args.work, 2 * args.episodes)
    f1, f2 = frame_cache(single[0], px), frame_cache(double[0], px)
    n1 = frames(single[0])
    disk = sum(p.stat().st_size for p in f1.rglob("*") if p.is_file())
    print(f"data: {TASKS}, {n1} frames ({args.episodes} episodes per task); frame cache {px} px: {disk / 1e6:.1f} MB, "
          f"{disk / n1 / 1e3:.1f} KB per frame (3 views); {os.cpu_count()} CPUs, batch {args.batch_size}, "
          f"{args.workers} workers", flush=True)
    b = args.batch_size
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        small = job_for(*single, "small", args, tmp, None)
        cpu_video = job_for(*single, "cpu", args, tmp, None)
        cpu = job_for(*single, "cpu", args, tmp, f1)
        cpu_recipe = job_for(*single, "cpu", args, tmp, f1, workers=args.recipe_workers)
        assert cpu_video.frames is None and cpu.frames == f1, "the video arm must decode the videos"
        s_small, s_cpu = synthetic(b, 256), synthetic(b, px)
        rows = {k: [] for k in ("video loader", "frame-cache loader", "small synthetic", "cpu synthetic", "cpu real",
                                "cpu real recipe")}
        for r in range(args.rounds):
            rows["video loader"].append(loader_alone(cpu_video, args.loader_seconds, args.workers))
            rows["frame-cache loader"].append(loader_alone(cpu, args.loader_seconds, args.workers))
            rows["small synthetic"].append(timed(small, lambda: s_small[small.step % 2], args.steps, b))
            rows["cpu synthetic"].append(timed(cpu, lambda: s_cpu[cpu.step % 2], args.steps * 8, b))
            warm = 2 * args.workers
            it = iter(cpu.loader(cpu.step, cpu.step + 8 * args.steps + warm))
            rows["cpu real"].append(timed(cpu, it.__next__, args.steps * 8, b, warm=warm))
            del it
            warm = max(2, 2 * args.recipe_workers)
            it = iter(cpu_recipe.loader(cpu_recipe.step, cpu_recipe.step + 8 * args.steps + warm))
            rows["cpu real recipe"].append(timed(cpu_recipe, it.__next__, args.steps * 8, b, warm=warm))
            del it
            print(f"  round {r + 1}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in rows.items()) + " samples/s",
                  flush=True)
        med = {k: statistics.median(v) for k, v in rows.items()}

        def ratio(a: str, b: str) -> float:  # median over rounds of the round's ratio (a round shares its noise)
            return statistics.median(x / y for x, y in zip(rows[a], rows[b], strict=True))

        print(f"loader alone: frame cache {med['frame-cache loader']:.1f} vs video {med['video loader']:.1f} samples/s: "
              f"ratio {ratio('frame-cache loader', 'video loader'):.1f} (target >= 10)")
        print(f"training, synthetic batches: cpu {med['cpu synthetic']:.1f} vs small {med['small synthetic']:.2f} "
              f"samples/s: ratio {ratio('cpu synthetic', 'small synthetic'):.1f} (target >= 10)")
        print(f"cpu fed by the frame cache {med['cpu real']:.1f} vs synthetic {med['cpu synthetic']:.1f} samples/s: "
              f"ratio {ratio('cpu real', 'cpu synthetic'):.3f} (target >= 0.9) with {args.workers} workers; "
              f"{med['cpu real recipe']:.1f} samples/s, ratio {ratio('cpu real recipe', 'cpu synthetic'):.3f} with "
              f"{args.recipe_workers} (the recipe's)", flush=True)
    ms_cpu, ms_small = chunk_ms("cpu"), chunk_ms("small")
    print(f"chunk latency, batch 1, one thread, 256 px input: cpu {ms_cpu:.1f} ms vs small {ms_small:.1f} ms "
          f"(target <= 40 ms)", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        peaks = []
        for (root, store), fr in ((single, f1), (double, f2)):
            cmd = [sys.executable, "-m", "cli.main", "train", "--vla", "reactive", "--root", str(root), "--cache",
                   str(store), "--frames", str(fr), "--size", "cpu", "--steps", str(args.mem_steps), "--batch-size",
                   str(b), "--num-workers", str(args.workers), "--val-every", str(args.mem_steps), "--val-samples", "64",
                   "--log-every", "5", "--out", str(Path(tmp) / f"run-{len(peaks)}")]
            peaks.append(peak_rss(cmd))
    (m1, t1), (m2, t2) = peaks
    print(f"memory: size cpu + frame cache, {args.mem_steps} steps: peak RSS single {m1 / 2**30:.2f} GiB ({t1:.0f} s), "
          f"doubled {m2 / 2**30:.2f} GiB ({t2:.0f} s): ratio {m2 / m1:.3f} (target < 1.2)")


if __name__ == "__main__":
    main()
