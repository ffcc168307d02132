"""The recorded datasets as every later stage refers to them: repo ids, the sidecar, fingerprints, references.

A DynaGrasp dataset is a LeRobot dataset per task under a collection root (``<root>/<task>/``, repo id
``dynagrasp/<task>``), written by ``dynagrasp collect`` with our sidecar ``meta/dynagrasp.json`` beside lerobot's
metadata (per-episode seeds and sources; :mod:`dynagrasp_data.collect.recorder` documents its schema). The chunk
store, the frame cache and DynaWM's training runs record each source dataset as a :class:`DatasetRef`: its name,
where it was, and a :func:`dataset_fingerprint` of its content, so a store made from other data is refused.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO_PREFIX = "dynagrasp"
SIDECAR = "meta/dynagrasp.json"


def repo_id(task: str) -> str:
    """The LeRobot repo id of a task's dataset (``dynagrasp/<task>``)."""
    return f"{REPO_PREFIX}/{task}"


@dataclass(frozen=True)
class DatasetRef:
    """One source dataset as the stores record it."""

    name: str
    root: str
    fingerprint: str
    episode_lengths: tuple[int, ...]

    @property
    def frames(self) -> int:
        return int(sum(self.episode_lengths))

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "root": self.root, "fingerprint": self.fingerprint,
                "episodes": len(self.episode_lengths), "frames": self.frames}


def dataset_fingerprint(root: Path) -> str:
    """sha256 of a dataset's metadata files and the names and sizes of its data and video files."""
    h = hashlib.sha256()
    for f in sorted(p for p in Path(root).rglob("*") if p.is_file() and "dynagrasp_journal" not in p.parts):
        rel = f.relative_to(root).as_posix()
        h.update(rel.encode())
        if rel.startswith("meta/") and f.suffix in (".json", ".parquet", ".jsonl"):
            h.update(f.read_bytes())
        else:
            h.update(str(f.stat().st_size).encode())
    return h.hexdigest()


def dataset_refs(root: Path, tasks: list[str]) -> list[DatasetRef]:
    """The task datasets under ``root``, each checked first (:func:`dynagrasp_data.verify.check_dataset` without
    opening the videos): a damaged one raises :class:`~dynagrasp_data.verify.DamagedError` naming the file."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from dynagrasp_data.verify import check_dataset, raise_if

    refs = []
    for t in tasks:
        d = Path(root) / t
        if not (d / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"no dataset for task {t!r} at {d}; collect it with `dynagrasp collect --task {t}`")
        raise_if(check_dataset(d, open_videos=False))
        meta = LeRobotDatasetMetadata(repo_id(t), root=d)
        if meta.total_episodes == 0 or meta.episodes is None:  # a collection stopped before its first episode
            raise FileNotFoundError(f"the dataset for task {t!r} at {d} has no episodes yet; collect them with "
                                    f"`dynagrasp collect --task {t} --root {root}`")
        lengths = tuple(int(x) for x in meta.episodes["length"])
        refs.append(DatasetRef(t, str(d.resolve()), dataset_fingerprint(d), lengths))
    return refs


def sidecar(root: Path) -> dict[str, Any]:
    """A dataset's sidecar record (``meta/dynagrasp.json``)."""
    return json.loads((Path(root) / SIDECAR).read_text())


def episode_seeds(root: Path) -> list[int]:
    """The seed each episode of a dataset was collected from, in episode order."""
    return [int(e["seed"]) for e in sidecar(root)["episodes"]]
