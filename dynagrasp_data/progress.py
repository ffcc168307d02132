"""One progress protocol for every long job: the job reports events to a callable, a display draws them.

A job takes ``on_event: Callable[[dict], None] | None`` and calls it with plain dicts whose ``"event"`` key names the
kind. Every job (:func:`~dynagrasp_data.collect.runner.collect`, :func:`~dynagrasp_data.cache.job.run_cache`,
:func:`~dynagrasp_data.stores.frames.run_cache_frames`, :meth:`~dynagrasp_data.model.train.TrainJob.run`,
:func:`~dynagrasp_data.eval.job.run_eval`) emits, in this order:

- ``{"event": "start", "job": name, "total": N, "done": d, ...}`` once, before any work: ``total`` units of work
  (episodes, chunks, frames, optimizer steps), ``d`` of them done by an earlier run this one resumes, and the job's
  context (what a display needs to label itself);
- ``{"event": "advance", "done": d, "total": N}`` whenever units were done (``d`` counts the resumed ones);
- ``{"event": "stop", "done": d, "total": N}`` once, at the end, also when the job is interrupted or fails;

and, between start and stop, kinds of its own, documented with the job (collect: ``dispatched``, ``task``; train:
``train``, ``val``, ``checkpoint``, ``closed_loop``; eval: ``episode``). A display ignores kinds it does not know, so
one generic display (a bar from start/advance/stop) shows any job. A job that finds nothing to do emits nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

OnEvent = Callable[[dict], None]

BASE_KINDS = ("start", "advance", "stop")


class Reporter:
    """What a job holds to emit the protocol: ``start`` once (entering), ``advance``, its own kinds, ``stop`` once
    (leaving, whatever happened). Without ``on_event`` every call is a no-op."""

    def __init__(self, job: str, on_event: OnEvent | None, total: int, done: int = 0, **context: Any):
        self.job, self.on_event, self.total, self.done = job, on_event, int(total), int(done)
        self.context = context

    def start(self) -> None:
        self.emit("start", job=self.job, total=self.total, done=self.done, **self.context)

    def stop(self) -> None:
        self.emit("stop", done=self.done, total=self.total)

    def __enter__(self) -> Reporter:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def advance(self, done: int | None = None, *, by: int = 0, total: int | None = None) -> None:
        """``done`` units so far (or ``by`` more than before); ``total`` if it changed."""
        self.done = int(done) if done is not None else self.done + by
        if total is not None:
            self.total = int(total)
        self.emit("advance", done=self.done, total=self.total)

    def emit(self, kind: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"event": kind, **fields})
