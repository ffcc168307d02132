"""``dynagrasp collect``: run episodes, keep the successful ones, write them per task; parallel and resumable.

Seeds. Every task draws its episodes from seeded generators (:mod:`dynagrasp_data.sim.episode`); collection uses
``COLLECT_SEEDS`` (0 .. 899,999) of the disjoint ranges of :mod:`dynagrasp_data.seeds`, recorded in each dataset's
sidecar. A collection run tries seeds ``seed_start, seed_start + 1, ...`` in order
and keeps the first ``episodes`` that succeed, so the dataset is a pure function of ``(task, seed_start,
episodes)``: every failed attempt is recorded (seed, steps) and reported, and a resumed run continues after the
last seed tried.

Parallelism (:mod:`~dynagrasp_data.collect.workers`; one episode: :mod:`~dynagrasp_data.collect.rollout`). ``workers``
*simulation* processes (spawned, each with ``LP_NUM_THREADS=1`` so Mesa's software rasterizer uses one core) run whole
episodes and hand the finished ones to the main process, the single lerobot writer. Frames travel through raw files in
``/dev/shm`` that the worker renders into and the writer maps (a pipe would move ~100 MB per episode in 64 KB reads,
each waiting for the writer's busy GIL); the pipe carries only the small rest. Failed attempts send their seed and
length and cost no writing. The writer consumes results strictly in seed order (later seeds wait) and jobs are handed
out only while the successes in hand or in flight fall short of the target, so ``workers=N`` writes exactly the
episodes ``workers=1`` writes, in the same order. A worker that dies is replaced and its jobs rerun (same seed, same
episode).

Why this design (``bench/bench_collect.py`` measures it; the figures are in docs/results.md, "Collection
throughput"): a control step costs about twice as much CPU in a worker (three renders, most of it; physics + IK; the
expert's look-ahead) as writing it costs the writer (x264, lerobot's per-frame image statistics after our
subsampling, its per-row parquet preparation, ``add_frame`` and the episode's save). With one worker the writer runs
on the second core beside it, so collection goes at about the worker's own pace; with two, both cores simulate and
the writer takes its share, which caps the speed-up over one worker well below 2x on 2 cores. Writing in each worker
and merging shards costs the same CPU plus a merge; workers owning whole tasks cannot parallelise a single task.

Resume: each task's :class:`~dynagrasp_data.collect.recorder.TaskStore` repairs an interrupted write session
on open (see the recorder's "Crash safety"); the next seed is the one after the last seed tried, so a killed
run started again continues the same seed sequence with no duplicate, lost or half-written episode.
SIGINT/SIGTERM stop cleanly: the episodes saved so far are committed first.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from dynagrasp_data.collect.recorder import Episode, TaskStore, WriterConfig
from dynagrasp_data.collect.rollout import run_episode
from dynagrasp_data.collect.workers import WorkerPool, collect_worker, make_spool, spool_drop, spool_in
from dynagrasp_data.features import SOURCES
from dynagrasp_data.files import BusyError, writer_lock
from dynagrasp_data.paths import DATA_ROOT
from dynagrasp_data.progress import OnEvent, Reporter
from dynagrasp_data.seeds import COLLECT_SEEDS, SEED_RANGES


@dataclass
class CollectConfig:
    """One ``dynagrasp collect`` run. The CLI has one flag per field with the same default (``--task`` sets ``tasks``,
    ``--commit-every`` ``commit_every_s``; ``--source recovery --dynawm ...`` builds ``recovery``), except the fields in
    ``INTERNAL``, which only the library sets."""

    INTERNAL: ClassVar[tuple[str, ...]] = ("max_failures",)

    tasks: list[str]
    episodes: int = 50
    root: Path = DATA_ROOT
    workers: int = 1
    seed_start: int = COLLECT_SEEDS.start
    source: str = "scripted"
    overwrite: bool = False
    vcodec: str = "h264"
    commit_every_s: float = 10.0
    #: Give up on a task after this many failed attempts in a row-independent total (None: 3 x episodes + 10).
    max_failures: int | None = None
    #: source "recovery": who drives before the expert takes over (:class:`dynagrasp_data.eval.recovery.RecoverySpec`)
    recovery: Any = None

    def __post_init__(self):
        from dynagrasp_data.sim.tasks import get_task

        self.root = Path(self.root)
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        for t in self.tasks:
            get_task(t)  # UnknownNameError with suggestions
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.seed_start not in COLLECT_SEEDS:
            raise ValueError(
                f"--seed-start must lie in the collection range [{COLLECT_SEEDS.start}, {COLLECT_SEEDS.stop}), "
                f"got {self.seed_start} (validation and evaluation seeds are reserved)"
            )
        if self.source not in SOURCES:
            raise ValueError(f"--source must be one of {SOURCES}, got {self.source!r}")
        if (self.source == "recovery") != (self.recovery is not None):
            raise ValueError("--source recovery needs --dynawm (the arm that drives before the expert takes over), "
                             "and --dynawm needs --source recovery")
        if self.source == "teleop" and self.workers != 1:
            raise ValueError(f"teleop runs in one process; got workers={self.workers}")
        self.writer = WriterConfig(vcodec=self.vcodec, commit_every_s=self.commit_every_s)  # validates vcodec
        if self.max_failures is None:
            self.max_failures = 3 * self.episodes + 10


@dataclass
class TaskResult:
    task: str
    target: int
    saved_before: int
    saved: int = 0  # total in the dataset after this run
    attempts: int = 0  # this run: successes kept + failures
    failures: int = 0  # this run
    failed_total: int = 0  # all recorded failures of the dataset
    steps: int = 0  # control steps simulated this run (all attempts, discarded speculative ones included)
    frames: int = 0  # frames written this run
    seeds: tuple[int, int] | None = None  # first and last seed kept in the dataset


@dataclass
class CollectReport:
    tasks: list[TaskResult] = field(default_factory=list)
    seconds: float = 0.0
    stopped: bool = False

    @property
    def steps(self) -> int:
        return sum(t.steps for t in self.tasks)

    @property
    def frames(self) -> int:
        return sum(t.frames for t in self.tasks)


class _Plan:
    """Seed bookkeeping of one task during a run."""

    def __init__(self, store: TaskStore, target: int, seed_start: int):
        self.store, self.target = store, target
        tried = store.seeds_tried()
        self.next_seed = max(seed_start, tried[-1] + 1) if tried else seed_start
        self.next_write = self.next_seed
        self.in_flight: set[int] = set()
        self.results: dict[int, Episode] = {}
        self.result = TaskResult(store.task, target, saved_before=len(store.episodes))

    @property
    def done(self) -> bool:
        return len(self.store.episodes) >= self.target

    def needed(self) -> int:
        waiting = sum(1 for e in self.results.values() if e.success)
        return self.target - len(self.store.episodes) - waiting - len(self.in_flight)

    @property
    def saved(self) -> int:
        return min(self.target, len(self.store.episodes))

    def event(self) -> dict:
        """The fields of this task's ``task`` progress event."""
        r = self.result
        return {"task": self.store.task, "saved": self.saved, "target": self.target, "attempts": r.attempts,
                "failures": r.failures, "steps": r.steps, "frames": r.frames}

    def take_seed(self) -> int:
        seed = self.next_seed
        if seed >= COLLECT_SEEDS.stop:
            raise RuntimeError(f"{self.store.task}: ran out of collection seeds (< {COLLECT_SEEDS.stop})")
        self.next_seed += 1
        self.in_flight.add(seed)
        return seed


