"""Write DynaGrasp-1600 episodes into LeRobot v3 datasets, one per task, crash-safely; read several as one.

Layout of a collection root (``data/dynagrasp`` by default)::

    <root>/<task-name>/                 one LeRobotDataset per task (repo_id ``dynagrasp/<task-name>``)
        meta/info.json, stats.json, tasks.parquet, episodes/...   lerobot's own metadata
        data/chunk-000/file-NNN.parquet                           observation.state, action, indices
        videos/observation.images.{front,side,wrist}/chunk-000/file-NNN.mp4
        meta/dynagrasp.json             our sidecar (schema below), rewritten atomically at every commit
        meta/dynagrasp_journal/         present only while a write session is open (see "Crash safety")

Features (keys from :mod:`dynagrasp_data.features`), fps 30, the episode's instruction as each frame's ``task``:

    observation.images.front|side|wrist   video (256, 256, 3), h264 (libx264 ultrafast, crf 30, GOP 2) or AV1
    observation.state                      float32 (9,)  names STATE_NAMES
    action                                 float32 (7,)  names ACTION_NAMES
    dynagrasp.seed|task|source|expert_from int64 (1,)    the episode's own facts, on each of its frames
    dynagrasp.target_speeds                float32 (3,)  (features.EPISODE_COLUMNS: what survives LeRobot's edit tools)

Sidecar ``meta/dynagrasp.json`` (the whole record of a collection: failed attempts, seed ranges, content manifest)::

    format: 1                 task, family, repo_id, vcodec
    seed_ranges: {collection: [lo, hi), validation: [lo, hi), development: [lo, hi), test: [lo, hi)}
    session: id of the last committed write session
    episodes: [{episode_index, seed, length, source, instruction,
                target_speeds (m/s, one per target, drawn), rebounds_before_contact (one per target: velocity
                changes > 30 % before the robot first touched it), first_contact_step (or null)}]
    failed:   [{seed, steps, source}]   attempts that did not succeed, in seed order (they are not in the data)
    content:  {path: {size, sha256}}    every other file of the dataset at the commit (datasets.content_manifest):
                                        ``verify`` checks the sizes, ``verify --full`` the hashes

``episodes[i]`` describes lerobot episode ``i``; the sidecar and ``meta/info.json`` always agree on the count
after a commit, and :meth:`TaskStore.open` checks it.

Crash safety. lerobot's writer keeps its parquet files open until ``finalize()`` and rewrites ``info.json`` at
every ``save_episode``, so a process killed mid-session leaves a dataset that does not load. Writing therefore
happens in *sessions* (``LeRobotDataset.resume`` ... ``finalize``) guarded by a journal: before a session
starts, the journal records every file of the dataset and copies of the three metadata files lerobot rewrites
(``info.json``, ``stats.json``, ``tasks.parquet``). A resumed lerobot writer only ever *adds* files (a new data,
episodes and video file per session), so rolling back is: delete what is not in the listing, restore the
three copies. The sidecar rewrite (tmp file + ``os.replace``) is the commit point; the journal is removed after
it. On the next open, a journal whose session is not the sidecar's is rolled back, so a killed run loses only
its uncommitted episodes, never a committed one, and never leaves half an episode. A new dataset is built in a
hidden ``.<task>.creating`` directory and renamed into place when its empty sidecar is written.

Reading several tasks as one training set: :func:`load_training_set` returns lerobot's
``MultiLeRobotDataset`` over ``<root>/<task>`` (it works from local roots in 0.6.1 and concatenates frames,
adding ``dataset_index``; each item keeps its own ``task`` string). ``lerobot-train`` itself takes one dataset
(its multi-dataset path raises ``NotImplementedError`` in 0.6.1); for it, merge with
``lerobot.datasets.aggregate.aggregate_datasets`` into a new root.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynagrasp_data.datasets import SIDECAR, content_manifest, read_sidecar, repo_id, task_code
from dynagrasp_data.features import (
    ACTION,
    ACTION_NAMES,
    CAMERAS,
    EPISODE_COLUMNS,
    EPISODE_EXPERT_FROM,
    EPISODE_SEED,
    EPISODE_SOURCE,
    EPISODE_SPEEDS,
    EPISODE_TASK,
    FPS,
    IMAGE_SIZE,
    MAX_TARGETS,
    OBS_IMAGES,
    OBS_STATE,
    SOURCES,
    STATE_NAMES,
)
from dynagrasp_data.files import fsync_dir, write_json
from dynagrasp_data.settings import setting_diff

FORMAT_VERSION = 1
JOURNAL = "meta/dynagrasp_journal"
#: The files a resumed lerobot writer rewrites in place (everything else it only adds).
REWRITTEN = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
VCODECS = ("h264", "av1")


class DatasetError(ValueError):
    """A root or dataset that cannot be written as asked (bad path, other features, other codec, not ours)."""


def dataset_features(episode_columns: bool = True) -> dict[str, dict]:
    """The lerobot ``features`` of every DynaGrasp dataset (lerobot adds its index/timestamp columns); with
    ``episode_columns``, the per-episode facts as columns too (:data:`~dynagrasp_data.features.EPISODE_COLUMNS`),
    which datasets collected before those columns existed lack (they are appended to without them)."""
    feats: dict[str, dict] = {
        OBS_IMAGES[cam]: {
            "dtype": "video",
            "shape": (IMAGE_SIZE, IMAGE_SIZE, 3),
            "names": ["height", "width", "channels"],
        }
        for cam in CAMERAS
    }
    feats[OBS_STATE] = {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)}
    feats[ACTION] = {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)}
    if episode_columns:
        for key, (dtype, width) in EPISODE_COLUMNS.items():
            feats[key] = {"dtype": dtype, "shape": (width,), "names": None}
    return feats


def has_episode_columns(features: dict[str, dict]) -> bool:
    """Whether a dataset's ``info.json`` features include any of the per-episode columns."""
    return any(k in features for k in EPISODE_COLUMNS)


