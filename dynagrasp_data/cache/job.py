"""``cache-chunks``: run a frozen base policy once over every frame of the selected datasets, into a chunk store.

For each frame the policy sees what it would see deployed at that frame — the three current images, the state,
the instruction — through lerobot's own pre- and post-processors, in batches; the first H = 10 actions of its
chunk are written (see :mod:`dynagrasp_data.cache.store` for the layout). The privileged ``reactive`` policy
instead replays each recorded episode from its seed (the simulator is deterministic and actions are stored as
float32, so the replay is exact) and plans from the simulator state at every frame.

Once only: re-running with the same checkpoint and datasets finds a complete store with the same provenance and
does nothing; a different checkpoint or dataset is refused unless ``overwrite``; a killed run resumes at the first
unwritten shard. Beyond one machine: under ``torchrun`` / ``accelerate launch`` every rank takes the shards with
``shard % world_size == rank`` (whole shards, so no two writers touch one file), rank 0 creates the store and
finalises it after a barrier.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynagrasp_data.cache.policies import BASE_POLICIES, check_ckpt_kind, resolve_policy_path
from dynagrasp_data.cache.store import (
    HORIZON,
    ROWS_PER_CHUNK,
    ROWS_PER_SHARD,
    ChunkStore,
    DatasetRef,
    StoreMismatchError,
    provenance_diff,
)
from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE

SIDECAR = "meta/dynagrasp.json"


@dataclass
class CacheConfig:
    vla: str
    ckpt: str
    root: Path = Path("data/dynagrasp")
    tasks: list[str] = field(default_factory=list)
    out: Path = Path("caches")
    policy_path: str | None = None
    checkpoint_root: Path = Path("checkpoints")
    batch_size: int = 16
    #: DataLoader workers decoding frames. 0 on a CPU (decoding a frame, ~6 ms, is ~2 % of an ACT forward pass
    #: there; a worker would only compete for the two cores); raise it on a GPU machine, where decoding dominates.
    num_workers: int = 0
    overwrite: bool = False
    rows_per_shard: int = ROWS_PER_SHARD
    reactive_noise: float = 0.01  # m of observation noise for the reactive policy's ``coarse`` checkpoint

    def __post_init__(self) -> None:
        BASE_POLICIES.get(self.vla)
        check_ckpt_kind(self.ckpt)
        self.root, self.out = Path(self.root), Path(self.out)
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.rows_per_shard < 1 or self.rows_per_shard % ROWS_PER_CHUNK:
            raise ValueError(f"--rows-per-shard must be a positive multiple of {ROWS_PER_CHUNK}, got {self.rows_per_shard}")

    @property
    def store_path(self) -> Path:
        return self.out if self.out.suffix == ".zarr" else self.out / f"{self.vla}-{self.ckpt}.zarr"


# ---------------------------------------------------------------------------------------------- datasets
def dataset_fingerprint(root: Path) -> str:
    """sha256 of a dataset's metadata files and the names and sizes of its data and video files."""
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file() and "dynagrasp_journal" not in p.parts):
        rel = f.relative_to(root).as_posix()
        h.update(rel.encode())
        if rel.startswith("meta/") and f.suffix in (".json", ".parquet", ".jsonl"):
            h.update(f.read_bytes())
        else:
            h.update(str(f.stat().st_size).encode())
    return h.hexdigest()