class _StopOnSignal:
    """SIGINT/SIGTERM set ``requested`` (the loop stops after the episode in hand); a second SIGINT interrupts."""

    def __init__(self):
        self.requested = False
        self._old: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def open_stores(cfg: CollectConfig) -> list[TaskStore]:
    """Open (create, check, repair) every task's dataset before any simulation starts."""
    return [TaskStore.open(cfg.root, t, cfg.writer, seed_ranges=SEED_RANGES, overwrite=cfg.overwrite) for t in cfg.tasks]


def collect(cfg: CollectConfig, on_event: OnEvent | None = None, key_source=None) -> CollectReport:
    """Run the collection ``cfg`` describes; returns what was done.

    ``on_event`` gets the job's progress (:mod:`dynagrasp_data.progress`; units are saved episodes of all tasks):
    ``start`` also carries ``tasks`` (one :meth:`_Plan.event` dict per task); ``{"event": "dispatched", "task": t}``
    when an attempt of ``t`` goes to a worker; ``{"event": "task", ...}`` (the task's saved / target / attempts /
    failures / steps / frames, this run's) when an attempt comes back and when it is written.

    ``key_source`` (teleop only): ``env -> key-event source``, called once per task with the env the loop
    drives; default :class:`~dynagrasp_data.collect.teleop.ViewerKeys` (MuJoCo's viewer on that env).
    """
    with _root_lock(cfg.root):
        return _collect(cfg, on_event, key_source)


RootBusyError = BusyError  # another collection holds the root


@contextlib.contextmanager
def _root_lock(root: Path):
    """One collection per root at a time (an advisory ``flock`` on ``<root>/.collect.lock``, freed on death)."""
    from dynagrasp_data.collect.recorder import check_root

    check_root(root)
    root.mkdir(parents=True, exist_ok=True)
    with writer_lock(root / ".collect.lock", f"another dynagrasp collect is writing to {root}; wait for it or stop it"):
        yield


