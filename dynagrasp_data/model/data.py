"""DynaWM training samples, read directly from the LeRobot task datasets and one base policy's chunk store.

A sample is one row ``r`` of the chunk store, i.e. one frame ``t`` of episode ``e`` of dataset ``d``
(``store.index[r] == (d, e, t)``; rows follow the datasets, episodes and frames in order)::

    action             (H, 7)  float32  demonstrated actions t .. t+H-1 (action units); past the episode's end the
                                        last action is repeated
    action_is_pad      (H,)    bool     True where t + k >= episode length (those steps carry no loss)
    base_chunk         (H, 7)  float32  the frozen base policy's chunk predicted at t (store row r), action units
    observation.state  (9,)    float32  the state at t
    video              (K, L, 3, S, S) uint8   views front, side, wrist; frames t-(L-1)s, ..., t-s, t (stride s,
                                        the model's ``frame_stride``; only for variants with vision); before the
                                        episode's start the first frame is repeated. S = 256 from the videos, or the
                                        frame cache's size (``dynagrasp cache-frames``, no decoding at all)
    video_is_pad       (L,)    bool     True for those repeated frames
    target_state       (4,)    float32  only with target labels (``train --aux-target``): the task target's x, y (m),
                                        vx, vy (m/s) at t, from the target-state store (privileged; never an input)
    row, dataset_index, episode_index, frame_index   int64  where the sample comes from

Padding follows lerobot's ``delta_timestamps`` (indices clamped to the episode, ``*_is_pad`` masks): the video comes
from the frame cache when one is given, else from ``LeRobotDataset(delta_timestamps={camera: [-4s/fps, ..., 0]})``;
the actions and the state are sliced from the same dataset's parquet table (``hf_dataset``), because a
``LeRobotDataset`` item always decodes every camera and the ``no-vision`` variant must not pay for that
(``tests/model/test_data.py`` checks the slice against lerobot's own ``delta_timestamps`` action window).
Every read checks that the frame found is the one the store row names.

Loaded per process on first use: the low-dimensional columns and the base chunks (a few hundred bytes a frame); the
frames are read per batch (from the frame cache, or decoded), and only the (rows, 4) sample table travels to the
DataLoader workers. Each process opens its own datasets and store on first use (decoders and Zarr's I/O thread do
not survive a fork); the training job starts workers with the ``spawn`` context.

Split: by episode, never by frame (:func:`split_episodes`), recorded in the run directory.
"""

from __future__ import annotations

import math
import os
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dynagrasp_data.datasets import repo_id
from dynagrasp_data.features import ACTION, CAMERAS, FPS, HISTORY, OBS_IMAGES, OBS_STATE, STATE_DIM
from dynagrasp_data.stores.chunks import (
    HORIZON,
    ChunkStore,
    DatasetRef,
    StoreMismatchError,
    provenance_diff,
    rebuild_command,
)

BASE_CHUNK = "base_chunk"
VIDEO = "video"
ACTION_IS_PAD = f"{ACTION}_is_pad"
VIDEO_IS_PAD = f"{VIDEO}_is_pad"
TARGET_STATE = "target_state"
SOURCE_KEYS = ("row", "dataset_index", "episode_index", "frame_index")


def image_delta_timestamps(history: int = HISTORY, fps: int = FPS, stride: int = 1) -> dict[str, list[float]]:
    """lerobot ``delta_timestamps`` of the L-frame history ending at t (frames ``stride`` steps apart), every camera."""
    return {OBS_IMAGES[c]: [k * stride / fps for k in range(-history + 1, 1)] for c in CAMERAS}


def history_offsets(history: int = HISTORY, stride: int = 1) -> np.ndarray:
    """Frame offsets of the video history relative to t, oldest first: ``-(L-1)s, ..., -s, 0``."""
    return np.arange(-history + 1, 1, dtype=np.int64) * stride


