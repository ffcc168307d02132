"""The target-state store: the task target's position and velocity at every frame of a set of datasets (privileged).

``dynagrasp cache-targets`` replays every episode's recorded actions from its seed (physics only, no rendering) and
records, at each frame's observation and for each of the task's goals in instructed order (up to :data:`MAX_GOALS`:
the Amount family has two or three), the goal object's world ``x, y`` (m) and ``vx, vy`` (m/s), whether it is placed
(the success rule's flag: in its basket and released), and per episode each goal's basket ``x, y`` (drawn at reset).
A lift task has one goal, its target, with basket (0, 0). The policies never see these numbers: the ``perceived``
base learns to perceive them (its training labels), and ``train --aux-target W`` uses the first goal's as labels of
an auxiliary loss that asks the video encoder's tokens for the target's state (a lever beyond the paper, reported
apart from it). A replay is exact here
(MuJoCo is deterministic for one build): each episode's replayed robot state is compared with the recorded
``observation.state`` at every frame, and a replay that drifts more than ``REPLAY_TOLERANCE`` is refused, naming
the episode (a dataset recorded with another MuJoCo build or another version of the scene).

Schema (checked by :meth:`TargetStore.open`; a mismatch raises :class:`StoreSchemaError` naming what is wrong)::

    target-state.zarr/                 group, attrs:
        format           str           == FORMAT
        fields           list[str]     FIELDS (x, y, vx, vy)
        provenance       dict          datasets [{name, root, fingerprint, episodes, frames}], code_version, created
        complete         bool          every dataset written
      <dataset name>/
        goals       attr int           G, the task's goal count
        target      (F, MAX_GOALS, 4) float32   goal g's object x, y, vx, vy at frame f (global frame index); NaN for
                                                g >= G
        placed      (F, MAX_GOALS) uint8        1 where goal g's object is placed at frame f, else 0 (UNWRITTEN: the
                                                fill value, read where the file is missing)
        basket      (E, MAX_GOALS, 2) float32   goal g's basket x, y in episode e ((0, 0) in a lift task; NaN g >= G)
        replay_err  (E,)   float32     max |replayed - recorded| robot state over episode e (rad or m)

The write unit is a dataset (a few seconds of physics each; a killed run redoes the datasets it had not finished,
which gives the same numbers). Up to date once complete and made from the datasets on disk; made from other
datasets, refused unless ``overwrite``.
"""

from __future__ import annotations

import datetime as _dt
import multiprocessing as mp
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

from dynagrasp_data import __version__
from dynagrasp_data.paths import CACHE_DIR, DATA_ROOT, TARGETS_STORE, store_at
from dynagrasp_data.progress import OnEvent, Reporter
from dynagrasp_data.stores.chunks import (
    DatasetRef,
    PerDatasetStore,
    StoreMismatchError,
    StoreSchemaError,
    checked_zstd,
    dataset_problems,
    open_group,
    provenance_diff,
    rebuild_command,
    store_lock,
)

FORMAT = "dynagrasp-target-state/2"
#: the most goals a task has (Amount: three), the slots every dataset's labels have
MAX_GOALS = 3
#: the placed flags' fill value: a flag file that is missing reads as this, never as "not placed"
UNWRITTEN = 255
FIELDS = ("x", "y", "vx", "vy")
STORE_NAME = TARGETS_STORE
#: largest replayed-vs-recorded robot state difference accepted (joint rad / finger m); replays here are bit-exact
REPLAY_TOLERANCE = 1e-4


def target_fields(obj: dict) -> np.ndarray:
    """(4,) float32 FIELDS of one object of the env's ``info["objects"]`` (or ``env.object_states()``)."""
    return np.array([obj["pos"][0], obj["pos"][1], obj["linvel"][0], obj["linvel"][1]], np.float32)


def default_targets_path(cache_dir: str | Path) -> Path:
    """Where ``cache-targets`` writes, and ``train --aux-target`` looks for, the target-state store."""
    return Path(cache_dir) / STORE_NAME


class ReplayMismatchError(RuntimeError):
    """A recorded episode does not replay to its recorded states."""