def episode_column_values(task: str, episode: Episode) -> dict[str, np.ndarray]:
    """The per-episode columns' values of ``episode`` (the same on each of its frames)."""
    speeds = np.full(MAX_TARGETS, -1.0, np.float32)
    drawn = episode.meta.get("target_speeds") or []
    speeds[: len(drawn)] = drawn[:MAX_TARGETS]
    one = lambda v: np.asarray([v], np.int64)  # noqa: E731
    return {EPISODE_SEED: one(episode.seed), EPISODE_TASK: one(task_code(task)),
            EPISODE_SOURCE: one(SOURCES.index(episode.source)),
            EPISODE_EXPERT_FROM: one(episode.meta.get("expert_from") or 0), EPISODE_SPEEDS: speeds}


def feature_mismatch(existing: dict[str, dict]) -> list[str]:
    """Human-readable differences between a dataset's ``info.json`` features and :func:`dataset_features`."""
    from lerobot.utils.constants import DEFAULT_FEATURES

    want = dataset_features(episode_columns=has_episode_columns(existing))
    have = {k: v for k, v in existing.items() if k not in DEFAULT_FEATURES}
    out = [f"missing feature {k!r}" for k in want if k not in have]
    out += [f"unexpected feature {k!r}" for k in have if k not in want]
    for k in want.keys() & have.keys():
        w, h = {**want[k], "shape": tuple(want[k]["shape"])}, {**have[k], "shape": tuple(have[k].get("shape") or ())}
        out += setting_diff(h, w, ("dtype", "shape", "names"), have_name="is", want_name="expected", prefix=f"{k} ")
    return sorted(out)