def _collect(cfg: CollectConfig, on_event: OnEvent | None, key_source) -> CollectReport:
    stores = open_stores(cfg)
    plans = [_Plan(s, cfg.episodes, cfg.seed_start) for s in stores]
    report = CollectReport(tasks=[p.result for p in plans])
    t0 = time.monotonic()
    progress = Reporter("collect", on_event, sum(p.target for p in plans), sum(p.saved for p in plans),
                        tasks=[p.event() for p in plans], root=str(cfg.root), source=cfg.source)
    progress.start()
    try:
        with _StopOnSignal() as stop:
            if cfg.source == "teleop":
                _run_teleop(cfg, plans, stop, progress, key_source)
            else:
                _run_scripted(cfg, plans, stop, progress)
            report.stopped = stop.requested
    finally:
        for p in plans:
            p.store.close()
            p.result.saved = len(p.store.episodes)
            p.result.failed_total = len(p.store.failed)
            seeds = [e["seed"] for e in p.store.episodes]
            p.result.seeds = (min(seeds), max(seeds)) if seeds else None
        report.seconds = time.monotonic() - t0
        progress.stop()
    return report


def _consume(plan: _Plan, ep: Episode, cfg: CollectConfig, progress: Reporter, plans: list[_Plan]) -> None:
    """Hand one result, in seed order, to the task's store."""
    r = plan.result
    r.attempts += 1
    if ep.success:
        plan.store.add(ep)
        r.frames += ep.steps
    else:
        plan.store.add_failure(ep)
        r.failures += 1
        if r.failures > cfg.max_failures:
            raise RuntimeError(
                f"{plan.store.task}: {r.failures} failed attempts for {len(plan.store.episodes)} successes; "
                "the expert does not solve this task (committed what was saved)"
            )
    if plan.store.due(time.monotonic()) or plan.done:
        plan.store.commit()
    progress.emit("task", **plan.event())
    progress.advance(sum(p.saved for p in plans))


def _run_scripted(cfg: CollectConfig, plans: list[_Plan], stop: _StopOnSignal, progress: Reporter) -> None:
    by_task = {p.store.task: p for p in plans}
    todo = [p for p in plans if not p.done]
    if not todo:
        return
    spool = make_spool()
    pool = WorkerPool(cfg.workers, collect_worker, (str(spool), cfg.recovery, cfg.source), name="sim")
    try:
        w = 0  # index in todo of the task being written
        while w < len(todo) and not stop.requested:
            # Finished episodes not yet written (their frames sit in the spool) stay bounded when the writer
            # is slower than the workers: jobs for later tasks only while fewer than 2 per worker wait. The
            # task being written is never held back (its missing seed may be a failure to replace).
            buffered = sum(len(p.results) for p in todo[w:])
            while pool.free_slots > 0:
                ahead = buffered < 2 * cfg.workers
                plan = next((p for p in todo[w : len(todo) if ahead else w + 1] if p.needed() > 0), None)
                if plan is None:
                    break
                pool.submit((plan.store.task, plan.take_seed()))
                progress.emit("dispatched", task=plan.store.task)
            msg = pool.get(timeout=0.5)
            if msg is None:
                continue
            if msg[0] == "error":
                _, (task, seed), tb = msg
                raise RuntimeError(f"simulation of {task} seed {seed} failed in a worker:\n{tb}")
            ep: Episode = msg[2]
            plan = by_task[ep.task]
            plan.in_flight.discard(ep.seed)
            plan.result.steps += ep.steps
            progress.emit("task", **plan.event())
            if plan.done:
                spool_drop(ep)  # cannot happen with needed() as the dispatch rule; never write past the target
                continue
            plan.results[ep.seed] = ep
            while w < len(todo):
                cur = todo[w]
                while not cur.done and cur.next_write in cur.results and not stop.requested:
                    ep = cur.results.pop(cur.next_write)
                    spool_in(ep)
                    try:
                        _consume(cur, ep, cfg, progress, plans)
                    finally:
                        spool_drop(ep)
                    cur.next_write += 1
                if not cur.done:
                    break
                w += 1
    finally:
        pool.close()
        shutil.rmtree(spool, ignore_errors=True)


def _run_teleop(cfg: CollectConfig, plans: list[_Plan], stop: _StopOnSignal, progress: Reporter,
                key_source) -> None:
    from dynagrasp_data.collect.teleop import KeyboardTeleop, TeleopDiscard, TeleopQuit, ViewerKeys
    from dynagrasp_data.sim.env import make_env

    for plan in plans:
        if plan.done:
            continue
        env = make_env(plan.store.task)
        source = (key_source or ViewerKeys)(env)
        teleop = KeyboardTeleop(source)
        try:
            while not plan.done and not stop.requested:
                seed = plan.take_seed()
                try:
                    ep = run_episode(env, teleop, seed, source="teleop")
                except TeleopDiscard:
                    ep = Episode(plan.store.task, seed, False, env.steps, env.instruction, "teleop")
                except TeleopQuit:
                    stop.requested = True
                    break
                finally:
                    plan.in_flight.discard(seed)
                plan.result.steps += ep.steps
                _consume(plan, ep, cfg, progress, plans)
                plan.next_write = plan.next_seed
        finally:
            if hasattr(source, "close"):
                source.close()
            env.close()
        if stop.requested:
            return
