"""The terminal display of the progress protocol (:mod:`dynagrasp_data.progress`): one rich bar any job can drive."""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class RichBar:
    """``on_event`` for any job: a bar of done / total from ``start`` / ``advance``, with the rate of the units this
    run did (resumed ones excluded) and an ETA. ``note`` is a text column the caller fills with :meth:`note`; the
    job's own event kinds are left to the caller (see ``cli/train.py``)."""

    def __init__(self, console: Console, label: str, unit: str, note: bool = False):
        self.unit = unit
        columns = [TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[rate]:.1f} " + unit + "/s")]
        if note:
            columns.append(TextColumn("{task.fields[note]}"))
        self.progress = Progress(*columns, TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                                 transient=False)
        self.console = self.progress.console
        self._id = None
        self._t0 = 0.0
        self._done0 = 0

    def __enter__(self) -> RichBar:
        self.progress.start()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.stop()

    def __call__(self, event: dict) -> None:
        kind = event["event"]
        if kind == "start":
            self._t0, self._done0 = time.perf_counter(), event["done"]
            self._id = self.progress.add_task("", total=event["total"], completed=event["done"], rate=0.0, note="")
        elif kind in ("advance", "stop") and self._id is not None:
            dt = time.perf_counter() - self._t0
            rate = (event["done"] - self._done0) / dt if dt > 0 else 0.0
            self.progress.update(self._id, completed=event["done"], total=event["total"], rate=rate)

    def note(self, text: str) -> None:
        if self._id is not None:
            self.progress.update(self._id, note=text)


class CollectBars:
    """The display of ``collect``'s progress events: one bar per task and a total, with successes / attempts, control
    steps/s and ETA.

    A task's clock (its bar's elapsed time, ETA and steps/s) starts when its first attempt is handed to a worker, not
    when the run does: tasks run one after another, so timing them from the run's start made later tasks look ever
    slower. Where no dispatch is reported (teleop), its first reported attempt starts it."""

    def __init__(self, console: Console | None = None):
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
        self._ids: dict[str, object] = {}
        self._tasks: dict[str, dict] = {}  # the last ``task`` event of each task
        self._t0 = time.monotonic()
        self._task_t0: dict[str, float] = {}
        self._task_t1: dict[str, float] = {}  # when a task finished

    def __call__(self, event: dict) -> None:
        kind = event["event"]
        if kind == "start":
            self._t0 = time.monotonic()
            for t in event["tasks"]:
                self._tasks[t["task"]] = t
                self._ids[t["task"]] = self.progress.add_task(t["task"], total=t["target"], completed=t["saved"],
                                                              ok=0, att=0, sps=0.0, start=False)
            self._total = self.progress.add_task("all", total=event["total"], completed=event["done"], ok=0, att=0,
                                                 sps=0.0)
            self.progress.start()
        elif kind == "dispatched":
            self._start_clock(event["task"])
        elif kind == "task":
            self._update(event)
        elif kind == "stop":
            self.progress.stop()

    def _start_clock(self, task: str) -> None:
        if task not in self._task_t0:
            self._task_t0[task] = time.monotonic()
            self.progress.start_task(self._ids[task])

    def _update(self, t: dict) -> None:
        task = t["task"]
        self._tasks[task] = t
        self._start_clock(task)
        ok = lambda r: r.get("attempts", 0) - r.get("failures", 0)  # noqa: E731
        self.progress.update(self._ids[task], completed=t["saved"], ok=ok(t), att=t["attempts"],
                             sps=self.task_rate(task))
        tasks = self._tasks.values()
        steps = sum(r.get("steps", 0) for r in tasks)
        self.progress.update(self._total, completed=sum(r["saved"] for r in tasks), ok=sum(ok(r) for r in tasks),
                             att=sum(r.get("attempts", 0) for r in tasks),
                             sps=steps / max(1e-9, time.monotonic() - self._t0))

    def task_rate(self, task: str) -> float:
        """Control steps/s of one task since its work started (0 before it started)."""
        t0 = self._task_t0.get(task)
        if t0 is None:
            return 0.0
        t = self._tasks[task]
        if t["saved"] >= t["target"]:  # finished: its rate stops at its last attempt
            self._task_t1.setdefault(task, time.monotonic())
        t1 = self._task_t1.get(task, time.monotonic())
        return t.get("steps", 0) / max(1e-9, t1 - t0)