# ---------------------------------------------------------------------------------------------- episodes
@dataclass
class Episode:
    """One finished attempt, as the episode loop produces it (arrays only when it succeeded and is kept).

    ``images[cam]`` (T, 256, 256, 3) uint8, ``state`` (T, 9) float32, ``action`` (T, 7) float32: frame ``t``
    is the observation before step ``t`` and the action applied at it.
    """

    task: str
    seed: int
    success: bool
    steps: int
    instruction: str
    source: str
    meta: dict[str, Any] = field(default_factory=dict)
    images: dict[str, np.ndarray] | None = None
    state: np.ndarray | None = None
    action: np.ndarray | None = None
    spool: dict[str, str] | None = None  # camera -> raw frame file, while the frames travel between processes

    def record(self, episode_index: int) -> dict[str, Any]:
        return {
            "episode_index": episode_index,
            "seed": self.seed,
            "length": self.steps,
            "source": self.source,
            "instruction": self.instruction,
            **self.meta,
        }


@dataclass
class WriterConfig:
    """How videos are encoded and how often a write session is committed.

    ``commit_every_s``: a session is committed (finalized, sidecar written) once this many seconds have passed
    since it opened, after the episode in hand; 0 commits after every episode. It bounds what a SIGKILL can
    cost (the uncommitted episodes are simulated again on resume); each commit costs a fraction of a second.
    ``stats_stride``: lerobot's streaming encoder computes per-frame image statistics (for normalization) on
    every pixel of a 256x256 frame (several times the cost of encoding it); lerobot subsamples images
    of 300 px and more for the same statistics, and we subsample ours on a ``stats_stride`` grid (16: 16x16
    pixels per frame; over a task's ~8K frames that is ~2M pixels per camera, plenty for per-channel
    mean/std/quantiles used to normalize). 1 keeps lerobot's full-frame computation.
    """

    vcodec: str = "h264"
    crf: int = 30
    gop: int = 2
    h264_preset: str = "ultrafast"
    commit_every_s: float = 10.0
    stats_stride: int = 16

    def __post_init__(self):
        if self.vcodec not in VCODECS:
            raise ValueError(f"vcodec must be one of {VCODECS}, got {self.vcodec!r}")
        if not math.isfinite(self.commit_every_s) or self.commit_every_s < 0:
            raise ValueError(f"--commit-every must be a number of seconds >= 0, got {self.commit_every_s}")
        if self.stats_stride < 1:
            raise ValueError(f"stats_stride must be >= 1, got {self.stats_stride}")

    def rgb_encoder(self):
        from lerobot.configs import RGBEncoderConfig

        if self.vcodec == "h264":
            return RGBEncoderConfig(vcodec="h264", crf=self.crf, g=self.gop, preset=self.h264_preset)
        return RGBEncoderConfig(vcodec="libsvtav1", crf=self.crf, g=self.gop)


@contextlib.contextmanager
def _subsampled_image_stats(stride: int) -> Iterator[None]:
    """Within the block, lerobot's streaming encoder threads compute image stats on a ``stride`` grid.

    The threads look ``auto_downsample_height_width`` up in ``lerobot.datasets.compute_stats`` when they start
    (at an episode's first frame), so the swap covers every episode of a session opened inside the block.
    """
    if stride == 1:
        yield
        return
    import lerobot.datasets.compute_stats as cs

    original = cs.auto_downsample_height_width

    def subsample(img: np.ndarray, *_args, **_kwargs) -> np.ndarray:  # (C, H, W) -> (C, H/stride, W/stride)
        return img[:, ::stride, ::stride]

    cs.auto_downsample_height_width = subsample
    try:
        yield
    finally:
        cs.auto_downsample_height_width = original


def _quiet_writer() -> None:
    # lerobot's encoder threads restore FFmpeg's own log callback, which prints x264's per-stream summary and
    # the muxer's notes at FFmpeg's default level (info): keep errors only. ``save_episode`` runs a
    # ``datasets.map`` per episode, each with its own progress bar: off (the collection shows its own).
    import av
    import datasets

    av.logging.set_libav_level(av.logging.ERROR)
    datasets.disable_progress_bars()


