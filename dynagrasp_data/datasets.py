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
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dynagrasp_data.features import (
    CAMERAS,
    EPISODE_COLUMNS,
    EPISODE_EXPERT_FROM,
    EPISODE_SEED,
    EPISODE_SOURCE,
    EPISODE_SPEEDS,
    EPISODE_TASK,
    FPS,
    OBS_IMAGES,
    SOURCES,
)
from dynagrasp_data.files import file_sha256
from dynagrasp_data.problems import Problem, raise_if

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


#: the sidecar's fields that say how a dataset was written, not what it holds: the last write session's id and the
#: content manifest of its files (whose boundaries depend on when each session was committed)
_WRITE_FIELDS = ("session", "content")


def dataset_fingerprint(root: Path) -> str:
    """sha256 of what a dataset holds, not of how its files are laid out: ``meta/info.json``, the task table, the
    sidecar's records (without :data:`_WRITE_FIELDS`) and every column of every frame row in ``index`` order. Two
    collections of the same seeds give the same fingerprint however their write sessions split the files; any
    changed, added or removed row changes it. The videos enter through their features in ``info.json``: they are
    rendered from these rows, and their bytes are checked by the content manifest (``verify --full``) instead."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    h = hashlib.sha256(b"dynagrasp-dataset-content/2\0")

    def canonical(obj: Any) -> None:
        h.update(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode() + b"\0")

    canonical(json.loads((root / "meta" / "info.json").read_text()))
    tasks = root / "meta" / "tasks.parquet"
    if tasks.is_file():
        canonical(pq.read_table(tasks).to_pylist())
    side = read_sidecar(root)
    if side is not None:
        canonical({k: v for k, v in side.items() if k not in _WRITE_FIELDS})
    files = sorted((root / "data").rglob("*.parquet"))
    if files:
        rows = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
        rows = rows.sort_by("index") if "index" in rows.column_names else rows
        for name in sorted(rows.column_names):
            col = rows.column(name).combine_chunks()
            while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or \
                    pa.types.is_large_list(col.type):
                col = col.flatten()
            h.update(f"{name}:{rows.column(name).type}:{len(col)}\0".encode())
            if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
                canonical(col.to_pylist())
            else:
                h.update(col.to_numpy(zero_copy_only=False).tobytes())
    return h.hexdigest()


def dataset_refs(root: Path, tasks: list[str]) -> list[DatasetRef]:
    """The task datasets under ``root``, each checked first (:func:`check_dataset` without opening the videos): a
    damaged one raises :class:`~dynagrasp_data.problems.DamagedError` naming the file."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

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


def read_sidecar(root: Path) -> dict[str, Any] | None:
    """A dataset's sidecar record (``meta/dynagrasp.json``), None where it has none: the one sidecar reader."""
    p = Path(root) / SIDECAR
    return json.loads(p.read_text()) if p.is_file() else None


#: the files of a dataset its content manifest leaves out: the sidecar that holds it, and collect's journal
_NOT_CONTENT = (SIDECAR, "meta/dynagrasp_journal")



def content_manifest(root: Path) -> dict[str, dict[str, Any]]:
    """{relative path: {"size", "sha256"}} of every file of the dataset at ``root`` but the sidecar and the journal:
    what ``collect`` writes into the sidecar at each commit, and what :func:`check_dataset` checks against."""
    root = Path(root)
    out = {}
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = f.relative_to(root).as_posix()
        if rel == _NOT_CONTENT[0] or rel.startswith(_NOT_CONTENT[1]) or "/." in f"/{rel}" or ".tmp" in rel:
            continue
        out[rel] = {"size": f.stat().st_size, "sha256": file_sha256(f)}
    return out


def _check_content(ds: Path, side: dict, full: bool, fix: str) -> list[Problem]:
    """The files the sidecar's content manifest lists: present at their size (cheap), and with ``full`` their
    sha256. A dataset without a manifest is not checked here."""
    problems = []
    for rel, want in (side.get("content") or {}).items():
        f = ds / rel
        if not f.is_file():
            problems.append(Problem(str(f), "missing (listed in the dataset's content manifest)", fix))
        elif f.stat().st_size != want["size"]:
            problems.append(Problem(str(f), f"{f.stat().st_size} bytes, its manifest says {want['size']}", fix))
        elif full and file_sha256(f) != want["sha256"]:
            problems.append(Problem(str(f), "content differs from its manifest's sha256 (damaged)", fix))
    return problems


def sidecar(root: Path) -> dict[str, Any]:
    """A dataset's sidecar record (``meta/dynagrasp.json``); FileNotFoundError where it has none."""
    side = read_sidecar(root)
    if side is None:
        raise FileNotFoundError(f"{Path(root) / SIDECAR} does not exist")
    return side


