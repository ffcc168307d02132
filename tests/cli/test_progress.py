"""The terminal displays of the progress protocol (``cli/progress.py``), driven by hand-made events."""

import os

import pytest
from rich.console import Console

from cli import progress as display


def _quiet() -> Console:
    return Console(file=open(os.devnull, "w"))


def test_collect_bars_time_each_task_from_its_own_start(monkeypatch):
    """A task that starts late is timed from when its work started, not from the run's start."""
    clock = [100.0]
    monkeypatch.setattr(display.time, "monotonic", lambda: clock[0])
    bars = display.CollectBars(console=_quiet())
    tasks = [{"task": t, "saved": 0, "target": 2, "attempts": 0, "failures": 0, "steps": 0} for t in ("a", "b")]
    bars({"event": "start", "job": "collect", "total": 4, "done": 0, "tasks": tasks})
    try:
        assert bars.task_rate("b") == 0.0  # not started
        for t in ("a", "b"):  # task a runs 100 -> 110 s, then task b 110 -> 115 s, 100 steps each
            bars({"event": "dispatched", "task": t})
            clock[0] += 5 if t == "b" else 10
            bars({"event": "task", "task": t, "saved": 1, "target": 2, "attempts": 1, "failures": 0, "steps": 100})
        assert bars.task_rate("a") == pytest.approx(100 / 15)  # a's clock still runs: 15 s since it began
        assert bars.task_rate("b") == pytest.approx(100 / 5)  # b began when its first attempt was dispatched
        assert bars.progress.tasks[bars._ids["b"]].started
        bars({"event": "task", "task": "b", "saved": 2, "target": 2, "attempts": 1, "failures": 0, "steps": 100})
        clock[0] += 60  # b finished at 115 s: its rate no longer decays
        assert bars.task_rate("b") == pytest.approx(100 / 5)
        total = bars.progress.tasks[bars._total]
        assert total.completed == 3 and total.fields["att"] == 2
    finally:
        bars({"event": "stop", "done": 3, "total": 4})


def test_rich_bar_counts_only_this_runs_units_in_its_rate(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(display.time, "perf_counter", lambda: clock[0])
    with display.RichBar(_quiet(), "cache x", "frames", note=True) as bar:
        bar({"event": "start", "job": "cache-chunks", "total": 1000, "done": 600})  # 600 resumed
        clock[0] = 2.0
        bar({"event": "advance", "done": 800, "total": 1000})
        bar({"event": "an-unknown-kind"})  # ignored
        bar.note("val 0.1")
        task = bar.progress.tasks[bar._id]
        assert task.completed == 800 and task.fields["rate"] == pytest.approx(100.0) and task.fields["note"] == "val 0.1"
