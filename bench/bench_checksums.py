"""What the checksums cost, side by side with the same work unchecked: medians over ``--rounds`` interleaved rounds.

1. ``train``'s frame reads: a batch of ``--batch`` five-frame windows from the raw frame cache, each frame checked
   against its CRC-32 (what ``train`` reads) vs the same reader with no CRC (the layout's bytes alone);
2. the chunk store's read at training start (``train`` loads every chunk once): zstd with its frame checksum (the
   store's codec) vs the same chunks under zstd without it;
3. ``collect``: the content manifest written at the end of each recording (size + sha256 of every file) against the
   wall time of collecting the same episodes.

    .venv/bin/python bench/bench_checksums.py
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4, help="base-2 episodes collected for the bench")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batches", type=int, default=20, help="frame batches per arm per round")
    args = ap.parse_args()

    import zarr
    from zarr.codecs import ZstdCodec

    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.collect.runner import CollectConfig, collect
    from dynagrasp_data.datasets import content_manifest, dataset_refs
    from dynagrasp_data.features import CAMERAS
    from dynagrasp_data.stores.chunks import ChunkStore
    from dynagrasp_data.stores.frames import FramesConfig, FrameStore, _RawFrames, run_cache_frames

    work = Path(tempfile.mkdtemp(prefix="dynagrasp-bench-checksums-"))
    try:
        t0 = time.perf_counter()
        collect(CollectConfig(tasks=["base-2"], episodes=args.episodes, root=work / "data"))
        collect_s = time.perf_counter() - t0
        ds = work / "data" / "base-2"
        manifest_s = statistics.median(_timed(lambda: content_manifest(ds)) for _ in range(args.rounds))
        ref = dataset_refs(work / "data", ["base-2"])[0]

        frames = FrameStore.open(run_cache_frames(FramesConfig(size=128, root=work / "data", tasks=["base-2"],
                                                               out=work / "frames.zarr")).store)
        arr = frames.group["base-2"]["frames"]
        crc = frames.group["base-2"]["crc"][:]
        checked = _RawFrames(frames.path / "base-2" / "frames", arr, crc)
        unchecked = _RawFrames(frames.path / "base-2" / "frames", arr, None)
        rng = np.random.default_rng(0)
        out = np.empty((args.batch, len(CAMERAS), 5, 3, 128, 128), np.uint8)
        rows = np.arange(args.batch)
        read = {"crc": [], "none": []}
        for _ in range(args.rounds):
            plans = [np.maximum(rng.integers(12, ref.frames, args.batch)[:, None] + np.arange(-12, 1, 3)[None], 0)
                     for _ in range(args.batches)]
            for name, reader in (("crc", checked), ("none", unchecked)):
                read[name].append(statistics.median(_timed(lambda w=w, r=reader: r.read_windows(w, out, rows))
                                                    for w in plans))
        frame_ratio = statistics.median(a / b for a, b in zip(read["crc"], read["none"], strict=True))

        store = ChunkStore.open(run_cache(CacheConfig(vla="reactive", ckpt="coarse", root=work / "data",
                                                      tasks=["base-2"], out=work / "c.zarr")).store)
        chunks = store.read(slice(None))
        plain = zarr.create_array(str(work / "plain.zarr"), shape=chunks.shape, dtype="float32",
                                  chunks=store.group["chunks"].chunks, compressors=ZstdCodec(level=0, checksum=False))
        plain[:] = chunks
        load = {"checksum": [], "none": []}
        for _ in range(args.rounds):
            load["checksum"].append(_timed(lambda: store.read(slice(None))))
            load["none"].append(_timed(lambda: plain[:]))
        chunk_ratio = statistics.median(a / b for a, b in zip(load["checksum"], load["none"], strict=True))

        print(f"frame reads, batch {args.batch} x 5 frames at 128 px: CRC-32 {statistics.median(read['crc']) * 1e3:.2f} "
              f"ms, unchecked {statistics.median(read['none']) * 1e3:.2f} ms: ratio {frame_ratio:.3f}")
        print(f"chunk store load, {len(chunks)} chunks: zstd checksum {statistics.median(load['checksum']) * 1e3:.1f} ms,"
              f" without {statistics.median(load['none']) * 1e3:.1f} ms: ratio {chunk_ratio:.3f}")
        print(f"collect, {args.episodes} episodes ({ref.frames} frames): {collect_s:.1f} s; the content manifest "
              f"{manifest_s * 1e3:.1f} ms: {manifest_s / collect_s * 100:.3f} % of it")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