def task_code(task: str) -> int:
    """What a dataset's ``dynagrasp.task`` column holds for ``task``: the crc32 of its name (stable whatever order
    the registry lists the tasks in)."""
    return zlib.crc32(task.encode())


def task_of_code(code: int) -> str:
    """The task whose :func:`task_code` is ``code``; ValueError for a code no registered task has."""
    from dynagrasp_data.sim.tasks import task_names

    names = {task_code(n): n for n in task_names()}
    if int(code) not in names:
        raise ValueError(f"task code {int(code)} is no DynaGrasp-32 task's")
    return names[int(code)]


class EpisodeFactsError(FileNotFoundError):
    """A dataset whose episodes' seeds (and sources) are recorded nowhere: no sidecar and no ``dynagrasp.*`` columns."""


def episode_columns(ds: str | Path) -> dict[str, Any] | None:
    """Per episode, in episode order, the values of the dataset's ``dynagrasp.*`` columns
    (:data:`~dynagrasp_data.features.EPISODE_COLUMNS`) and its length: ``{column: array (episodes, width),
    "length": array (episodes,)}``; None where the dataset lacks the columns (collected before they existed)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    ds = Path(ds)
    info = json.loads((ds / "meta" / "info.json").read_text())
    if not all(k in info.get("features", {}) for k in EPISODE_COLUMNS):
        return None
    cols = ["episode_index", "frame_index", *EPISODE_COLUMNS]
    files = sorted((ds / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        return {**{k: np.zeros((0, w)) for k, (_, w) in EPISODE_COLUMNS.items()}, "length": np.zeros(0, np.int64)}
    table = pa.concat_tables([pq.read_table(f, columns=cols) for f in files])
    ep = table["episode_index"].to_numpy()
    first = table["frame_index"].to_numpy() == 0
    order = np.argsort(ep[first], kind="stable")
    out: dict[str, Any] = {}
    for k, (_, width) in EPISODE_COLUMNS.items():
        vals = np.asarray(table[k].to_pylist(), dtype=np.float64 if k == EPISODE_SPEEDS else np.int64)
        out[k] = vals.reshape(len(ep), width)[first][order]
    out["length"] = np.bincount(ep)[np.sort(ep[first])]
    return out


def episode_records(ds: str | Path) -> list[dict[str, Any]]:
    """Per episode of the dataset at ``ds``, in episode order, what the jobs need of it (``seed``, ``source``,
    ``length``, ``expert_from`` where the expert took over late, ``target_speeds``): the sidecar's records, or,
    where the dataset has no sidecar describing its episodes (a LeRobot edit tool wrote it), its ``dynagrasp.*``
    columns. :class:`EpisodeFactsError` where it has neither."""
    ds = Path(ds)
    info = json.loads((ds / "meta" / "info.json").read_text())
    side = read_sidecar(ds)
    if side is not None and len(side.get("episodes", [])) == info.get("total_episodes"):
        return list(side["episodes"])
    cols = episode_columns(ds)
    if cols is None:
        raise EpisodeFactsError(
            f"{ds}: its episodes' seeds are recorded nowhere (no {SIDECAR} describing them, no dynagrasp.* columns: "
            "a LeRobot edit tool drops the sidecar, and datasets collected by an older dynagrasp lack the columns); "
            f"re-collect it with `dynagrasp collect --task <task> --root {ds.parent}` and edit that one")
    instructions = _instructions(ds)
    out = []
    for i in range(len(cols["length"])):
        rec: dict[str, Any] = {
            "episode_index": i, "seed": int(cols[EPISODE_SEED][i, 0]), "length": int(cols["length"][i]),
            "instruction": instructions.get(i),
            "task": task_of_code(cols[EPISODE_TASK][i, 0]), "source": SOURCES[int(cols[EPISODE_SOURCE][i, 0])],
            "target_speeds": [round(float(v), 5) for v in cols[EPISODE_SPEEDS][i] if v >= 0],
        }
        if cols[EPISODE_EXPERT_FROM][i, 0]:
            rec["expert_from"] = int(cols[EPISODE_EXPERT_FROM][i, 0])
        out.append(rec)
    return out


def _instructions(ds: Path) -> dict[int, str]:
    """{episode index: its instruction} from lerobot's episodes table (each episode has one task string)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((ds / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        return {}
    t = pa.concat_tables([pq.read_table(f, columns=["episode_index", "tasks"]) for f in files]).to_pydict()
    return {int(i): (tasks[0] if tasks else None) for i, tasks in zip(t["episode_index"], t["tasks"], strict=True)}


