"""The spawned episode processes of ``collect`` and ``eval``: one pool (:class:`WorkerPool`) that respawns a worker
that dies and reruns its jobs, and, for collection, frames in transit through a spool in RAM.

A worker is a function ``target(jobs, results, *args)`` run in a spawned process: it receives jobs on ``jobs`` (a
pipe; ``None`` or EOF ends it) and sends ``("done", job, payload)`` or ``("error", job, traceback)`` on ``results``
(after an error it returns). Jobs are small picklable values compared by equality (collection: ``(task, seed)``;
evaluation: a :class:`~dynagrasp_data.eval.job.Job`), the payload whatever the job made."""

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
from pathlib import Path
from typing import Any

import numpy as np

from dynagrasp_data.collect.recorder import Episode
from dynagrasp_data.collect.rollout import run_episode
from dynagrasp_data.features import IMAGE_SIZE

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


def collect_worker(jobs, results, spool: str, policy_factory=None, source: str = "scripted") -> None:
    """A collection process: ``(task, seed)`` jobs in, ``("done", job, Episode)`` out; ``None`` or EOF ends it.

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
                msg = ("done", job, run_episode(env, expert, seed, source=source, spool=Path(spool)))
            except Exception:
                msg = ("error", job, traceback.format_exc())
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
    """``n`` spawned processes running ``target(jobs, results, *args)``, each with its own job and result pipe.

    The parent keeps only its ends of the pipes, so a worker that dies (even mid-message) shows up as EOF on
    its result pipe instead of a reader blocked forever; a receiver thread moves results into ``inbox`` as
    they arrive, so workers never wait on the writer. Each worker holds at most ``per_worker`` jobs (the one
    it runs and the next), so it never idles while the writer is busy. A worker that dies is replaced and its
    jobs are run again (same seed, same episode), up to ``max_restarts`` times in all.
    """

    def __init__(self, n: int, target, args: tuple = (), per_worker: int = 2, max_restarts: int = 3,
                 name: str = "worker"):
        self._ctx = mp.get_context("spawn")
        self.target, self.args, self.name = target, tuple(args), name
        self.per_worker, self.max_restarts, self.restarts = per_worker, max_restarts, 0
        self.procs: list[Any] = [None] * n
        self.job_conns: list[Any] = [None] * n
        self.assigned: list[list[Any]] = [[] for _ in range(n)]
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
        p = self._ctx.Process(target=self.target, args=(job_r, res_w, *self.args), daemon=True, name=f"{self.name}-{i}")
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

    def submit(self, job: Any) -> None:
        i = min(range(len(self.assigned)), key=lambda k: len(self.assigned[k]))
        self.assigned[i].append(job)
        self.job_conns[i].send(job)

    def get(self, timeout: float):
        """The next message (``("done", job, payload)`` or ``("error", job, traceback)``), or None (nothing yet, or a
        worker that died was replaced and its jobs handed to the new one)."""
        try:
            i, msg = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        if msg[0] == "died":
            if self._closing:
                return None
            name, code = self.procs[i].name, msg[1]
            if self.restarts >= self.max_restarts:
                raise RuntimeError(f"worker {name} died (exit code {code}); {self.restarts} restarts already")
            self.restarts += 1
            self.job_conns[i].close()
            self._spawn(i)
            for job in self.assigned[i]:
                self.job_conns[i].send(job)
            return None
        if msg[0] == "done":
            self.assigned[i].remove(msg[1])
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