# ---------------------------------------------------------------------------------------------- split
def split_episodes(names: Sequence[str], episode_counts: Sequence[int], val_fraction: float,
                   seed: int = 0) -> dict[str, dict[str, list[int]]]:
    """Held-out episodes per dataset: ``{name: {"train": [...], "val": [...]}}``.

    Per dataset, ``floor(val_fraction * E)`` episodes (at least one when ``val_fraction > 0`` and E >= 2, never all)
    drawn by a generator seeded with ``(seed, crc32(name))``, so a task's split does not depend on which other tasks
    are selected, nor on the training seed. ``val_fraction == 0`` holds nothing out.
    """
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    out = {}
    for name, n in zip(names, episode_counts, strict=True):
        k = 0 if val_fraction == 0 or n < 2 else min(n - 1, max(1, math.floor(val_fraction * n)))
        rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
        val = sorted(int(e) for e in rng.choice(n, size=k, replace=False)) if k else []
        out[name] = {"train": sorted(set(range(n)) - set(val)), "val": val}
    return out


# ---------------------------------------------------------------------------------------------- the sources
@dataclass
class TrainingSources:
    """The selected datasets, the store rows that belong to them, and the split.

    ``refs[i]`` is the dataset with store id ``store_ids[i]``; ``samples`` tables are (n, 4) int64
    ``(row, store dataset id, episode, frame)``.
    """

    store_path: Path
    refs: list[DatasetRef]
    store_ids: list[int]
    provenance: dict[str, Any]
    split: dict[str, dict[str, list[int]]]
    train: np.ndarray
    val: np.ndarray
    not_expert: int = 0  # rows dropped from recovery episodes: before T (not the expert's) and the takeover skip

    def describe(self) -> dict[str, Any]:
        """What a run records about its data."""
        return {
            "store": str(self.store_path),
            "store_provenance": self.provenance,
            "datasets": [{**r.to_json(), "store_id": i} for r, i in zip(self.refs, self.store_ids, strict=True)],
            "split": self.split,
            "train_samples": len(self.train),
            "val_samples": len(self.val),
            "not_expert_rows_dropped": self.not_expert,
        }


def check_store(store: ChunkStore, refs: list[DatasetRef], vla: str, ckpt: str) -> list[int]:
    """The store's dataset id of every ref; raises :class:`StoreMismatchError` listing every difference between the
    store's provenance and the datasets on disk (fingerprint, episodes, frames), the policy and the checkpoint."""
    prov = store.provenance
    stored = [d["name"] for d in prov.get("datasets", [])]
    problems = [f"the store has no chunks for dataset {r.name!r} (it holds {stored})" for r in refs if r.name not in stored]
    if not store.complete:
        problems.append(f"the store is incomplete ({len(store.pending_shards())} of {store.num_shards} shards not "
                        "written); finish it with `dynagrasp cache-chunks`")
    chosen = sorted((r for r in refs if r.name in stored), key=lambda r: stored.index(r.name))
    have = {**prov, "datasets": [d for d in prov.get("datasets", []) if d["name"] in {r.name for r in chosen}]}
    want = {"policy": {**prov.get("policy", {}), "name": vla, "ckpt": ckpt}, "horizon": HORIZON,
            "datasets": [r.to_json() for r in chosen]}
    problems += provenance_diff(have, want)
    if problems:
        raise StoreMismatchError(f"chunk store {store.path} does not match the datasets and base policy to train on:\n  "
                                 + "\n  ".join(problems)
                                 + "\nrebuild it: "
                                 + rebuild_command("cache-chunks", f"--vla {vla} --ckpt {ckpt}", refs, store.path))
    return [stored.index(r.name) for r in refs]


