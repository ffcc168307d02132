"""Chunk-cache throughput against the same policy's forward-only throughput, measured in one run.

    cache        frames/s of `run_cache` end to end: decode 3 videos + state + instruction per frame,
                 lerobot pre-processor, forward, post-processor, Zarr write
    forward      frames/s of the same policy on batches already decoded and held in memory
    ratio        cache / forward (target >= 0.9: decoding and writing hidden behind compute)

Uses an ACT policy with lerobot's default architecture and random weights (ResNet-18 from scratch: nothing is
downloaded) over a small dataset collected on the fly unless --root points at one.

``--batching``: instead, frames/s of ``cache-chunks`` at batch 1 against ``--batch-size``, interleaved, for each
network base of ``--vlas`` at its real size (ACT as above; the perceived base at its recipe's size, untrained).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=None, help="a collection root (default: collect base-2 x 2 here)")
    p.add_argument("--task", default="base-2")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batching", action="store_true", help="batch 1 against --batch-size, per base of --vlas")
    p.add_argument("--vlas", default="act,perceived")
    a = p.parse_args()

    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.policies.lerobot import FrameSource, LeRobotPolicy
    from dynagrasp_data.stores.chunks import ChunkStore
    from dynagrasp_data.testing.checkpoints import init_act_checkpoint

    work = Path(tempfile.mkdtemp(prefix="bench_cache_"))
    root = a.root
    if root is None:
        from dynagrasp_data.collect.runner import CollectConfig, collect

        root = work / "ds"
        collect(CollectConfig(tasks=[a.task], episodes=2, root=root))
    ckpt = init_act_checkpoint(root / a.task, work / "act")
    if a.batching:
        return batching(a, root, work, {"act": ckpt})
    cache_rates = []
    for k in range(a.repeats):
        cfg = CacheConfig(vla="act", ckpt="coarse", root=root, tasks=[a.task], out=work / f"c{k}", policy_path=str(ckpt),
                          batch_size=a.batch_size)
        r = run_cache(cfg)
        cache_rates.append(r.frames_per_s)
    store = ChunkStore.open(r.store)
    policy = LeRobotPolicy(ckpt)
    src = FrameSource(dataset_refs(root, [a.task]), store.index())
    batches = [torch.utils.data.default_collate([src[i] for i in range(s, min(s + a.batch_size, len(src)))])
               for s in range(0, len(src), a.batch_size)]
    fwd_rates = []
    for _ in range(a.repeats):
        t = time.perf_counter()
        n = sum(len(policy.chunk_batch(b)) for b in batches)
        fwd_rates.append(n / (time.perf_counter() - t))
    cache, fwd = statistics.median(cache_rates), statistics.median(fwd_rates)
    print(f"frames {store.num_rows}, batch {a.batch_size}, torch threads {torch.get_num_threads()}, repeats {a.repeats}")
    print(f"cache   {cache:8.2f} frames/s   (runs: {', '.join(f'{x:.2f}' for x in cache_rates)})")
    print(f"forward {fwd:8.2f} frames/s   (runs: {', '.join(f'{x:.2f}' for x in fwd_rates)})")
    print(f"ratio cache / forward: {cache / fwd:.3f}  (target >= 0.9 -> {'MET' if cache / fwd >= 0.9 else 'NOT MET'})")
    np.testing.assert_allclose(store.read(slice(0, len(batches[0]["task"]))), policy.chunk_batch(batches[0]), atol=1e-5)


def batching(a, root: Path, work: Path, ckpts: dict) -> None:
    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.testing.checkpoints import init_perceived_checkpoint

    for vla in a.vlas.split(","):
        path = ckpts.get(vla) or init_perceived_checkpoint(work / vla)
        rates: dict[int, list[float]] = {1: [], a.batch_size: []}
        for k in range(a.repeats):
            for b in rates:
                cfg = CacheConfig(vla=vla, ckpt="coarse", root=root, tasks=[a.task], out=work / f"{vla}-b{b}-{k}",
                                  policy_path=str(path), batch_size=b)
                rates[b].append(run_cache(cfg).frames_per_s)
        one, many = statistics.median(rates[1]), statistics.median(rates[a.batch_size])
        print(f"{vla}: cache-chunks {one:.1f} frames/s at batch 1, {many:.1f} at batch {a.batch_size}: "
              f"{many / one:.2f}x (medians of {a.repeats}, torch threads {torch.get_num_threads()})")


if __name__ == "__main__":
    main()
