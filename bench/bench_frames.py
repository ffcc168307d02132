"""The frame cache's resolution and layout, side by side: disk per frame and training read rate of each.

For every (size, compression) pair it builds the frame cache of the same datasets (``cache-frames``, one process),
then reads training batches from each, interleaved over ``--rounds`` rounds (these machines are noisy): ``--batch``
windows of 5 frames ``--frame-stride`` apart at random rows, as DynaWM's loader reads them
(:meth:`FrameStore.read_windows`, in the training process, as the CPU recipe trains with ``--num-workers 0``). It
prints, per layout, bytes per frame, what DynaGrasp-1600's frames (``--frames``) would take on disk, the median
milliseconds per batch, and each layout's read time and size as ratios to ``--reference`` (raw at the model's size).
A batch's read time is to be set beside a training step of the ``cpu`` size (~850 ms at batch 32 on one thread,
docs/results.md): what a layout adds to a step, against what it saves on disk.

    .venv/bin/python bench/bench_frames.py --root /path/to/data --task speed-1,amount-2
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from dynagrasp_data.datasets import dataset_refs  # noqa: E402
from dynagrasp_data.features import CAMERAS  # noqa: E402
from dynagrasp_data.stores.frames import FramesConfig, FrameStore, run_cache_frames  # noqa: E402

FRAMES_1600 = 278_980  # DynaGrasp-1600's frames (docs/results.md, "Collection")


def disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def batch_windows(refs, rng: np.random.Generator, batch: int, stride: int) -> list[tuple[str, np.ndarray]]:
    """``batch`` windows (5 frames, ``stride`` apart, ending at a random frame, clamped to its episode), grouped by
    dataset as the loader reads them."""
    out = []
    per = np.bincount(rng.integers(0, len(refs), batch), minlength=len(refs))
    for r, n in zip(refs, per, strict=True):
        if not n:
            continue
        starts = np.concatenate([[0], np.cumsum(r.episode_lengths)])
        ep = rng.integers(0, len(r.episode_lengths), n)
        end = starts[ep] + rng.integers(0, np.asarray(r.episode_lengths)[ep])
        win = np.maximum(end[:, None] + np.arange(-4, 1) * stride, starts[ep][:, None])  # (n, 5)
        out.append((r.name, win))
    return out


def read_ms(store: FrameStore, plan: list[tuple[str, np.ndarray]], batch: int) -> float:
    s = store.size
    out = np.empty((batch, len(CAMERAS), 5, 3, s, s), np.uint8)
    t0, row = time.perf_counter(), 0
    for name, win in plan:
        store.read_windows(name, win, out, np.arange(row, row + len(win)))
        row += len(win)
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, required=True, help="collected datasets (dynagrasp collect)")
    ap.add_argument("--task", default="speed-1,amount-2", help="the datasets cached (comma-separated)")
    ap.add_argument("--sizes", default="96,128")
    ap.add_argument("--compressions", default="none,zstd")
    ap.add_argument("--reference", default="128:none", help="SIZE:COMPRESSION the ratios are to")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--frame-stride", type=int, default=3)
    ap.add_argument("--batches", type=int, default=10, help="per layout per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=FRAMES_1600, help="frames to project the disk size to")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dynagrasp-bench-frames")
    args = ap.parse_args()
    tasks = args.task.split(",")
    refs = dataset_refs(args.root, tasks)
    layouts = [(int(s), c) for s in args.sizes.split(",") for c in args.compressions.split(",")]
    ref_key = (int(args.reference.split(":")[0]), args.reference.split(":")[1])
    if ref_key not in layouts:
        raise SystemExit(f"--reference {args.reference} is not among the layouts {layouts}")
    args.work.mkdir(parents=True, exist_ok=True)
    frames = sum(r.frames for r in refs)
    stores, size, write_s = {}, {}, {}
    for s, c in layouts:
        path = args.work / f"frames-{s}px-{c}.zarr"
        t0 = time.perf_counter()
        run_cache_frames(FramesConfig(size=s, root=args.root, tasks=tasks, out=path, compression=c))
        write_s[s, c] = time.perf_counter() - t0
        stores[s, c] = FrameStore.open(path)
        size[s, c] = disk_bytes(path) / frames
    times: dict[tuple, list[float]] = {k: [] for k in layouts}
    rng = np.random.default_rng(0)
    for _ in range(args.rounds):
        plans = [batch_windows(refs, rng, args.batch, args.frame_stride) for _ in range(args.batches)]
        for k in layouts:  # every layout reads the round's same batches
            times[k].append(statistics.median(read_ms(stores[k], p, args.batch) for p in plans))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{len(refs)} datasets ({', '.join(tasks)}), {frames} frames; batches of {args.batch} windows of 5 frames "
          f"{args.frame_stride} apart; median over {args.rounds} rounds of {args.batches} batches")
    print(f"{'layout':>12} {'KB/frame':>9} {'GB @ ' + str(args.frames):>14} {'write s':>8} {'ms/batch':>9} "
          f"{'read ratio':>10} {'disk ratio':>10}")
    for k in layouts:
        s, c = k
        print(f"{f'{s} px {c}':>12} {size[k] / 1e3:9.1f} {size[k] * args.frames / 1e9:14.1f} {write_s[k]:8.1f} "
              f"{med[k]:9.1f} {med[k] / med[ref_key]:10.2f} {size[k] / size[ref_key]:10.3f}")
    shutil.rmtree(args.work)


if __name__ == "__main__":
    main()