def dataset_refs(root: Path, tasks: list[str]) -> list[DatasetRef]:
    """The task datasets under ``root``, each checked first (:func:`dynagrasp_data.verify.check_dataset` without
    opening the videos): a damaged one raises :class:`~dynagrasp_data.verify.DamagedError` naming the file."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from dynagrasp_data.verify import check_dataset, raise_if

    refs = []
    for t in tasks:
        d = root / t
        if not (d / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"no dataset for task {t!r} at {d}; collect it with `dynagrasp collect --task {t}`")
        raise_if(check_dataset(d, open_videos=False))
        meta = LeRobotDatasetMetadata(f"dynagrasp/{t}", root=d)
        lengths = tuple(int(x) for x in meta.episodes["length"])
        refs.append(DatasetRef(t, str(d.resolve()), dataset_fingerprint(d), lengths))
    return refs


def episode_seeds(root: Path) -> list[int]:
    side = json.loads((root / SIDECAR).read_text())
    return [int(e["seed"]) for e in side["episodes"]]


# ---------------------------------------------------------------------------------------------- frames
class FrameSource:
    """Map-style dataset: row -> the lerobot batch item a deployed policy would see at that frame."""

    def __init__(self, refs: list[DatasetRef], index: np.ndarray):
        self.refs, self.index = refs, index
        self._datasets = None  # opened lazily, once per process (decoders do not survive a fork)

    def _open(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._datasets = [LeRobotDataset(f"dynagrasp/{r.name}", root=r.root) for r in self.refs]
        self._starts = [np.concatenate([[0], np.cumsum(r.episode_lengths)]) for r in self.refs]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        if self._datasets is None:
            self._open()
        d, ep, fr = (int(x) for x in self.index[i])
        item = self._datasets[d][int(self._starts[d][ep] + fr)]
        out = {OBS_IMAGES[c]: item[OBS_IMAGES[c]] for c in CAMERAS}
        out[OBS_STATE] = item[OBS_STATE]
        out["task"] = item["task"]
        return out


def _lerobot_shards(policy, refs, store: ChunkStore, shards: list[int], batch_size: int, num_workers: int,
                    on_batch: Callable[[int], None]) -> None:
    """Run the policy over the rows of ``shards`` with one loader (decoding overlaps compute when
    ``num_workers`` > 0) and write each shard as soon as its last row is done."""
    import torch

    spans = [store.shard_rows(s) for s in shards]
    index = np.concatenate([store.index(slice(lo, hi)) for lo, hi in spans])
    # batches never cross a shard boundary: each starts at its shard's start + k * batch_size whichever shards are
    # pending, so the seed below (the batch's first row) is the same in a clean, a resumed and a multi-rank run
    batches, pos = [], 0
    for lo, hi in spans:
        batches += [list(range(pos + a, pos + min(a + batch_size, hi - lo))) for a in range(0, hi - lo, batch_size)]
        pos += hi - lo
    loader = torch.utils.data.DataLoader(
        FrameSource(refs, index), batch_sampler=batches, num_workers=num_workers,
        multiprocessing_context="spawn" if num_workers else None,
    )
    rows = np.concatenate([np.arange(lo, hi) for lo, hi in spans])
    pending: list[np.ndarray] = []
    have = 0
    k = 0
    offset = 0
    for batch in loader:
        # seeded by the batch's first row (see above): a resumed or multi-rank run draws a single run's noise
        chunks = policy.chunk(batch, seed=int(rows[offset]))
        offset += len(chunks)
        pending.append(chunks)
        have += len(chunks)
        on_batch(len(chunks))
        while k < len(shards) and have >= spans[k][1] - spans[k][0]:
            done = np.concatenate(pending)
            n = spans[k][1] - spans[k][0]
            store.write_shard(shards[k], done[:n])
            pending, have, k = [done[n:]], have - n, k + 1


def row_rng(dataset: str, episode: int, frame: int) -> np.random.Generator:
    """The generator of one cached row's randomness, seeded by the row's identity (dataset name, episode, frame)."""
    return np.random.default_rng([zlib.crc32(dataset.encode()), int(episode), int(frame)])


def _reactive_chunks(policy, refs, index: np.ndarray, on_batch: Callable[[int], None]) -> np.ndarray:
    """Replay each episode in ``index`` from its seed and plan at every frame from the simulator state."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.sim.env import make_env

    out = np.empty((len(index), HORIZON, 7), np.float32)
    keys = index[:, :2]
    boundaries = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
    for seg in np.split(np.arange(len(index)), boundaries):
        d, ep = (int(x) for x in index[seg[0], :2])
        ref = refs[d]
        ds = LeRobotDataset(f"dynagrasp/{ref.name}", root=ref.root)
        lo = int(np.sum(ref.episode_lengths[:ep]))
        actions = np.asarray(ds.hf_dataset.select(range(lo, lo + ref.episode_lengths[ep]))["action"], np.float32)
        env = make_env(ref.name, render_images=False)
        _, info = env.reset(seed=episode_seeds(Path(ref.root))[ep])
        want = {int(index[r, 2]): r for r in seg}
        for t in range(max(want) + 1):
            if t in want:
                # the observation noise of a row is a function of (dataset, episode, frame) alone, never of the
                # process or of where a resumed run started
                policy.rng = row_rng(ref.name, ep, t)
                out[want[t]] = policy.chunk_from_env(env, info)[0]
            _, _, _, _, info = env.step(actions[t])
        env.close()
        on_batch(len(seg))
    return out