def open_sources(refs: list[DatasetRef], store_path: str | Path, vla: str, ckpt: str, val_fraction: float,
                 split_seed: int = 0, takeover_skip: int = 0) -> TrainingSources:
    """Check the store against ``refs`` and for damage (:func:`dynagrasp_data.verify.check_chunk_store`), and build
    the train / validation sample tables (split by episode). Rows of a recovery episode before its takeover ``T`` are
    dropped (the arm's actions, not the expert's), and with ``takeover_skip`` k also rows ``T .. T + k - 1`` (the
    expert's re-planning right after it takes over); they stay available as history."""
    from dynagrasp_data.verify import check_chunk_store, raise_if

    store = ChunkStore.open(store_path)
    ids = check_store(store, refs, vla, ckpt)
    raise_if(check_chunk_store(store_path))
    split = split_episodes([r.name for r in refs], [len(r.episode_lengths) for r in refs], val_fraction, split_seed)
    index = store.index().astype(np.int64)  # (N, 3): dataset id, episode, frame
    table = np.concatenate([np.arange(len(index))[:, None], index], axis=1)  # (N, 4)
    parts: dict[str, list[np.ndarray]] = {"train": [], "val": []}
    dropped = 0
    for ref, d in zip(refs, ids, strict=True):
        mine = table[table[:, 1] == d]
        first = expert_from(ref)
        if first is not None:
            start = first + np.where(first > 0, takeover_skip, 0)  # demonstrations (T = 0) keep every row
            keep = mine[:, 3] >= start[mine[:, 2]]
            dropped += int((~keep).sum())
            mine = mine[keep]
        for part in parts:
            parts[part].append(mine[np.isin(mine[:, 2], split[ref.name][part])])
    train, val = (np.concatenate(parts[p]) if parts[p] else np.zeros((0, 4), np.int64) for p in ("train", "val"))
    if not len(train):
        raise ValueError("no training samples: the selected datasets are empty")
    return TrainingSources(Path(store_path), refs, ids, store.provenance, split, train, val, dropped)


def expert_from(ref: DatasetRef) -> np.ndarray | None:
    """Per episode of ``ref``, the first frame whose action is the expert's (0 for a demonstration, ``T`` for a
    recovery episode, :mod:`dynagrasp_data.eval.recovery`); None when every episode is a demonstration. A sample at
    frame t trains on the actions t .. t+H-1, so rows before it are history only, never a target."""
    from dynagrasp_data.datasets import episode_records

    firsts = [int(e.get("expert_from") or 0) for e in episode_records(Path(ref.root))]
    if not any(firsts):
        return None
    if len(firsts) != len(ref.episode_lengths):
        raise StoreMismatchError(f"{ref.root}: the sidecar describes {len(firsts)} episodes, the dataset has "
                                 f"{len(ref.episode_lengths)}")
    return np.asarray(firsts, np.int64)


# ---------------------------------------------------------------------------------------------- the dataset
class _DatasetHandle:
    """One task dataset opened in this process: its LeRobotDataset (for video) and a numpy view of its table."""

    def __init__(self, ref: DatasetRef, vision: bool, stride: int = 1):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.name = ref.name
        self.ds = LeRobotDataset(repo_id(ref.name), root=ref.root,
                                 delta_timestamps=image_delta_timestamps(stride=stride) if vision else None,
                                 return_uint8=True)
        # the low-dimensional columns (16 numbers a frame, ~18 MB for all of DynaGrasp-1600), read once per process:
        # slicing the Arrow table per sample costs more than a frame-cache read
        table = self.ds.hf_dataset.with_format("numpy", columns=[ACTION, OBS_STATE, "episode_index", "frame_index"])[:]
        self.low = {k: np.ascontiguousarray(np.stack(v) if v.dtype == object else v) for k, v in table.items()}
        self.start = np.asarray(self.ds.meta.episodes["dataset_from_index"], np.int64)
        self.length = np.asarray(self.ds.meta.episodes["length"], np.int64)
        if tuple(self.length) != tuple(ref.episode_lengths):
            raise StoreMismatchError(f"{ref.root}: episode lengths changed since the store was made")