# ---------------------------------------------------------------------------------------------- files
def _listing(root: Path) -> dict[str, list[int]]:
    """Every file under ``root`` except our own, as ``relpath -> [size, mtime_ns]``."""
    out = {}
    for p in root.rglob("*"):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and not rel.startswith("meta/dynagrasp"):
            st = p.stat()
            out[rel] = [st.st_size, st.st_mtime_ns]
    return out


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def read_info(ds_dir: Path) -> dict | None:
    p = ds_dir / "meta/info.json"
    return json.loads(p.read_text()) if p.is_file() else None


# ---------------------------------------------------------------------------------------------- the store
class TaskStore:
    """The dataset of one task under a collection root: checked and repaired on open, written in sessions.

    ``TaskStore.open(root, task, ...)`` raises :class:`DatasetError` for a path it must not touch (the root or
    the task path is a file; a directory that is not a dataset; a dataset with other features, another codec,
    or without our sidecar), creates an empty dataset if there is none, and rolls back an interrupted session.
    ``overwrite=True`` deletes an existing dataset of that task first (only a lerobot dataset or an empty
    directory, never an arbitrary one).
    """

    def __init__(self, path: Path, task: str, writer: WriterConfig, sidecar: dict, max_steps: int):
        self.path, self.task, self.writer, self.max_steps = path, task, writer, max_steps
        self.sidecar = sidecar
        self._ds = None
        self._session: str | None = None
        self._opened_at = 0.0
        self._pending: list[dict] = []  # records of episodes saved in the open session
        self._pending_failed: list[dict] = []
        self._broken = False  # a save failed half-way: the open session is left to the journal's rollback
        self.columns = True  # the dataset has the per-episode columns (one collected before them has not)

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(
        cls,
        root: Path,
        task: str,
        writer: WriterConfig | None = None,
        *,
        seed_ranges: dict[str, list[int]] | None = None,
        overwrite: bool = False,
    ) -> TaskStore:
        from dynagrasp_data.sim.tasks import get_task

        spec = get_task(task)
        writer = writer or WriterConfig()
        root = Path(root)
        check_root(root)
        path = root / task
        if path.exists() and not path.is_dir():
            raise DatasetError(f"{path} is a file, not a dataset directory; move it away or pick another --root")
        if overwrite and path.exists():
            if not (path / "meta/info.json").is_file() and any(path.iterdir()):
                raise DatasetError(f"{path} is not a LeRobot dataset; refusing to delete it with --overwrite")
            shutil.rmtree(path)
        for stale in root.glob(f".{task}.creating*"):
            shutil.rmtree(stale)  # a creation that never finished holds no committed episode
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()
        if not path.exists():
            cls._create(root, task, spec.family, writer, seed_ranges or {})
        store = cls(path, task, writer, {}, spec.max_steps)
        store._check_and_recover()
        return store

    @staticmethod
    def _create(root: Path, task: str, family: str, writer: WriterConfig, seed_ranges: dict) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        tmp = root / f".{task}.creating-{uuid.uuid4().hex[:8]}"
        ds = LeRobotDataset.create(
            repo_id(task),
            fps=FPS,
            features=dataset_features(),
            root=tmp,
            robot_type="franka_panda",
            use_videos=True,
        )
        ds.finalize()
        sidecar = {
            "format": FORMAT_VERSION,
            "task": task,
            "family": family,
            "repo_id": repo_id(task),
            "vcodec": writer.vcodec,
            "seed_ranges": seed_ranges,
            "session": None,
            "episodes": [],
            "failed": [],
        }
        write_json(tmp / SIDECAR, sidecar, indent=1)
        os.replace(tmp, root / task)
        fsync_dir(root)

    def _check_and_recover(self) -> None:
        path = self.path
        info = read_info(path)
        if info is None:
            raise DatasetError(f"{path} exists but is not a LeRobot dataset (no meta/info.json); refusing to touch it")
        self.columns = has_episode_columns(info.get("features", {}))
        diffs = feature_mismatch(info.get("features", {}))
        if diffs or info.get("fps") != FPS:
            if info.get("fps") != FPS:
                diffs.append(f"fps is {info.get('fps')}, expected {FPS}")
            raise DatasetError(
                f"{path} holds a dataset with other features ({'; '.join(diffs)}); refusing to append to it "
                "(use another --root, or --overwrite to replace it)"
            )
        sidecar = read_sidecar(path)
        if sidecar is None:
            raise DatasetError(
                f"{path} holds a LeRobot dataset not written by dynagrasp collect (no {SIDECAR}, so no seed records); "
                "refusing to append to it (use another --root, or --overwrite to replace it)"
            )
        if sidecar.get("task") != self.task:
            raise DatasetError(f"{path} holds task {sidecar.get('task')!r}, not {self.task!r}")
        if sidecar.get("vcodec") != self.writer.vcodec:
            raise DatasetError(
                f"{path} was recorded with --vcodec {sidecar.get('vcodec')}; resume with the same codec "
                "(or --overwrite to start over)"
            )
        self.sidecar = sidecar
        journal = path / JOURNAL
        if journal.is_dir():
            # journal.json is written before the directory is moved into place, so a journal without it can
            # only be a committed one whose removal was cut short by an older version: nothing to roll back.
            if (journal / "journal.json").is_file():
                j = json.loads((journal / "journal.json").read_text())
                if j["session"] != sidecar.get("session"):
                    self._rollback(j, journal)
            shutil.rmtree(journal)
        for tmp in path.glob(JOURNAL + ".tmp*"):
            shutil.rmtree(tmp)
        for tmp in path.glob(SIDECAR + ".tmp*"):
            tmp.unlink()
        for p in path.iterdir():  # streaming-encoder temp dirs (tmp + random suffix) of a killed session
            if p.is_dir() and p.name not in ("meta", "data", "videos"):
                shutil.rmtree(p)
        info = read_info(path)
        if info["total_episodes"] != len(sidecar["episodes"]):
            raise DatasetError(
                f"{path}: meta/info.json counts {info['total_episodes']} episodes but {SIDECAR} records "
                f"{len(sidecar['episodes'])}; the dataset was changed outside dynagrasp collect"
            )
        from dynagrasp_data.datasets import check_dataset

        damaged = check_dataset(path)  # appending to a damaged dataset would bury the damage under new episodes
        if damaged:
            raise DatasetError(f"damaged, refusing to append to it: {damaged[0]}"
                               + (f" (and {len(damaged) - 1} more: `dynagrasp verify {path}`)" if len(damaged) > 1 else ""))

    def _rollback(self, journal: dict, jdir: Path) -> None:
        before: dict[str, list[int]] = journal["files"]
        now = _listing(self.path)
        for rel, (size, _mtime) in before.items():
            if rel in REWRITTEN:
                continue
            if rel not in now or now[rel][0] != size:
                raise DatasetError(
                    f"{self.path}: cannot roll back the interrupted session: {rel} changed or vanished; "
                    "the dataset was modified outside dynagrasp collect"
                )
        for rel in now:
            if rel not in before:
                (self.path / rel).unlink()
        for rel in REWRITTEN:
            snap = jdir / "snapshot" / Path(rel).name
            if snap.is_file():
                shutil.copyfile(snap, self.path / rel)
            elif (self.path / rel).exists():
                (self.path / rel).unlink()
        for d in sorted((p for p in self.path.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
            if not any(d.iterdir()) and d.name != "meta":
                d.rmdir()

    # ------------------------------------------------------------------ state
    @property
    def episodes(self) -> list[dict]:
        return self.sidecar["episodes"] + self._pending

    @property
    def failed(self) -> list[dict]:
        return self.sidecar["failed"] + self._pending_failed

    def seeds_tried(self) -> list[int]:
        return sorted([e["seed"] for e in self.episodes] + [f["seed"] for f in self.failed])

    # ------------------------------------------------------------------ writing
    def add(self, episode: Episode) -> None:
        """Append a successful episode to the open session (opening one if needed)."""
        if not episode.success or episode.images is None:
            raise ValueError(f"only successful, recorded episodes are saved (seed {episode.seed})")
        if self._ds is None:
            self._begin()
        ds = self._ds
        saving = False
        columns = episode_column_values(self.task, episode) if self.columns else {}
        with _subsampled_image_stats(self.writer.stats_stride):
            try:
                for t in range(episode.steps):
                    frame = {**columns, **{OBS_IMAGES[cam]: episode.images[cam][t] for cam in CAMERAS}}
                    frame[OBS_STATE] = episode.state[t]
                    frame[ACTION] = episode.action[t]
                    frame["task"] = episode.instruction
                    ds.add_frame(frame)
                saving = True
                ds.save_episode()
            except BaseException:
                if saving:  # failed inside save_episode: the session's files may disagree; never commit it
                    self._broken = True
                else:  # failed while feeding frames: lerobot has written nothing of this episode yet
                    ds.clear_episode_buffer()
                raise
        self._pending.append(episode.record(len(self.episodes)))

    def add_failure(self, episode: Episode) -> None:
        self._pending_failed.append({"seed": episode.seed, "steps": episode.steps, "source": episode.source})

    def due(self, now: float) -> bool:
        return self._ds is not None and now - self._opened_at >= self.writer.commit_every_s

    def commit(self) -> None:
        """Finalize the open session and make its episodes (and the failures seen so far) durable."""
        import time

        if self._broken:
            # Let lerobot flush and close now (it would at garbage collection, possibly after a rollback); all it
            # writes are this session's own files, which the next open deletes with the rest of the session.
            if self._ds is not None:
                with contextlib.suppress(Exception):
                    self._ds.finalize()
                self._ds = None
            return
        if self._ds is None:
            if self._pending_failed:  # failures alone: no lerobot files change, the sidecar is enough
                self.sidecar["failed"] += self._pending_failed
                self._pending_failed = []
                write_json(self.path / SIDECAR, self.sidecar, indent=1)
            return
        self._ds.finalize()
        self._ds = None
        info = read_info(self.path)
        expected = len(self.sidecar["episodes"]) + len(self._pending)
        if info["total_episodes"] != expected:
            raise RuntimeError(f"{self.path}: lerobot saved {info['total_episodes']} episodes, expected {expected}")
        self.sidecar["episodes"] += self._pending
        self.sidecar["failed"] += self._pending_failed
        self.sidecar["session"] = self._session
        self.sidecar["content"] = content_manifest(self.path)  # size + sha256 of every file lerobot wrote
        write_json(self.path / SIDECAR, self.sidecar, indent=1)  # <- the commit point
        # Retire the journal atomically (a kill inside rmtree would leave a journal without journal.json):
        # the renamed directory matches JOURNAL.tmp*, which the next open deletes.
        retired = self.path / f"{JOURNAL}.tmp-done{os.getpid()}"
        os.replace(self.path / JOURNAL, retired)
        shutil.rmtree(retired)
        self._pending, self._pending_failed, self._session = [], [], None
        self._opened_at = time.monotonic()

    def close(self) -> None:
        """Commit what is saved; an episode half-fed to lerobot was already discarded by :meth:`add`."""
        self.commit()

    def _begin(self) -> None:
        import time

        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        _quiet_writer()
        self._session = uuid.uuid4().hex
        tmp = self.path / f"{JOURNAL}.tmp{os.getpid()}"
        (tmp / "snapshot").mkdir(parents=True)
        for rel in REWRITTEN:
            if (self.path / rel).is_file():
                shutil.copyfile(self.path / rel, tmp / "snapshot" / Path(rel).name)
        write_json(tmp / "journal.json", {"session": self._session, "files": _listing(self.path)}, indent=1)
        os.replace(tmp, self.path / JOURNAL)
        fsync_dir(self.path / "meta")
        self._ds = LeRobotDataset.resume(
            repo_id(self.task),
            root=self.path,
            streaming_encoding=True,
            rgb_encoder=self.writer.rgb_encoder(),
            encoder_threads=1,
            # The encoder threads must never drop a frame (lerobot drops on a full queue): room for a whole episode.
            encoder_queue_maxsize=self.max_steps + 2,
        )
        _quiet_writer()  # again: lerobot's metadata loading re-enables datasets' progress bars on its way out
        self._opened_at = time.monotonic()


def check_root(root: Path) -> None:
    """Raise :class:`DatasetError` if ``root`` cannot hold task datasets (it is a file, or is inside one)."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"--root {root} is a file, not a directory")
    if (root / "meta/info.json").is_file():
        raise DatasetError(f"--root {root} is itself a LeRobot dataset; pass the directory that holds one per task")
    for parent in root.resolve().parents:
        if parent.is_file():
            raise DatasetError(f"--root {root}: {parent} is a file")


def dataset_dirs(root: Path) -> list[Path]:
    """The task datasets under a collection root (directories holding ``meta/info.json``), by name."""
    root = Path(root)
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / "meta/info.json").is_file()) if root.is_dir() else []


def load_training_set(
    root: str | Path,
    tasks: str | list[str] = "all",
    delta_timestamps: dict[str, list[float]] | None = None,
    **kwargs,
):
    """Several task datasets under ``root`` as one ``torch`` dataset (lerobot's ``MultiLeRobotDataset``).

    ``tasks``: a selector as for the CLI (``all``, a family, names, comma-separated) restricted to the tasks
    present under ``root``, or a list of names. Items carry ``dataset_index`` (position in the returned
    dataset's ``repo_ids``) and their own ``task`` string; ``.stats`` aggregates the per-task stats.
    """
    from lerobot.datasets.multi_dataset import MultiLeRobotDataset

    from dynagrasp_data.sim.tasks import select_tasks

    root = Path(root)
    present = {p.name for p in dataset_dirs(root)}
    names = select_tasks(tasks) if isinstance(tasks, str) else list(tasks)
    if isinstance(tasks, str) and tasks == "all":
        names = [n for n in names if n in present]
    missing = [n for n in names if n not in present]
    if missing or not names:
        raise FileNotFoundError(f"no dataset for {missing or tasks!r} under {root} (present: {sorted(present)})")
    return MultiLeRobotDataset(names, root=root, delta_timestamps=delta_timestamps, **kwargs)


def episode_summary(ds_dir: Path) -> dict[str, Any]:
    """Counts of one task dataset from its metadata (no video is opened): the committed episodes (our sidecar;
    ``info.json`` runs ahead of it while a session is open) or, for a foreign dataset, ``info.json``'s."""
    sidecar = read_sidecar(ds_dir) or {}  # replaced atomically: always whole
    if sidecar:  # (lerobot rewrites info.json in place while a session runs: not read for our datasets)
        n_video = len(CAMERAS)
        episodes, frames = len(sidecar["episodes"]), sum(e["length"] for e in sidecar["episodes"])
        instructions = len({e["instruction"] for e in sidecar["episodes"]})
    else:
        info = read_info(ds_dir) or {}
        n_video = sum(1 for f in info.get("features", {}).values() if f.get("dtype") == "video")
        episodes, frames = int(info.get("total_episodes", 0)), int(info.get("total_frames", 0))
        instructions = int(info.get("total_tasks", 0))
    return {
        "task": ds_dir.name,
        "family": sidecar.get("family", ds_dir.name.rsplit("-", 1)[0]),
        "episodes": episodes,
        "frames": frames,
        "images": frames * n_video,
        "instructions": instructions,
        "failed": len(sidecar.get("failed", [])),
        "bytes": dir_size(ds_dir),
        "ours": bool(sidecar),
        "interrupted": (ds_dir / JOURNAL).is_dir(),
        "vcodec": sidecar.get("vcodec"),
    }


__all__ = [
    "DatasetError",
    "Episode",
    "TaskStore",
    "WriterConfig",
    "check_root",
    "dataset_dirs",
    "dataset_features",
    "episode_summary",
    "load_training_set",
]