class TargetStore(PerDatasetStore):
    @classmethod
    def create(cls, path: str | Path, refs: list[DatasetRef]) -> TargetStore:
        path = Path(path)
        if not refs or not any(r.frames for r in refs):
            raise ValueError("no frames to label: the selected datasets are empty")
        from dynagrasp_data.sim.tasks import get_task

        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        for r in refs:
            sub = group.create_group(r.name)
            f, e, g = r.frames, len(r.episode_lengths), MAX_GOALS
            for name, shape, dtype, fill in (("target", (f, g, len(FIELDS)), "float32", np.nan),
                                             ("placed", (f, g), "uint8", UNWRITTEN),
                                             ("basket", (e, g, 2), "float32", np.nan),
                                             ("replay_err", (e,), "float32", np.nan)):
                sub.create_array(name, shape=shape, dtype=dtype, fill_value=fill, chunks=(max(1, shape[0]), *shape[1:]),
                                 compressors=checked_zstd())  # one chunk an array
            sub.attrs.update({"done": False, "goals": goal_count(get_task(r.name))})
        group.attrs.update({
            "format": FORMAT, "fields": list(FIELDS), "complete": False,
            "provenance": {"datasets": [r.to_json() for r in refs], "code_version": __version__,
                           "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")},
        })
        return cls(group, path)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> TargetStore:
        path = Path(path)
        store = cls(open_group(path, mode, f"no target-state store at {path}; make one with `dynagrasp cache-targets`"),
                    path)
        store.validate()
        return store

    def validate(self) -> None:
        a, where = self.group.attrs, str(self.path)
        if a.get("format") != FORMAT:
            raise StoreSchemaError(f"{where}: format {a.get('format')!r}, expected {FORMAT!r}")
        for key in ("fields", "provenance", "complete"):
            if key not in a:
                raise StoreSchemaError(f"{where}: attribute {key!r} missing")
        if list(a["fields"]) != list(FIELDS):
            raise StoreSchemaError(f"{where}: fields {a['fields']}, expected {list(FIELDS)}")
        for d in a["provenance"]["datasets"]:
            if d["name"] not in self.group:
                raise StoreSchemaError(f"{where}: group {d['name']!r} missing")
            sub = self.group[d["name"]]
            want = {"target": (d["frames"], MAX_GOALS, len(FIELDS)), "placed": (d["frames"], MAX_GOALS),
                    "basket": (d["episodes"], MAX_GOALS, 2), "replay_err": (d["episodes"],)}
            for name, shape in want.items():
                if name not in sub:
                    raise StoreSchemaError(f"{where}/{d['name']}: array {name!r} missing")
                if sub[name].shape != shape:
                    raise StoreSchemaError(f"{where}/{d['name']}: {name} has shape {sub[name].shape}, expected {shape}")
            if not 1 <= int(sub.attrs.get("goals", 0)) <= MAX_GOALS:
                raise StoreSchemaError(f"{where}/{d['name']}: attribute 'goals' is {sub.attrs.get('goals')!r}, "
                                       f"expected 1..{MAX_GOALS}")

    def done(self, name: str) -> bool:
        return bool(self.group[name].attrs.get("done", False))

    def check(self, refs: list[DatasetRef]) -> None:
        """Raise :class:`StoreMismatchError` unless this complete store holds ``refs`` as they are on disk."""
        problems = dataset_problems(self.provenance, refs, "targets")
        if not self.complete:
            problems.append("the store is incomplete; finish it with `dynagrasp cache-targets`")
        if problems:
            raise StoreMismatchError(f"target-state store {self.path} does not match the datasets:\n  "
                                     + "\n  ".join(problems) + "\nrebuild it: "
                                     + rebuild_command("cache-targets", "", refs, self.path))

    def read(self, name: str) -> np.ndarray:
        """Dataset ``name``'s goal objects' labels, (F, MAX_GOALS, 4) float32 (x, y, vx, vy by global frame index;
        NaN in the slots past its goal count)."""
        return np.asarray(self.group[name]["target"][:], np.float32)

    def placed(self, name: str) -> np.ndarray:
        """(F, MAX_GOALS) bool: goal g's object placed at frame f."""
        flags = np.asarray(self.group[name]["placed"][:])
        if not np.isin(flags, (0, 1)).all():
            raise StoreSchemaError(f"{self.path / name}: placed flags missing; relabel with `dynagrasp cache-targets`")
        return flags.astype(bool)

    def baskets(self, name: str) -> np.ndarray:
        """(E, MAX_GOALS, 2) float32: goal g's basket x, y in episode e."""
        return np.asarray(self.group[name]["basket"][:], np.float32)

    def goals(self, name: str) -> int:
        return int(self.group[name].attrs["goals"])

    def replay_errors(self, name: str) -> np.ndarray:
        return np.asarray(self.group[name]["replay_err"][:], np.float32)

    def write_dataset(self, name: str, labels: Labels) -> None:
        sub = self.group[name]
        for key in ("target", "placed", "basket", "replay_err"):
            value = getattr(labels, key)
            if value.shape != sub[key].shape:
                raise ValueError(f"{name}: {key} {value.shape}, expected {sub[key].shape}")
            sub[key][:] = value.astype(sub[key].dtype)
        sub.attrs["done"] = True

    def damaged(self, name: str) -> str | None:
        """What is wrong with a written dataset's labels (an array file missing or unreadable, unlabelled frames),
        or None. Cheap: the labels are small and read whole."""
        if not self.done(name):
            return None
        sub = self.group[name]
        try:  # a missing file reads as its array's fill value: NaN, or UNWRITTEN for the flags
            target, goals = self.read(name), self.goals(name)
            placed, basket, err = sub["placed"][:], self.baskets(name), self.replay_errors(name)
        except Exception as e:  # the zstd checksum names damaged bytes; zarr raises several types
            return f"{self.path / name} unreadable ({type(e).__name__})"
        if not (np.isfinite(target[:, :goals]).all() and np.isfinite(basket[:, :goals]).all() and np.isfinite(err).all()
                and np.isin(placed, (0, 1)).all()):
            return f"{self.path / name}: labels missing (an array file deleted or never written)"
        return None

    def finalize(self) -> None:
        left = [n for n in self.names if not self.done(n)]
        if left:
            raise RuntimeError(f"{self.path}: datasets not written yet: {left}")
        self.group.attrs["complete"] = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # consolidated metadata is not in the v3 spec yet; zarr says so each time
            zarr.consolidate_metadata(str(self.path))


