"""Lay out a dataset that LeRobot's edit tools wrote as a collection root: one dataset per task, each with our sidecar.

``lerobot-edit-dataset`` (merge, split, delete_episodes) copies every data column of a DynaGrasp dataset but writes
its own metadata, so its output has no ``meta/dynagrasp.json``, and a merge of several tasks is one dataset where the
jobs read one per task (``<root>/<task>``). The per-episode columns (:data:`~dynagrasp_data.features.EPISODE_COLUMNS`)
say which task, seed and source each episode is; :func:`split_tasks` splits the dataset by task with lerobot's own
``split_dataset`` and writes each part's sidecar (episode records, seed ranges, content manifest) from them, so the
result is what ``dynagrasp collect`` writes: every command reads it, and ``collect`` appends to it.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

from dynagrasp_data.collect.recorder import FORMAT_VERSION, DatasetError, check_root
from dynagrasp_data.datasets import (
    SIDECAR,
    content_manifest,
    episode_columns,
    episode_records,
    repo_id,
    task_of_code,
)
from dynagrasp_data.features import EPISODE_TASK, OBS_IMAGES
from dynagrasp_data.files import fsync_dir, write_json
from dynagrasp_data.seeds import SEED_RANGES


def split_tasks(dataset: str | Path, root: str | Path) -> dict[str, Path]:
    """Write the episodes of ``dataset`` as one dataset per task under ``root`` (``<root>/<task>``, episodes in their
    order in ``dataset``), each with its sidecar; returns {task: its dataset}. Refuses (:class:`DatasetError`) a
    dataset without the per-episode columns and a ``root`` that already holds one of its tasks; nothing appears
    under ``root`` until every part is written (they are built in a hidden folder there and moved into place)."""
    import json

    from lerobot.datasets.dataset_tools import split_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.sim.tasks import get_task

    ds, root = Path(dataset), Path(root)
    if not (ds / "meta" / "info.json").is_file():
        raise DatasetError(f"{ds} is not a LeRobot dataset (no meta/info.json)")
    cols = episode_columns(ds)
    if cols is None:
        raise DatasetError(f"{ds} has no dynagrasp.* columns (collected by an older dynagrasp), so its episodes' tasks "
                           "and seeds are unknown; re-collect it with `dynagrasp collect`")
    if not len(cols["length"]):
        raise DatasetError(f"{ds} has no episodes")
    check_root(root)
    by_task: dict[str, list[int]] = {}
    for i, code in enumerate(cols[EPISODE_TASK][:, 0]):
        by_task.setdefault(task_of_code(code), []).append(i)
    taken = [str(root / t) for t in by_task if (root / t).exists()]
    if taken:
        raise DatasetError(f"{', '.join(taken)} already exist; pick another --root or move them away")
    codec = json.loads((ds / "meta" / "info.json").read_text())["features"][OBS_IMAGES["front"]].get("info", {})
    vcodec = "h264" if codec.get("video.codec") == "h264" else "av1"
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".split-tasks-{uuid.uuid4().hex[:8]}"
    try:
        source = LeRobotDataset(repo_id(next(iter(by_task))), root=ds)
        _locate_episode_rows(source)
        split_dataset(source, splits=by_task, output_dir=tmp)
        for task in by_task:
            part = tmp / task
            records = episode_records(part)
            for r in records:
                r.pop("task", None)
            write_json(part / SIDECAR, {
                "format": FORMAT_VERSION, "task": task, "family": get_task(task).family, "repo_id": repo_id(task),
                "vcodec": vcodec, "seed_ranges": SEED_RANGES, "session": None, "episodes": records, "failed": [],
                "content": content_manifest(part),
            }, indent=1)
        for task in by_task:
            os.replace(tmp / task, root / task)
        fsync_dir(root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {t: root / t for t in by_task}


def _locate_episode_rows(dataset) -> None:
    """Point each episode of ``dataset`` (a LeRobotDataset) at the episodes-table file its row is in. LeRobot's merge
    (0.6.1) packs the sources' episode rows into new files but keeps each row's ``meta/episodes/file_index`` as it
    was in its source, so its own split, which reads an episode's statistics from that file, cannot find them."""
    import pyarrow.parquet as pq

    where: dict[int, tuple[int, int]] = {}
    for f in sorted((Path(dataset.root) / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        at = (int(f.parent.name.split("-")[1]), int(f.stem.split("-")[1]))
        for i in pq.read_table(f, columns=["episode_index"])["episode_index"].to_pylist():
            where[int(i)] = at
    eps = dataset.meta.episodes
    keys = ("meta/episodes/chunk_index", "meta/episodes/file_index")
    located = [[where[int(i)][k] for i in eps["episode_index"]] for k in (0, 1)]
    if all(list(eps[key]) == col for key, col in zip(keys, located, strict=True)):
        return
    eps = eps.remove_columns(list(keys))
    for key, col in zip(keys, located, strict=True):
        eps = eps.add_column(key, col)
    dataset.meta.episodes = eps
