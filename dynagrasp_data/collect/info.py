"""Summary of a collection root (``dynagrasp info``): per task, per family, totals, and the paper's totals.

Read-only and metadata-only (``meta/info.json`` and our sidecar; no video is opened), so it is instant on the
full DynaGrasp-1600 and safe while a collection is running.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dynagrasp_data.collect.recorder import dataset_dirs, episode_summary

#: DynaGrasp-1600 as the paper reports it: 32 tasks x 50 trajectories, ~510K steps, ~1.53M images (3 cameras).
PAPER_TOTALS = {"tasks": 32, "episodes": 1600, "frames": 510_000, "images": 1_530_000}


def summarize(root: str | Path) -> dict[str, Any]:
    """``{"tasks": [row...], "families": {family: totals}, "total": totals}`` plus ``"paper"`` when all 32 tasks
    of DynaGrasp-32 have a dataset under ``root``. A row: task, family, episodes, frames, images, instructions
    (distinct), failed (recorded failed attempts), bytes, vcodec, note."""
    from dynagrasp_data.sim.tasks import task_names

    rows = []
    busy = collecting(Path(root))
    for d in dataset_dirs(Path(root)):
        r = episode_summary(d)
        notes = []
        if not r["ours"]:
            notes.append("not written by dynagrasp collect")
        if r["interrupted"]:
            notes.append("being written" if busy else "interrupted session: run collect again to repair")
        r["note"] = "; ".join(notes)
        rows.append(r)
    order = {n: i for i, n in enumerate(task_names())}
    rows.sort(key=lambda r: (order.get(r["task"], len(order)), r["task"]))
    keys = ("episodes", "frames", "images", "bytes")
    families: dict[str, dict[str, int]] = {}
    for r in rows:
        f = families.setdefault(r["family"], {"tasks": 0, **dict.fromkeys(keys, 0)})
        f["tasks"] += 1
        for k in keys:
            f[k] += r[k]
    total = {"tasks": len(rows), **{k: sum(r[k] for r in rows) for k in keys}}
    out: dict[str, Any] = {"root": str(root), "collecting": busy, "tasks": rows, "families": families, "total": total}
    if set(task_names()) <= {r["task"] for r in rows}:
        out["paper"] = dict(PAPER_TOTALS)
    return out


def collecting(root: Path) -> bool:
    """Whether a ``dynagrasp collect`` holds ``root`` now (its lock file is locked)."""
    import fcntl

    lock = root / ".collect.lock"
    if not lock.is_file():
        return False
    with open(lock) as f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False