# ---------------------------------------------------------------------------------------------- the job
def _dist() -> tuple[int, int, Callable[[], None]]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world == 1:
        return 0, 1, lambda: None
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return rank, world, dist.barrier


def load_policy(cfg: CacheConfig):
    from dynagrasp_data.cache.adapters import FrozenLeRobotPolicy, ReactivePolicy

    if BASE_POLICIES.get(cfg.vla).kind == "privileged":
        noise = 0.0 if cfg.ckpt == "fine" else cfg.reactive_noise
        return ReactivePolicy(obs_noise=noise), {"path": None}
    path = resolve_policy_path(cfg.vla, cfg.ckpt, cfg.policy_path, cfg.checkpoint_root)
    return FrozenLeRobotPolicy(path), {"path": str(path)}


@dataclass
class CacheResult:
    store: Path
    status: str  # "up-to-date" | "written" | "resumed" | "repaired"
    rows: int
    rows_written: int
    seconds: float

    @property
    def frames_per_s(self) -> float:
        return self.rows_written / self.seconds if self.seconds else 0.0


def run_cache(cfg: CacheConfig, progress: Callable[[int, int], None] | None = None) -> CacheResult:
    """Fill (or bring up to date) the chunk store of ``cfg``. ``progress(done_rows, total_rows)`` is called.

    An existing store is checked first (:func:`dynagrasp_data.verify.check_chunk_store`): damaged shards (missing,
    unreadable, NaN) are marked unwritten and written again, so "up to date" means intact."""
    from dynagrasp_data.sim.tasks import select_tasks
    from dynagrasp_data.verify import check_chunk_store, raise_if

    t0 = time.perf_counter()
    rank, world, barrier = _dist()
    tasks = cfg.tasks or select_tasks("all")
    refs = dataset_refs(cfg.root, tasks)
    policy, extra = load_policy(cfg)
    provenance = {"policy": {"name": cfg.vla, "ckpt": cfg.ckpt, "type": policy.type, "hash": policy.hash, **extra}}
    want = {**provenance, "datasets": [r.to_json() for r in refs], "horizon": HORIZON}
    path = cfg.store_path
    status = "written"
    if rank == 0:
        if path.exists() and not cfg.overwrite:
            store = ChunkStore.open(path, mode="r+")
            diff = provenance_diff(store.provenance, want)
            if diff:
                raise StoreMismatchError(f"{path} was made from something else and would be overwritten:\n  "
                                         + "\n  ".join(diff) + "\npass --overwrite to rebuild it, or --out elsewhere")
            damaged = check_chunk_store(path)
            if any(p.shard is None for p in damaged):
                raise_if([p for p in damaged if p.shard is None])
            if damaged:  # rows are a function of (policy, checkpoint, row): rewriting a shard restores it exactly
                shard_done = store.group["shard_done"]
                for p in damaged:
                    shard_done[p.shard] = False
                store.group.attrs["complete"] = False
            status = "up-to-date" if store.complete else ("repaired" if damaged else "resumed")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            store = ChunkStore.create(path, refs, provenance, rows_per_shard=cfg.rows_per_shard, overwrite=cfg.overwrite)
    barrier()
    if rank != 0:
        store = ChunkStore.open(path, mode="r+")
    if store.complete:
        return CacheResult(path, "up-to-date", store.num_rows, 0, time.perf_counter() - t0)
    mine = [s for s in store.pending_shards() if s % world == rank]
    total = sum(hi - lo for lo, hi in map(store.shard_rows, mine))
    done = 0

    def tick(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            progress(done, total)

    t_work = time.perf_counter()
    if BASE_POLICIES.get(cfg.vla).kind == "privileged":
        for s in mine:
            lo, hi = store.shard_rows(s)
            store.write_shard(s, _reactive_chunks(policy, refs, store.index(slice(lo, hi)), tick))
    elif mine:
        _lerobot_shards(policy, refs, store, mine, cfg.batch_size, cfg.num_workers, tick)
    work_s = time.perf_counter() - t_work
    barrier()
    if rank == 0:
        store.finalize()
    return CacheResult(path, status, store.num_rows, done, work_s)