def episode_seeds(root: Path) -> list[int]:
    """The seed each episode of a dataset was collected from, in episode order (:func:`episode_records`)."""
    return [int(e["seed"]) for e in episode_records(root)]


# ---------------------------------------------------------------------------------------------- datasets
def _recollect(ds: Path) -> str:
    return (f"re-collect it: move {ds} away and run `dynagrasp collect --task {ds.name} --root {ds.parent}` "
            "(the seeds are deterministic, so the same episodes come back)")


def check_dataset(ds: str | Path, decode: bool = False, open_videos: bool = True) -> list[Problem]:
    """A LeRobot v3 task dataset as ``dynagrasp collect`` writes it: ``meta/info.json`` (fps, counts), the episodes
    table, every data file's parquet footer and row count, every video file present and non-empty (``open_videos``:
    its header read and its frame count checked; ``decode``: the last frame of each episode decoded
    too), our sidecar's episode count, and every file the sidecar's content manifest lists at its size (``decode``:
    its sha256 too, so a same-length change is found). An empty dataset (no episode yet) is intact."""
    import pyarrow.parquet as pq

    ds = Path(ds)
    fix = _recollect(ds)
    info_path = ds / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError:
        return [Problem(str(info_path), "missing (not a LeRobot dataset)", fix)]
    except (OSError, ValueError) as e:
        return [Problem(str(info_path), f"unreadable ({e})", fix)]
    problems: list[Problem] = []
    if info.get("fps") != FPS:
        problems.append(Problem(str(info_path), f"fps is {info.get('fps')!r}, DynaGrasp-32 records at {FPS}",
                                f"restore fps {FPS} in it, or {fix}"))
    missing = [OBS_IMAGES[c] for c in CAMERAS if OBS_IMAGES[c] not in info.get("features", {})]
    if missing:
        problems.append(Problem(str(info_path), f"features {missing} missing", fix))
    ep_files = sorted((ds / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not ep_files and info.get("total_episodes") == 0:
        return problems
    if not ep_files:
        return problems + [Problem(str(ds / "meta" / "episodes"), "no episodes table", fix)]
    tables = []
    for f in ep_files:
        try:
            tables.append(pq.read_table(f))
        except Exception as e:  # pyarrow raises several types for a damaged file
            problems.append(Problem(str(f), f"unreadable parquet ({type(e).__name__}: {e})", fix))
    if problems:
        return problems
    import pyarrow as pa

    eps = pa.concat_tables(tables, promote_options="default").to_pydict()
    n_eps, lengths = len(eps["episode_index"]), [int(x) for x in eps["length"]]
    if n_eps != info.get("total_episodes") or sum(lengths) != info.get("total_frames"):
        problems.append(Problem(str(info_path), f"says {info.get('total_episodes')} episodes / "
                                f"{info.get('total_frames')} frames, the episodes table {n_eps} / {sum(lengths)}", fix))
    # data files: footer readable, rows as the episodes table says
    rows: dict[Path, int] = {}
    for k in range(n_eps):
        f = ds / info["data_path"].format(chunk_index=eps["data/chunk_index"][k], file_index=eps["data/file_index"][k])
        rows[f] = rows.get(f, 0) + lengths[k]
    for f, want in rows.items():
        if not f.is_file():
            problems.append(Problem(str(f), "missing", fix))
            continue
        try:
            have = pq.ParquetFile(f).metadata.num_rows
        except Exception as e:
            problems.append(Problem(str(f), f"unreadable parquet ({type(e).__name__}: {e})", fix))
            continue
        if have != want:
            problems.append(Problem(str(f), f"{have} rows, the episodes table says {want}", fix))
    # videos: present, readable, long enough for their episodes
    for c in CAMERAS:
        key = OBS_IMAGES[c]
        ends: dict[Path, list[float]] = {}
        for k in range(n_eps):
            f = ds / info["video_path"].format(video_key=key, chunk_index=eps[f"videos/{key}/chunk_index"][k],
                                               file_index=eps[f"videos/{key}/file_index"][k])
            ends.setdefault(f, []).append(float(eps[f"videos/{key}/to_timestamp"][k]))
        for f, to in ends.items():
            problems += _check_video(f, to, decode, fix, open_videos)
    side = None
    try:
        side = read_sidecar(ds)
    except (OSError, ValueError) as e:
        problems.append(Problem(str(ds / "meta" / "dynagrasp.json"), f"unreadable ({e})", fix))
    if side is not None and len(side.get("episodes", [])) != n_eps:
        problems.append(Problem(str(ds / "meta" / "dynagrasp.json"), f"lists {len(side.get('episodes', []))} "
                                f"episodes, the dataset has {n_eps}", fix))
    if side is not None:
        problems += _check_content(ds, side, decode, fix)
    elif n_eps:
        problems += _check_columns(ds, n_eps, fix)
    return problems


def _check_columns(ds: Path, n_eps: int, fix: str) -> list[Problem]:
    """A dataset without our sidecar (one a LeRobot edit tool wrote): its ``dynagrasp.*`` columns describe every
    episode, and of one task, the one its directory is named after (the jobs find a task's dataset at
    ``<root>/<task>``)."""
    where = str(ds / SIDECAR)
    try:
        cols = episode_columns(ds)
    except Exception as e:  # pyarrow raises several types for a damaged file
        return [Problem(str(ds / "data"), f"dynagrasp.* columns unreadable ({type(e).__name__}: {e})", fix)]
    if cols is None:
        return [Problem(where, "missing, and the dataset has no dynagrasp.* columns: its episodes' seeds are unknown",
                        fix + " (LeRobot's edit tools keep the seeds of datasets collected with those columns)")]
    if len(cols["length"]) != n_eps:
        return [Problem(str(ds / "data"), f"the dynagrasp.* columns describe {len(cols['length'])} episodes, the "
                        f"dataset has {n_eps}", fix)]
    try:
        tasks = sorted({task_of_code(c) for c in cols[EPISODE_TASK][:, 0]})
    except ValueError as e:
        return [Problem(str(ds / "data"), str(e), fix)]
    split = f"lay it out one dataset per task with `dynagrasp split-tasks {ds} --root <new root>`"
    if len(tasks) > 1:
        return [Problem(str(ds), f"holds {len(tasks)} tasks ({', '.join(tasks)}); the jobs read one task per "
                        "dataset", split)]
    if tasks[0] != ds.name:
        return [Problem(str(ds), f"holds task {tasks[0]}, but the jobs find a task's dataset at <root>/<task>",
                        f"move it to {ds.parent / tasks[0]}, or {split}")]
    return []


def _check_video(f: Path, to_timestamps: list[float], decode: bool, fix: str, open_it: bool) -> list[Problem]:
    if not f.is_file():
        return [Problem(str(f), "missing (lerobot would try to download it from the Hub)", fix)]
    if f.stat().st_size == 0:
        return [Problem(str(f), "empty", fix)]
    broken = _mp4_structure(f)
    if broken:
        return [Problem(str(f), broken, fix)]
    if not open_it and not decode:
        return []
    try:
        from torchcodec.decoders import VideoDecoder

        dec = VideoDecoder(str(f), seek_mode="exact" if decode else "approximate")
        n, fps = dec.metadata.num_frames, dec.metadata.average_fps
        need = max(round(t * fps) for t in to_timestamps)  # frames the last episode in the file needs
        if n is None or n < need:
            return [Problem(str(f), f"{n} frames, its episodes need {need} (truncated)", fix)]
        if decode:
            dec.get_frames_at(indices=sorted({max(0, round(t * fps) - 1) for t in to_timestamps}))
    except Exception as e:  # torchcodec raises RuntimeError/ValueError for a damaged file
        return [Problem(str(f), f"unreadable video ({type(e).__name__}: {str(e).splitlines()[0][:200]})", fix)]
    return []


def _mp4_structure(f: Path) -> str | None:
    """What is wrong with the top-level box structure of the MP4 ``f`` (ISO/IEC 14496-12: boxes of a 32-bit size,
    or 1 and a 64-bit size, then a 4-byte type; 0 = to the end of the file), or None. A truncated file ends inside a
    box (usually ``mdat``, whose header still declares the full size); a file without ``moov`` has no index.
    Reads a few bytes per box, not the media."""
    import struct

    size, types = f.stat().st_size, []
    with open(f, "rb") as fh:
        at = 0
        while at < size:
            fh.seek(at)
            head = fh.read(16)
            if len(head) < 8:
                return f"truncated: {size - at} stray bytes at offset {at}"
            n, kind = struct.unpack(">I4s", head[:8])
            if n == 1:
                if len(head) < 16:
                    return f"truncated inside a box header at offset {at}"
                n = struct.unpack(">Q", head[8:16])[0]
            elif n == 0:
                n = size - at
            if n < 8:
                return f"damaged: box {kind!r} at offset {at} declares {n} bytes"
            if at + n > size:
                return f"truncated: box {kind.decode(errors='replace')!r} at offset {at} declares {n} bytes, " \
                       f"the file ends {at + n - size} bytes early"
            types.append(kind)
            at += n
    if b"moov" not in types:
        return "damaged: no 'moov' box (no index of the frames)"
    return None
