"""Open loop, is a learned base policy learning the demonstrations at all? (issue 18, session 14)

On demonstration frames (every ``--every``-th frame of the first ``--episodes`` episodes of each task), the base
checkpoint's chunk, fed exactly what caching feeds it (:class:`FrameSource`), is compared with the demonstration's
next H actions: position error per step (mm, L2 of dx, dy, dz), rotation (mrad) and the gripper as a decision
(>= 0.5 closed), over the steps inside the episode. Next to it, the same for two references: a chunk that holds
still (zero motion, the demonstration's current gripper value: what a policy that learned nothing but the gripper
would score) and, with ``--cache``, the rows of a chunk store (e.g. the ``reactive`` coarse base the DynaWM runs
use). A learned base far above "hold" on position has not learned to move towards the target.

    PYTHONPATH=. .venv/bin/python scripts/diag_base_open_loop.py CHECKPOINT ROOT base,speed [--cache STORE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="lerobot checkpoint dir (the pretrained_model of finetune-base)")
    ap.add_argument("root", help="collection root")
    ap.add_argument("tasks", help="tasks or families, comma-separated")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task (from the first)")
    ap.add_argument("--every", type=int, default=10, help="one frame in this many")
    ap.add_argument("--cache", default=None, help="chunk store whose rows are scored too")
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.cache.store import ChunkStore
    from dynagrasp_data.datasets import dataset_refs, repo_id
    from dynagrasp_data.policies.lerobot import FrameSource, LeRobotPolicy
    from dynagrasp_data.sim.tasks import select_tasks

    torch.set_num_threads(1)
    refs = dataset_refs(Path(args.root), [t for sel in args.tasks.split(",") for t in select_tasks(sel)])
    policy = LeRobotPolicy(args.checkpoint)
    store = ChunkStore.open(args.cache) if args.cache else None
    rows, targets, valid = [], [], []
    for d, ref in enumerate(refs):
        ds = LeRobotDataset(repo_id(ref.name), root=ref.root)
        starts = np.concatenate([[0], np.cumsum(ref.episode_lengths)])
        for e in range(min(args.episodes, len(ref.episode_lengths))):
            acts = np.asarray(ds.hf_dataset.select(range(int(starts[e]), int(starts[e + 1])))["action"], np.float32)
            for f in range(0, len(acts), args.every):
                n = min(policy.horizon, len(acts) - f)
                tgt = np.concatenate([acts[f:f + n], np.repeat(acts[f + n - 1:f + n], policy.horizon - n, axis=0)])
                rows.append((d, e, f))
                targets.append(tgt)
                valid.append(np.arange(policy.horizon) < n)
    index = np.asarray(rows, np.int64)
    targets, valid = np.stack(targets), np.stack(valid)  # (N, H, 7), (N, H)
    src = FrameSource(refs, index, policy.frame_offsets)  # a history checkpoint reads its past frames too
    chunks = []
    for s in range(0, len(index), args.batch):
        batch = torch.utils.data.default_collate([src[i] for i in range(s, min(s + args.batch, len(index)))])
        chunks.append(policy.chunk_batch(batch, seed=s))
    arms = {"policy": np.concatenate(chunks)}
    hold = np.zeros_like(targets)
    hold[..., 6] = targets[:, :1, 6]  # no motion, the gripper as it is now
    arms["hold"] = hold
    if store is not None:
        arms["cache"] = store.read(np.array([store.row_of(*r) for r in rows]))
    out = {"frames": len(index), "checkpoint": args.checkpoint}
    for name, c in arms.items():
        pos = np.linalg.norm(c[..., :3] - targets[..., :3], axis=-1)[valid] * 1e3
        rot = np.linalg.norm(c[..., 3:6] - targets[..., 3:6], axis=-1)[valid] * 1e3
        grip = ((c[..., 6] >= 0.5) == (targets[..., 6] >= 0.5))[valid]
        out[name] = {"pos_mm": round(float(pos.mean()), 3), "rot_mrad": round(float(rot.mean()), 3),
                     "grip_acc": round(float(grip.mean()), 4)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
