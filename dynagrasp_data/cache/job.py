"""``cache-chunks``: run a frozen base policy once over every frame of the selected datasets, into a chunk store.

The policy (:mod:`dynagrasp_data.policies`) makes the chunks itself, shard by shard
(:meth:`~dynagrasp_data.policies.BasePolicy.cache_shards`): a lerobot checkpoint sees at each frame what it would see
deployed there (the three current images, the state, the instruction) through lerobot's own pre- and
post-processors, in batches; the privileged ``reactive`` policy replays each recorded episode from its seed and plans
from the simulator state at every frame. The first H = 10 actions of each chunk are written (see
:mod:`dynagrasp_data.stores.chunks` for the layout).

Once only: re-running with the same checkpoint and datasets finds a complete store with the same provenance and
does nothing; a different checkpoint or dataset is refused unless ``overwrite``; a killed run resumes at the first
unwritten shard. Beyond one machine: under ``torchrun`` / ``accelerate launch`` every rank takes the shards with
``shard % world_size == rank`` (whole shards, so no two writers touch one file), rank 0 creates the store and
finalises it after a barrier.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dynagrasp_data.datasets import dataset_refs
from dynagrasp_data.features import HORIZON
from dynagrasp_data.paths import CACHE_DIR, CHECKPOINT_ROOT, DATA_ROOT, chunk_store_name, store_at
from dynagrasp_data.policies import PolicyRef, cacheable_spec, check_ckpt_kind, resolve_policy
from dynagrasp_data.progress import OnEvent, Reporter
from dynagrasp_data.stores.chunks import (
    ROWS_PER_CHUNK,
    ROWS_PER_SHARD,
    ChunkStore,
    StoreMismatchError,
    provenance_diff,
    store_lock,
)


@dataclass
class CacheConfig:
    """One ``dynagrasp cache-chunks`` run. The CLI has one flag per field with the same default (``--task`` sets
    ``tasks``, ``--checkpoints`` ``checkpoint_root``)."""

    vla: str
    ckpt: str
    root: Path = DATA_ROOT
    tasks: list[str] = field(default_factory=list)
    out: Path = CACHE_DIR
    policy_path: str | None = None
    checkpoint_root: Path = CHECKPOINT_ROOT
    batch_size: int = 16
    #: DataLoader workers decoding frames. 0 on a CPU (decoding a frame is a small share of an ACT forward pass
    #: there; a worker would only compete for the two cores); raise it on a GPU machine, where decoding dominates.
    num_workers: int = 0
    overwrite: bool = False
    rows_per_shard: int = ROWS_PER_SHARD
    #: a row every frame_step-th frame of each episode (1: every frame)
    frame_step: int = 1

    def __post_init__(self) -> None:
        cacheable_spec(self.vla)
        check_ckpt_kind(self.ckpt)
        self.root, self.out = Path(self.root), Path(self.out)
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.frame_step < 1:
            raise ValueError(f"--frame-step must be >= 1, got {self.frame_step}")
        if self.rows_per_shard < 1 or self.rows_per_shard % ROWS_PER_CHUNK:
            raise ValueError(f"--rows-per-shard must be a positive multiple of {ROWS_PER_CHUNK}, got {self.rows_per_shard}")

    @property
    def store_path(self) -> Path:
        return store_at(self.out, chunk_store_name(self.vla, self.ckpt))


# ---------------------------------------------------------------------------------------------- the job
def _dist() -> tuple[int, int, Callable[[], None]]:
    from dynagrasp_data.distributed import ranks

    return ranks()


def resolve(cfg: CacheConfig) -> PolicyRef:
    """The policy of ``cfg``, checked (an evaluation-only one is refused) without loading weights."""
    return resolve_policy(cfg.vla, cfg.ckpt, cfg.policy_path, cfg.checkpoint_root, cacheable=True)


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


def run_cache(cfg: CacheConfig, on_event: OnEvent | None = None) -> CacheResult:
    """Fill (or bring up to date) the chunk store of ``cfg``; ``on_event`` gets the job's progress
    (:mod:`dynagrasp_data.progress`: units are chunk rows; only rank 0 reports, counting its own shards).

    An existing store is checked first (:func:`dynagrasp_data.verify.check_chunk_store`): damaged shards (missing,
    unreadable, NaN) are marked unwritten and written again, so "up to date" means intact."""
    with store_lock(cfg.store_path, "cache-chunks", rank=_dist()[0]):  # ranks write disjoint shards
        return _run_cache(cfg, on_event)


def _run_cache(cfg: CacheConfig, on_event: OnEvent | None = None) -> CacheResult:
    from dynagrasp_data.sim.tasks import select_tasks
    from dynagrasp_data.verify import check_chunk_store, raise_if

    t0 = time.perf_counter()
    rank, world, barrier = _dist()
    tasks = cfg.tasks or select_tasks("all")
    refs = dataset_refs(cfg.root, tasks)
    ref = resolve(cfg)
    policy = ref.build()
    provenance = {"policy": {"name": cfg.vla, "ckpt": cfg.ckpt, "type": policy.type, "hash": policy.hash,
                             "path": ref.path}}
    want = {**provenance, "datasets": [r.to_json() for r in refs], "horizon": HORIZON, "frame_step": cfg.frame_step}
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
            store = ChunkStore.create(path, refs, provenance, rows_per_shard=cfg.rows_per_shard, overwrite=cfg.overwrite,
                                      frame_step=cfg.frame_step)
    barrier()
    if rank != 0:
        store = ChunkStore.open(path, mode="r+")
    if store.complete:
        return CacheResult(path, "up-to-date", store.num_rows, 0, time.perf_counter() - t0)
    mine = [s for s in store.pending_shards() if s % world == rank]
    todo = sum(hi - lo for lo, hi in map(store.shard_rows, mine))
    written_before = store.num_rows - sum(hi - lo for lo, hi in map(store.shard_rows, store.pending_shards()))
    report = Reporter("cache-chunks", on_event if rank == 0 else None, written_before + todo, written_before,
                      store=str(path), policy=f"{cfg.vla}-{cfg.ckpt}")
    t_work = time.perf_counter()
    with report:
        for shard, chunks in policy.cache_shards(refs, store, mine, batch_size=cfg.batch_size,
                                                 num_workers=cfg.num_workers, on_rows=lambda n: report.advance(by=n)):
            store.write_shard(shard, chunks)
    work_s = time.perf_counter() - t_work
    done = report.done - written_before
    barrier()
    if rank == 0:
        store.finalize()
    return CacheResult(path, status, store.num_rows, done, work_s)