def goal_count(task) -> int:
    """How many goals a task's labels have: its place goals, or one (its target) in a lift task."""
    return len(task.success.goals) if task.success.kind == "place" else 1


@dataclass
class Labels:
    """One dataset's labels, as the store holds them (see the module docstring)."""

    target: np.ndarray  # (F, MAX_GOALS, 4)
    placed: np.ndarray  # (F, MAX_GOALS) bool
    basket: np.ndarray  # (E, MAX_GOALS, 2)
    replay_err: np.ndarray  # (E,)


def replay_dataset(ref: DatasetRef, tolerance: float = REPLAY_TOLERANCE) -> Labels:
    """The labels of one dataset, by replaying each episode's recorded actions from its seed;
    :class:`ReplayMismatchError` when an episode's replayed robot state leaves the recorded one."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.datasets import episode_seeds, repo_id
    from dynagrasp_data.features import ACTION, OBS_STATE
    from dynagrasp_data.sim.env import make_env

    ds = LeRobotDataset(repo_id(ref.name), root=ref.root)
    table = ds.hf_dataset.with_format("numpy", columns=[ACTION, OBS_STATE])[:]
    actions, states = (np.stack(table[k]) if table[k].dtype == object else table[k] for k in (ACTION, OBS_STATE))
    seeds = episode_seeds(Path(ref.root))
    if len(seeds) != len(ref.episode_lengths):
        raise StoreMismatchError(f"{ref.root}: {len(seeds)} seeds recorded for {len(ref.episode_lengths)} episodes")
    env = make_env(ref.name, render_images=False)
    try:
        rule = env.spec_task.success
        place = rule.kind == "place"
        objs = [g.obj for g in rule.goals] if place else [env.spec_task.targets[0]]  # goal order
        g = len(objs)
        n_ep = len(ref.episode_lengths)
        out = Labels(np.full((ref.frames, MAX_GOALS, len(FIELDS)), np.nan), np.zeros((ref.frames, MAX_GOALS), bool),
                     np.full((n_ep, MAX_GOALS, 2), np.nan), np.empty(n_ep))
        start = 0
        for e, n in enumerate(ref.episode_lengths):
            obs, info = env.reset(seed=seeds[e])
            out.basket[e, :g] = [info["baskets"][goal.basket]["pos"][:2] for goal in rule.goals] if place else 0.0
            worst = 0.0
            for t in range(n):
                i = start + t
                worst = max(worst, float(np.abs(obs["agent_pos"] - states[i]).max()))
                out.target[i, :g] = [target_fields(info["objects"][k]) for k in objs]
                if place:
                    out.placed[i, :g] = info["placed"]
                if t + 1 < n:
                    obs, _, _, _, info = env.step(actions[i])
            if worst > tolerance:
                raise ReplayMismatchError(
                    f"{ref.name} episode {e} (seed {seeds[e]}) does not replay to its recorded states (off by "
                    f"{worst:.3g} > {tolerance:g}): recorded with another MuJoCo build or scene; re-collect it")
            out.replay_err[e] = worst
            start += n
    finally:
        env.close()
    return out


def _fill(path: Path, ref: DatasetRef) -> int:
    store = TargetStore.open(path, mode="r+")
    if store.done(ref.name):
        return 0
    store.write_dataset(ref.name, replay_dataset(ref))
    return ref.frames


def _worker(args: tuple[str, DatasetRef]) -> tuple[str, int]:
    path, ref = args
    return ref.name, _fill(Path(path), ref)


@dataclass
class TargetsConfig:
    """One ``dynagrasp cache-targets`` run. The CLI has one flag per field with the same default (``--task`` sets
    ``tasks``)."""

    root: Path = DATA_ROOT
    tasks: list[str] = field(default_factory=list)
    out: Path = CACHE_DIR  # a directory (target-state.zarr inside) or a path ending in .zarr
    workers: int = 1
    overwrite: bool = False

    def __post_init__(self) -> None:
        self.root, self.out = Path(self.root), Path(self.out)
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")

    @property
    def store_path(self) -> Path:
        return store_at(self.out, STORE_NAME)


@dataclass
class TargetsResult:
    store: Path
    status: str  # "up-to-date" | "written" | "resumed" | "repaired" (damaged datasets relabelled)
    frames: int
    frames_written: int
    seconds: float
    max_replay_err: float


def run_cache_targets(cfg: TargetsConfig, on_event: OnEvent | None = None) -> TargetsResult:
    """Fill (or bring up to date) the target-state store of ``cfg``; ``on_event`` gets the job's progress
    (:mod:`dynagrasp_data.progress`; units are frames). A second writer of the same store is
    refused at once (:class:`~dynagrasp_data.files.BusyError`)."""
    with store_lock(cfg.store_path, "cache-targets"):
        return _run_cache_targets(cfg, on_event)


def _run_cache_targets(cfg: TargetsConfig, on_event: OnEvent | None = None) -> TargetsResult:
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.sim.tasks import select_tasks

    t0 = time.perf_counter()
    refs = dataset_refs(cfg.root, cfg.tasks or select_tasks("all"))
    path, status = cfg.store_path, "written"
    if path.exists() and not cfg.overwrite:
        store = TargetStore.open(path, mode="r+")
        diff = provenance_diff(store.provenance, {"datasets": [r.to_json() for r in refs]})
        if diff:
            raise StoreMismatchError(f"{path} was made from something else and would be overwritten:\n  "
                                     + "\n  ".join(diff) + "\npass --overwrite to rebuild it, or --out elsewhere")
        damaged = [r.name for r in refs if store.damaged(r.name)]
        for name in damaged:  # relabelled whole: a dataset's labels are a function of its recording
            store.group[name].attrs["done"] = False
            store.group.attrs["complete"] = False
        status = "repaired" if damaged else ("up-to-date" if store.complete else "resumed")
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        store = TargetStore.create(path, refs)
    total_all = sum(r.frames for r in refs)
    todo = [r for r in refs if not store.done(r.name)]
    written = 0
    if todo:
        report = Reporter("cache-targets", on_event, total_all, total_all - sum(r.frames for r in todo),
                          store=str(path))
        with report:
            if cfg.workers == 1 or len(todo) == 1:
                for r in todo:
                    n = _fill(path, r)
                    written += n
                    report.advance(by=n)
            else:
                with mp.get_context("spawn").Pool(min(cfg.workers, len(todo))) as pool:
                    for _, n in pool.imap_unordered(_worker, [(str(path), r) for r in todo]):
                        written += n
                        report.advance(by=n)
    store = TargetStore.open(path, mode="r+")
    if not store.complete:
        store.finalize()
    worst = max(float(np.max(store.replay_errors(n), initial=0.0)) for n in store.names)
    return TargetsResult(path, status, total_all, written, time.perf_counter() - t0, worst)
