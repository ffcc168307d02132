"""How a collection run reports progress: the protocol (:class:`NullProgress`, what the runner calls) and the
terminal display of ``dynagrasp collect`` (:class:`RichProgress`)."""

from __future__ import annotations

import time
from typing import Any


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
