"""``dynagrasp collect``: run episodes, keep the successful ones, write them per task; parallel and resumable.

Seeds. Every task draws its episodes from seeded generators (:mod:`dynagrasp_data.sim.episode`), and the seed
ranges below are disjoint and defined only here: collection uses ``COLLECT_SEEDS`` (0 .. 899,999), validation
``VALIDATION_SEEDS`` (900,000 .. 999,999) and evaluation ``EVAL_SEEDS`` (1,000,000 .. 1,999,999). They are
recorded in each dataset's sidecar. A collection run tries seeds ``seed_start, seed_start + 1, ...`` in order
and keeps the first ``episodes`` that succeed, so the dataset is a pure function of ``(task, seed_start,
episodes)``: every failed attempt is recorded (seed, steps) and reported, and a resumed run continues after the
last seed tried.

Parallelism. ``workers`` *simulation* processes (spawned, each with ``LP_NUM_THREADS=1`` so Mesa's software
rasterizer uses one core) run whole episodes and hand the finished ones to the main process, the single lerobot
writer. Frames travel through raw files in ``/dev/shm`` that the worker renders into and the writer maps
(a pipe would move ~100 MB per episode in 64 KB reads, each waiting for the writer's busy GIL); the pipe carries
only the small rest. Failed attempts send their seed and length and cost no writing. The writer consumes results
strictly in seed order (later seeds wait) and jobs are handed out only while the successes in hand or in flight
fall short of the target, so ``workers=N`` writes exactly the episodes ``workers=1`` writes, in the same order.
A worker that dies is replaced and its jobs rerun (same seed, same episode).

Why this design (``bench/bench_collect.py``, obstacle-2, CPU time, which the other jobs sharing these 2 cores do
not distort): a control step costs ~12 ms in a worker (3 renders ~8 ms, physics + IK, the expert's look-ahead
~2.5 ms) and ~5 ms to write (x264 ~1.6, lerobot's per-frame image statistics ~0.8 after our subsampling, its
per-row parquet preparation ~0.4, ``add_frame`` and the episode's save). With one worker the writer runs on the
second core beside it, so collection can go at the worker's own pace (~0.9 of the raw env rate, which has no
expert); with two, both cores simulate and the writer takes its ~30 % share, which caps the speed-up over one
worker at ~1.4x on 2 cores. Writing in each worker and merging shards costs the same CPU plus a merge; workers
owning whole tasks cannot parallelise a single task.

Resume: each task's :class:`~dynagrasp_data.collect.recorder.TaskStore` repairs an interrupted write session
on open (see the recorder's "Crash safety"); the next seed is the one after the last seed tried, so a killed
run started again continues the same seed sequence with no duplicate, lost or half-written episode.
SIGINT/SIGTERM stop cleanly: the episodes saved so far are committed first.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import shutil
import signal
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynagrasp_data.collect.recorder import Episode, TaskStore, WriterConfig
from dynagrasp_data.features import CAMERAS, IMAGE_SIZE, STATE_DIM

COLLECT_SEEDS = range(0, 900_000)
VALIDATION_SEEDS = range(900_000, 1_000_000)
EVAL_SEEDS = range(1_000_000, 2_000_000)
SEED_RANGES = {
    "collection": [COLLECT_SEEDS.start, COLLECT_SEEDS.stop],
    "validation": [VALIDATION_SEEDS.start, VALIDATION_SEEDS.stop],
    "evaluation": [EVAL_SEEDS.start, EVAL_SEEDS.stop],
}
SOURCES = ("scripted", "teleop", "recovery")
#: A velocity change of the target larger than this fraction of its speed (floor 0.03 m/s) is an "event"
#: (rebound off an obstacle, a hit by another object); events closer than REBOUND_GAP steps are one.
REBOUND_FRACTION = 0.3
REBOUND_GAP = 5


# ---------------------------------------------------------------------------------------------- one episode
class TargetEvents:
    """Per target: rebounds (large velocity changes) before the robot first touches it, and that step."""

    def __init__(self, env, info: dict):
        m = env.model
        joint = int(np.flatnonzero(m.jnt_qposadr == env.ids.arm_qpos[0])[0])
        robot_root = m.body_rootid[m.jnt_bodyid[joint]]
        self._robot_geoms = np.flatnonzero(m.body_rootid[m.geom_bodyid] == robot_root)
        self._env = env
        self.targets = [i for i, o in enumerate(info["objects"]) if o["is_target"]]
        self.rebounds = [0] * len(self.targets)
        self.contact_step: list[int | None] = [None] * len(self.targets)
        self._last_event = [-REBOUND_GAP] * len(self.targets)
        self._v = [np.asarray(info["objects"][i]["linvel"][:2]) for i in self.targets]

    def update(self, info: dict, step: int) -> None:
        data, ids = self._env.data, self._env.ids
        pairs = np.array([data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]]) if data.ncon else None
        for k, i in enumerate(self.targets):
            if self.contact_step[k] is not None:
                continue
            if pairs is not None:
                g = ids.object_geoms[i]
                other = np.concatenate([pairs[1][pairs[0] == g], pairs[0][pairs[1] == g]])
                if np.isin(other, self._robot_geoms).any():
                    self.contact_step[k] = step
                    continue
            v = np.asarray(info["objects"][i]["linvel"][:2])
            if np.linalg.norm(v - self._v[k]) > REBOUND_FRACTION * max(float(np.linalg.norm(self._v[k])), 0.03):
                if step - self._last_event[k] >= REBOUND_GAP:
                    self.rebounds[k] += 1
                self._last_event[k] = step
            self._v[k] = v

    def meta(self, episode) -> dict[str, Any]:
        steps = [s for s in self.contact_step if s is not None]
        return {
            "target_speeds": [round(float(episode.objects[i].speed), 5) for i in self.targets],
            "rebounds_before_contact": list(self.rebounds),
            "first_contact_step": min(steps) if steps else None,
        }


def run_episode(
    env, policy, seed: int, source: str = "scripted", keep_failed: bool = False, spool: Path | None = None
) -> Episode:
    """Run ``policy`` on ``env`` from ``seed`` until success or the step limit; record every frame.

    The action is cast to float32 *before* it is applied, so the recorded actions replayed open-loop from the
    same seed reproduce the episode exactly. Arrays are dropped from failed episodes unless ``keep_failed``.
    With ``spool`` (a directory), frames are rendered straight into raw files there (``ep.spool``, cut to the
    episode's length; deleted for a failed episode) instead of ``ep.images``.
    """
    obs, info = env.reset(seed=seed)
    policy.reset(obs, info)
    events = TargetEvents(env, info)
    cap = env.max_steps
    shape = (cap, IMAGE_SIZE, IMAGE_SIZE, 3)
    if spool is not None:
        paths = {cam: Path(spool) / f"{env.spec_task.name}-{seed}-{cam}.u8" for cam in CAMERAS}
        images = {cam: np.memmap(paths[cam], dtype=np.uint8, mode="w+", shape=shape) for cam in CAMERAS}
    else:
        images = {cam: np.empty(shape, np.uint8) for cam in CAMERAS}
    state = np.empty((cap, STATE_DIM), np.float32)
    action = np.empty((cap, 7), np.float32)
    instruction = info["instruction"]
    n = 0
    while True:
        a = np.asarray(policy.act(obs, info), dtype=np.float32)
        for cam in CAMERAS:
            images[cam][n] = obs["pixels"][cam]
        state[n] = obs["agent_pos"]
        action[n] = a
        obs, _, terminated, truncated, info = env.step(a)
        n += 1
        events.update(info, n)
        if terminated or truncated:
            break
    success = bool(info["success"])
    ep = Episode(
        task=env.spec_task.name,
        seed=int(seed),
        success=success,
        steps=n,
        instruction=instruction,
        source=source,
        meta=events.meta(info["episode"]),
    )
    if hasattr(policy, "episode_meta"):  # e.g. a recovery episode's takeover step (dynagrasp_data.eval.recovery)
        ep.meta.update(policy.episode_meta())
        if success and ep.meta.get("expert_from") is not None and ep.meta["expert_from"] >= n:
            success = ep.success = False  # finished before the expert took over: no expert frame to learn from
    keep = success or keep_failed
    if keep:
        ep.state, ep.action = state[:n].copy(), action[:n].copy()
    if spool is not None:
        del images  # unmap before cutting the files to length (or deleting them)
        for path in paths.values():
            if keep:
                os.truncate(path, n * IMAGE_SIZE * IMAGE_SIZE * 3)
            else:
                path.unlink()
        ep.spool = {cam: str(p) for cam, p in paths.items()} if keep else None
    elif keep:  # copies of the first n frames: a view would keep the whole step-limit buffer alive
        ep.images = {cam: images[cam][:n].copy() for cam in CAMERAS}
    return ep


# ---------------------------------------------------------------------------------------------- workers
SPOOL_PREFIX = "dynagrasp-spool-"


def make_spool() -> Path:
    """A fresh directory for frames in transit from workers to the writer (in RAM, /dev/shm, when there is one).

    Spools of runs that died (their pid is gone) are removed first.
    """
    base = Path("/dev/shm") if os.access("/dev/shm", os.W_OK) else Path(tempfile.gettempdir())
    for old in base.glob(SPOOL_PREFIX + "*"):
        try:
            os.kill(int(old.name[len(SPOOL_PREFIX) :].split("-")[0]), 0)
        except ProcessLookupError:
            shutil.rmtree(old, ignore_errors=True)
        except (ValueError, PermissionError):
            pass
    return Path(tempfile.mkdtemp(prefix=f"{SPOOL_PREFIX}{os.getpid()}-", dir=base))


def spool_in(ep: Episode) -> None:
    """Map a spooled episode's frames back (read-only, zero-copy)."""
    if ep.spool:
        shape = (ep.steps, IMAGE_SIZE, IMAGE_SIZE, 3)
        ep.images = {cam: np.memmap(p, dtype=np.uint8, mode="r", shape=shape) for cam, p in ep.spool.items()}


def spool_drop(ep: Episode) -> None:
    ep.images = None
    for p in (ep.spool or {}).values():
        with contextlib.suppress(FileNotFoundError):
            os.unlink(p)
    ep.spool = None


def _worker_main(jobs, results, spool: str, policy_factory=None, source: str = "scripted") -> None:
    """A simulation process: ``(task, seed)`` jobs in, :class:`Episode` results out; ``None`` or EOF ends it.

    Frames go through files in ``spool`` (the pipe would move 100 MB per episode in 64 KB reads, each one
    waiting for the writer process's busy GIL); the message itself is small. ``policy_factory`` (picklable,
    ``env -> policy``) builds each task's policy; None: the task family's scripted expert.
    """
    import faulthandler

    faulthandler.enable()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the parent decides
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.sim.env import make_env

    cache: dict[str, tuple[Any, Any]] = {}
    try:
        while True:
            try:
                job = jobs.recv()
            except EOFError:
                return  # the parent is gone
            if job is None:
                return
            task, seed = job
            try:
                if task not in cache:
                    if len(cache) >= 2:
                        cache.pop(next(iter(cache)))[0].close()
                    env = make_env(task)
                    cache[task] = (env, (policy_factory or make_expert)(env))
                env, expert = cache[task]
                msg = ("episode", run_episode(env, expert, seed, source=source, spool=Path(spool)))
            except Exception:
                msg = ("error", task, seed, traceback.format_exc())
            try:
                results.send(msg)
            except OSError:
                return  # the parent is gone
            if msg[0] == "error":
                return
    finally:
        for env, _ in cache.values():
            env.close()


class WorkerPool:
    """``n`` spawned simulation processes, each with its own job and result pipe.

    The parent keeps only its ends of the pipes, so a worker that dies (even mid-message) shows up as EOF on
    its result pipe instead of a reader blocked forever; a receiver thread moves results into ``inbox`` as
    they arrive, so workers never wait on the writer. Each worker holds at most ``per_worker`` jobs (the one
    it runs and the next), so it never idles while the writer is busy. A worker that dies is replaced and its
    jobs are run again (same seed, same episode), up to ``max_restarts`` times in all.
    """

    def __init__(self, n: int, spool: Path, per_worker: int = 2, max_restarts: int = 3, policy_factory=None,
                 source: str = "scripted"):
        self._ctx = mp.get_context("spawn")
        self.policy_factory, self.source = policy_factory, source
        self.spool = spool
        self.per_worker, self.max_restarts, self.restarts = per_worker, max_restarts, 0
        self.procs: list[Any] = [None] * n
        self.job_conns: list[Any] = [None] * n
        self.assigned: list[list[tuple[str, int]]] = [[] for _ in range(n)]
        self._conns: dict[Any, int] = {}  # result pipe -> worker index
        self._lock = threading.Lock()
        for i in range(n):
            self._spawn(i)
        self.inbox: queue.Queue = queue.Queue()
        self._closing = False
        self._receiver = threading.Thread(target=self._receive, daemon=True)
        self._receiver.start()

    def _spawn(self, i: int) -> None:
        job_r, job_w = self._ctx.Pipe(duplex=False)
        res_r, res_w = self._ctx.Pipe(duplex=False)
        args = (job_r, res_w, str(self.spool), self.policy_factory, self.source)
        p = self._ctx.Process(target=_worker_main, args=args, daemon=True, name=f"sim-{i}")
        p.start()
        job_r.close()
        res_w.close()
        self.procs[i], self.job_conns[i] = p, job_w
        with self._lock:
            self._conns[res_r] = i

    def _receive(self) -> None:
        from multiprocessing.connection import wait

        while not self._closing:
            with self._lock:
                conns = list(self._conns)
            if not conns:
                time.sleep(0.05)
                continue
            for conn in wait(conns, timeout=0.5):
                i = self._conns[conn]
                try:
                    self.inbox.put((i, conn.recv()))
                except (EOFError, OSError):
                    with self._lock:
                        del self._conns[conn]
                    conn.close()
                    self.procs[i].join(timeout=5)
                    self.inbox.put((i, ("died", self.procs[i].exitcode)))

    @property
    def free_slots(self) -> int:
        return sum(self.per_worker - len(a) for a in self.assigned)

    def submit(self, task: str, seed: int) -> None:
        i = min(range(len(self.assigned)), key=lambda k: len(self.assigned[k]))
        self.assigned[i].append((task, seed))
        self.job_conns[i].send((task, seed))

    def get(self, timeout: float):
        """The next message (``("episode", Episode)`` or ``("error", task, seed, traceback)``), or None."""
        try:
            i, msg = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        if msg[0] == "died":
            if self._closing:
                return None
            name, code = self.procs[i].name, msg[1]
            if self.restarts >= self.max_restarts:
                raise RuntimeError(f"simulation worker {name} died (exit code {code}); {self.restarts} restarts already")
            self.restarts += 1
            self.job_conns[i].close()
            self._spawn(i)
            for job in self.assigned[i]:
                self.job_conns[i].send(job)
            return None
        if msg[0] == "episode":
            self.assigned[i].remove((msg[1].task, msg[1].seed))
        return msg

    def close(self) -> None:
        self._closing = True
        for c in self.job_conns:
            with contextlib.suppress(OSError):
                c.send(None)
        deadline = time.monotonic() + 5.0
        for p in self.procs:
            p.join(timeout=max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.terminate()
                p.join(timeout=5.0)
        self._receiver.join(timeout=5.0)
        with self._lock:
            conns = list(self._conns)
        for c in self.job_conns + conns:
            c.close()


# ---------------------------------------------------------------------------------------------- the job
@dataclass
class CollectConfig:
    """One ``dynagrasp collect`` run; the CLI maps its flags onto these fields one to one."""

    tasks: list[str]
    episodes: int = 50
    root: Path = Path("data/dynagrasp")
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


def collect(cfg: CollectConfig, progress=None, key_source=None) -> CollectReport:
    """Run the collection ``cfg`` describes; returns what was done. ``progress``: a :class:`RichProgress` or None.

    ``key_source`` (teleop only): ``env -> key-event source``, called once per task with the env the loop
    drives; default :class:`~dynagrasp_data.collect.teleop.ViewerKeys` (MuJoCo's viewer on that env).
    """
    progress = progress or NullProgress()
    with _root_lock(cfg.root):
        return _collect(cfg, progress, key_source)


class RootBusyError(RuntimeError):
    """Another collection holds the root."""


@contextlib.contextmanager
def _root_lock(root: Path):
    """One collection per root at a time (an advisory ``flock`` on ``<root>/.collect.lock``, freed on death)."""
    import fcntl

    from dynagrasp_data.collect.recorder import check_root

    check_root(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".collect.lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RootBusyError(f"another dynagrasp collect is writing to {root}; wait for it or stop it") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _collect(cfg: CollectConfig, progress, key_source) -> CollectReport:
    stores = open_stores(cfg)
    plans = [_Plan(s, cfg.episodes, cfg.seed_start) for s in stores]
    report = CollectReport(tasks=[p.result for p in plans])
    t0 = time.monotonic()
    progress.start(plans)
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


def _consume(plan: _Plan, ep: Episode, cfg: CollectConfig, progress) -> None:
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
    progress.update(plan)


def _run_scripted(cfg: CollectConfig, plans: list[_Plan], stop: _StopOnSignal, progress) -> None:
    by_task = {p.store.task: p for p in plans}
    todo = [p for p in plans if not p.done]
    if not todo:
        return
    spool = make_spool()
    pool = WorkerPool(cfg.workers, spool, policy_factory=cfg.recovery, source=cfg.source)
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
                pool.submit(plan.store.task, plan.take_seed())
                progress.dispatched(plan)
            msg = pool.get(timeout=0.5)
            if msg is None:
                continue
            if msg[0] == "error":
                _, task, seed, tb = msg
                raise RuntimeError(f"simulation of {task} seed {seed} failed in a worker:\n{tb}")
            ep: Episode = msg[1]
            plan = by_task[ep.task]
            plan.in_flight.discard(ep.seed)
            plan.result.steps += ep.steps
            progress.steps(plan, ep.steps)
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
                        _consume(cur, ep, cfg, progress)
                    finally:
                        spool_drop(ep)
                    cur.next_write += 1
                if not cur.done:
                    break
                w += 1
    finally:
        pool.close()
        shutil.rmtree(spool, ignore_errors=True)


def _run_teleop(cfg: CollectConfig, plans: list[_Plan], stop: _StopOnSignal, progress, key_source) -> None:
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
                progress.steps(plan, ep.steps)
                _consume(plan, ep, cfg, progress)
                plan.next_write = plan.next_seed
        finally:
            if hasattr(source, "close"):
                source.close()
            env.close()
        if stop.requested:
            return


# ---------------------------------------------------------------------------------------------- progress
class NullProgress:
    def start(self, plans) -> None: ...
    def dispatched(self, plan) -> None: ...  # an attempt of ``plan``'s task was handed to a worker
    def steps(self, plan, n: int) -> None: ...
    def update(self, plan) -> None: ...
    def stop(self) -> None: ...


class RichProgress(NullProgress):
    """A rich progress display: one bar per task and a total, with successes / attempts, steps/s and ETA."""

    def __init__(self, console=None):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.progress = Progress(
            TextColumn("[bold]{task.description:>14}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("ok {task.fields[ok]}/{task.fields[att]}"),
            TextColumn("{task.fields[sps]:>6.0f} steps/s"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=console,
        )
        self._ids: dict[str, Any] = {}
        self._t0 = time.monotonic()
        self._steps = 0
        # A task's clock (its bar's elapsed time, ETA and steps/s) starts when its first attempt is handed to a
        # worker, not when the run does: tasks run one after another, so timing them from the run's start made
        # later tasks look ever slower. Where no dispatch is reported (teleop), its first finished attempt starts it.
        self._task_t0: dict[str, float] = {}
        self._task_t1: dict[str, float] = {}  # when a task finished

    def start(self, plans) -> None:
        self._t0 = time.monotonic()
        for p in plans:
            self._ids[p.store.task] = self.progress.add_task(
                p.store.task, total=p.target, completed=min(p.target, len(p.store.episodes)), ok=0, att=0, sps=0.0,
                start=False,
            )
        already = sum(min(p.target, len(p.store.episodes)) for p in plans)
        self._total = self.progress.add_task("all", total=sum(p.target for p in plans), completed=already, ok=0, att=0, sps=0.0)
        self._plans = plans
        self.progress.start()

    def dispatched(self, plan) -> None:
        self._start_clock(plan.store.task)

    def _start_clock(self, task: str) -> None:
        if task not in self._task_t0:
            self._task_t0[task] = time.monotonic()
            self.progress.start_task(self._ids[task])

    def steps(self, plan, n: int) -> None:
        self._steps += n
        self.update(plan)

    def update(self, plan) -> None:
        r = plan.result
        task = plan.store.task
        self._start_clock(task)
        self.progress.update(
            self._ids[task],
            completed=min(plan.target, len(plan.store.episodes)),
            ok=r.attempts - r.failures,
            att=r.attempts,
            sps=self.task_rate(plan),
        )
        self._refresh()

    def task_rate(self, plan) -> float:
        """Control steps/s of one task since its work started (0 before it started)."""
        t0 = self._task_t0.get(plan.store.task)
        if t0 is None:
            return 0.0
        if len(plan.store.episodes) >= plan.target:  # finished: its rate stops at its last attempt
            self._task_t1.setdefault(plan.store.task, time.monotonic())
        t1 = self._task_t1.get(plan.store.task, time.monotonic())
        return plan.result.steps / max(1e-9, t1 - t0)

    def _refresh(self) -> None:
        sps = self._steps / max(1e-9, time.monotonic() - self._t0)
        ok = sum(p.result.attempts - p.result.failures for p in self._plans)
        att = sum(p.result.attempts for p in self._plans)
        done = sum(min(p.target, len(p.store.episodes)) for p in self._plans)
        self.progress.update(self._total, completed=done, ok=ok, att=att, sps=sps)

    def stop(self) -> None:
        self.progress.stop()
