"""The DynaGrasp-32 task registry.

Each task is a function in the module of its family that returns a :class:`TaskSpec`; ``@task`` registers it
once under ``<family>-<index>`` and keeps its docstring (Description / Randomizations / Success) as ``spec.doc``.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
from collections.abc import Callable

from dynagrasp_data.registry import Registry, UnknownNameError
from dynagrasp_data.sim.tasks.spec import FAMILIES, TaskSpec

TASKS: Registry[TaskSpec] = Registry("task")


def task(fn: Callable[[], TaskSpec]) -> Callable[[], TaskSpec]:
    """Register the spec ``fn`` returns, with ``fn``'s docstring as its documentation."""
    spec = fn()
    doc = inspect.cleandoc(fn.__doc__ or "")
    for section in ("Description:", "Randomizations:", "Success:"):
        if section not in doc:
            raise ValueError(f"task {spec.name}: docstring lacks a '{section}' section")
    object.__setattr__(spec, "doc", doc)
    TASKS.add(spec.name, spec)
    return fn


def _load_families() -> None:
    # Importing the family modules runs their @task decorators, in the paper's order.
    for family in FAMILIES:
        importlib.import_module(f"dynagrasp_data.sim.tasks.{family}")


def get_task(name: str) -> TaskSpec:
    """The spec registered as ``name`` (e.g. ``"obstacle-2"``); ``UnknownNameError`` suggests near names."""
    return TASKS.get(name)


def task_names() -> list[str]:
    order = {f: i for i, f in enumerate(FAMILIES)}
    return sorted(TASKS.names(), key=lambda n: (order[n.rsplit("-", 1)[0]], int(n.rsplit("-", 1)[1])))


def select_tasks(selector: str) -> list[str]:
    """``all``, a family name (``speed``), a task name (``speed-3``) or a comma-separated list of those."""
    out: list[str] = []
    for part in (p.strip() for p in selector.split(",")):
        if part == "all":
            out += task_names()
        elif part in FAMILIES:
            out += [n for n in task_names() if n.rsplit("-", 1)[0] == part]
        else:
            if part not in TASKS:
                try:
                    TASKS.get(part)
                except UnknownNameError as e:
                    groups = difflib.get_close_matches(part, [*FAMILIES, "all"], n=1, cutoff=0.5)
                    raise UnknownNameError("task", part, groups + e.suggestions, TASKS.names()) from None
            out.append(part)
    return list(dict.fromkeys(out))


_load_families()

__all__ = ["TASKS", "TaskSpec", "UnknownNameError", "get_task", "select_tasks", "task", "task_names"]