class WindowDataset(torch.utils.data.Dataset):
    """Map-style dataset of training samples (see the module docstring); ``samples`` is an (n, 4) table of
    ``(row, store dataset id, episode, frame)``, ``refs`` maps a store dataset id to its :class:`DatasetRef`;
    ``targets`` (optional) maps a store dataset id to its target-state labels (F, 4) by global frame index."""

    def __init__(self, store_path: str | Path, refs: dict[int, DatasetRef], samples: np.ndarray, vision: bool = True,
                 horizon: int = HORIZON, frames: str | Path | None = None, history: int = HISTORY, stride: int = 1,
                 latency: int = 0, targets: dict[int, np.ndarray] | None = None):
        self.store_path, self.refs, self.vision, self.horizon = Path(store_path), dict(refs), vision, horizon
        self.targets = targets
        if targets is not None:
            for d, ref in self.refs.items():
                if d not in targets or targets[d].shape != (ref.frames, 4):
                    raise ValueError(f"targets must hold ({ref.frames}, 4) labels for dataset {d} ({ref.name})")
        self.latency = latency  # K: the target chunk is the one to execute after K held steps (see _target)
        self.frames = Path(frames) if frames is not None and vision else None  # the frame cache, or None: videos
        self.offsets = history_offsets(history, stride)
        self.samples = np.ascontiguousarray(samples, dtype=np.int64)
        if self.samples.ndim != 2 or self.samples.shape[1] != 4:
            raise ValueError(f"samples must be an (n, 4) table, got shape {self.samples.shape}")
        missing = set(np.unique(self.samples[:, 1]).tolist()) - set(self.refs)
        if missing:
            raise ValueError(f"samples name store datasets {sorted(missing)} that have no ref")
        self._opened: tuple[int, ChunkStore, dict[int, _DatasetHandle]] | None = None

    @classmethod
    def from_sources(cls, sources: TrainingSources, part: str, vision: bool = True, frames: str | Path | None = None,
                     stride: int = 1, latency: int = 0, targets: dict[int, np.ndarray] | None = None) -> WindowDataset:
        return cls(sources.store_path, dict(zip(sources.store_ids, sources.refs, strict=True)),
                   getattr(sources, part), vision, frames=frames, stride=stride, latency=latency, targets=targets)

    def __getstate__(self) -> dict[str, Any]:  # what goes to a worker: paths and the sample table, no handles
        return {**self.__dict__, "_opened": None, "_frames": None, "_chunks": None}

    def _open(self) -> tuple[ChunkStore, dict[int, _DatasetHandle]]:
        if self._opened is None or self._opened[0] != os.getpid():
            from dynagrasp_data.stores.frames import FrameStore

            store = ChunkStore.open(self.store_path)
            decode = self.vision and self.frames is None
            stride = int(self.offsets[-1] - self.offsets[-2]) if len(self.offsets) > 1 else 1
            handles = {d: _DatasetHandle(ref, decode, stride) for d, ref in self.refs.items()}
            self._frames = FrameStore.open(self.frames) if self.frames is not None else None
            # the base chunks, read once per process like the low-dimensional columns (280 bytes a row, ~13 MB for
            # Base + Speed): one Zarr selection per batch cost more than the batch's frames
            self._chunks = store.read(slice(None))  # (rows, H, 7) float32
            self._opened = (os.getpid(), store, handles)
        return self._opened[1], self._opened[2]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([i])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        """The samples at ``indices``, one dict each (views of :meth:`batch`)."""
        out = self.batch(indices)
        return [{k: v[i] for k, v in out.items()} for i in range(len(indices))]

    def batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """The samples at ``indices`` as one batch (the module docstring's keys, a leading batch dimension).

        Built in place: base chunks from memory, the low-dimensional columns sliced from memory, and with a frame cache
        every window read straight into the batch's video tensor (:meth:`FrameStore.read_windows`; in a DataLoader
        worker the tensor is allocated in shared memory, so handing the batch to the training process copies
        nothing)."""
        _, handles = self._open()
        picked = self.samples[np.asarray(indices, dtype=np.int64)]  # (b, 4)
        b, H = len(picked), self.horizon
        action = np.empty((b, H, 7), np.float32)
        valid = np.empty(b, np.int64)
        state = np.empty((b, STATE_DIM), np.float32)
        first = np.empty(b, np.int64)  # each sample's episode start (global frame index)
        for k, (r, d, e, t) in enumerate(picked.tolist()):
            h = handles[d]
            if not 0 <= t < h.length[e]:
                raise IndexError(f"frame {t} outside episode {e} ({h.length[e]} frames)")
            i, end = int(h.start[e] + t), int(h.start[e] + h.length[e])
            if int(h.low["episode_index"][i]) != e or int(h.low["frame_index"][i]) != t:
                raise StoreMismatchError(f"store row {r} names episode {e} frame {t}, but the dataset has episode "
                                         f"{int(h.low['episode_index'][i])} frame {int(h.low['frame_index'][i])} there")
            action[k], valid[k] = self._target(h.low[ACTION], i, end)  # (H, 7), valid steps
            state[k], first[k] = h.low[OBS_STATE][i], h.start[e]
        out = {
            ACTION: torch.from_numpy(action),
            ACTION_IS_PAD: torch.arange(H, device="cpu")[None] >= torch.from_numpy(valid)[:, None],  # (b, H)
            BASE_CHUNK: torch.from_numpy(np.ascontiguousarray(self._chunks[picked[:, 0]], dtype=np.float32)),
            OBS_STATE: torch.from_numpy(state),
            **{key: torch.from_numpy(np.ascontiguousarray(picked[:, c])) for c, key in enumerate(SOURCE_KEYS)},
        }
        at = first + picked[:, 3]  # (b,) global frame of each observation
        if self.targets is not None:
            out[TARGET_STATE] = torch.from_numpy(np.stack([self.targets[d][i] for d, i in zip(
                picked[:, 1].tolist(), at.tolist(), strict=True)]).astype(np.float32))  # (b, 4)
        if not self.vision:
            return out
        want = at[:, None] + self.offsets[None]  # (b, L)
        out[VIDEO_IS_PAD] = torch.from_numpy(want < first[:, None])  # (b, L) frames before the episode's start
        if self._frames is not None:
            S, K = self._frames.size, len(CAMERAS)
            video = torch.empty((b, K, len(self.offsets), 3, S, S), dtype=torch.uint8, device="cpu")  # host memory
            if torch.utils.data.get_worker_info() is not None:
                video.share_memory_()  # filled below in place: the batch leaves the worker with no copy
            clamped = np.maximum(want, first[:, None])  # (b, L) clamped to the episode's first frame
            for d in np.unique(picked[:, 1]):
                mine = np.flatnonzero(picked[:, 1] == d)
                self._frames.read_windows(handles[int(d)].name, clamped[mine], video.numpy(), mine)
            out[VIDEO] = video  # (b, K, L, 3, S, S) uint8
            return out
        clips = []
        for k, (r, d, e, t) in enumerate(picked.tolist()):
            item = handles[d].ds[int(at[k])]
            if int(item["episode_index"]) != e or int(item["frame_index"]) != t:
                raise StoreMismatchError(f"store row {r}: LeRobotDataset item {int(at[k])} is not episode {e} frame {t}")
            clips.append(torch.stack([item[OBS_IMAGES[c]] for c in CAMERAS]))  # (K, L, 3, H, W) uint8
        out[VIDEO] = torch.stack(clips)  # (b, K, L, 3, H, W)
        return out

    def _target(self, actions: np.ndarray, i: int, end: int) -> tuple[np.ndarray, int]:
        """The demonstrated chunk for an observation at global frame ``i`` (episode ends at ``end``): (H, 7), valid.

        Latency K = 0: actions i .. i+H-1. K > 0 (the closed loop holds the arm K steps, then executes the chunk):
        actions i+K .. i+K+H-1, with the K held steps' motion (dx..drz summed) spread evenly over the valid steps,
        so executing the chunk after the hold brings the arm back onto the demonstration. Past the episode's end the
        last action is repeated (masked)."""
        H, K = self.horizon, self.latency
        j = min(i + K, end - 1)
        chunk = np.array(actions[j:min(j + H, end)], np.float32)  # (n, 7)
        n = len(chunk)
        if j > i:
            chunk[:, :6] += actions[i:j, :6].sum(axis=0) / n  # catch up the motion the held arm did not make
        return np.concatenate([chunk, np.repeat(chunk[-1:], H - n, axis=0)]), n

    # ------------------------------------------------------------------ normaliser statistics
    def statistics_arrays(self, max_rows: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base chunks (n, H, 7), demonstrated actions at the unpadded steps of the same rows' chunks (m, 7),
        states (n, 9)) over ``max_rows`` samples evenly spaced through the table (all when None or fewer).

        Reads the low-dimensional columns only (no video); in the calling process."""
        _, handles = self._open()
        n = len(self.samples)
        take = self.samples if max_rows is None or n <= max_rows else \
            self.samples[np.unique(np.linspace(0, n - 1, max_rows).round().astype(np.int64))]
        take = take[np.argsort(take[:, 0], kind="stable")]
        base = self._chunks[take[:, 0]]  # (n, H, 7)
        actions, states = [], np.empty((len(take), STATE_DIM), np.float32)
        for d in np.unique(take[:, 1]):
            h, mine = handles[int(d)], take[:, 1] == d
            ep, t = take[mine, 2], take[mine, 3]
            cols = h.low  # this dataset's low-dimensional columns
            i = h.start[ep] + t  # (n_d,)
            steps = i[:, None] + np.arange(self.horizon)[None]  # (n_d, H)
            valid = steps < (h.start[ep] + h.length[ep])[:, None]  # (n_d, H)
            actions.append(np.asarray(cols[ACTION], np.float32)[steps[valid]])  # (m_d, 7)
            states[mine] = np.asarray(cols[OBS_STATE], np.float32)[i]  # (n_d, 9)
        return base, np.concatenate(actions), states


# ---------------------------------------------------------------------------------------------- sampling
class StepBatchSampler(torch.utils.data.Sampler[list[int]]):
    """The batches of steps ``start_step .. total_steps - 1`` for one rank, deterministic in ``seed``.

    The global sample stream is epoch after epoch, epoch ``k`` a permutation drawn from ``(seed, k)``; step ``s``
    takes the global batch at positions ``[s * B * W, (s + 1) * B * W)`` and rank ``r`` its ``r``-th slice of ``B``.
    So a run resumed at step ``s`` sees exactly the batches a run that never stopped sees, on any rank.
    """

    def __init__(self, num_samples: int, batch_size: int, seed: int, total_steps: int, start_step: int = 0,
                 rank: int = 0, world_size: int = 1):
        if num_samples < 1 or batch_size < 1:
            raise ValueError(f"need samples and a positive batch size, got {num_samples} and {batch_size}")
        self.n, self.b, self.seed, self.total, self.start = num_samples, batch_size, seed, total_steps, start_step
        self.rank, self.world = rank, world_size
        self._perm: tuple[int, np.ndarray] | None = None

    def _epoch(self, k: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != k:
            self._perm = (k, np.random.default_rng([self.seed, k]).permutation(self.n))
        return self._perm[1]

    def batch(self, step: int) -> list[int]:
        lo = (step * self.world + self.rank) * self.b
        pos = np.arange(lo, lo + self.b)
        return [int(self._epoch(int(p // self.n))[p % self.n]) for p in pos]

    def __iter__(self) -> Iterator[list[int]]:
        for s in range(self.start, self.total):
            yield self.batch(s)

    def __len__(self) -> int:
        return max(0, self.total - self.start)
