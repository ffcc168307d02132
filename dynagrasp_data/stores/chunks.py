"""The chunk store: a frozen base policy's action chunks for every frame of a set of LeRobot datasets, in Zarr v3.

Schema (checked by :meth:`ChunkStore.open`; a mismatch raises :class:`StoreSchemaError` naming what is wrong)::

    <name>.zarr/                      group, attrs:
        schema_version   int           == SCHEMA_VERSION
        horizon          int           H (10)
        action_dim       int           7
        action_names     list[str]     features.ACTION_NAMES
        rows_per_shard   int           the write unit (see below)
        frame_step       int           a row every frame_step-th frame of each episode, its first included (absent:
                                       1, every frame)
        provenance       dict          policy {name, ckpt, type, path, hash}, datasets [{name, root, fingerprint,
                                       episodes, frames}], code_version, created (ISO time)
        complete         bool          every shard written and metadata consolidated
      chunks     (N, H, 7) float32    base chunk predicted at row r, in action units (NaN until written)
      index      (N, 3)    int32      row -> (dataset id, episode index, frame index)
      episodes   (E, 4)    int64      (dataset id, episode index, first row, end row), rows contiguous per episode
      shard_done (S,)      bool       shard s (rows [s*R, (s+1)*R)) written and flushed

Rows follow the datasets in order, and their episodes and frames in order, so an episode's rows are contiguous
and a training sample at (dataset, episode, frame) is one row. ``cache-chunks --frame-step N`` caches every N-th
frame (N times fewer base passes; DynaWM trains on those rows, its frame history still read at any frame).

Chunking: ``chunks`` is stored in Zarr chunks of ``ROWS_PER_CHUNK`` rows (64 rows x 10 x 7 x 4 B = 18 KB:
a random training read decompresses little) grouped into shards of ``rows_per_shard`` rows (default 2048, one
file of ~570 KB, so a full DynaGrasp-1600 cache is a few hundred files, not tens of thousands). The shard is
also the write unit: a caching job computes and writes whole shards, so two writers (ranks) never touch the
same shard file — Zarr gives no guarantee when they do — and a killed job resumes at the first shard not marked
in ``shard_done``. A shard holds rows of one or more episodes, so resume is at least as fine as per episode.
"""

from __future__ import annotations

import datetime as _dt
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from dynagrasp_data import __version__
from dynagrasp_data.datasets import DatasetRef
from dynagrasp_data.features import ACTION_DIM, ACTION_NAMES, HORIZON
from dynagrasp_data.files import writer_lock
from dynagrasp_data.settings import setting_diff

SCHEMA_VERSION = 2
#: versions still read: 1 is the same layout without the zstd checksums (its damaged bytes can decode to numbers)
READ_SCHEMA_VERSIONS = (1, 2)


def checked_zstd():
    """Zstd with its frame checksum on: every chunk's decoded bytes are checked on read, so a flipped byte is an
    error naming the chunk, never a number."""
    from zarr.codecs import ZstdCodec

    return ZstdCodec(level=0, checksum=True)
ROWS_PER_CHUNK = 64
ROWS_PER_SHARD = 2048


class StoreSchemaError(ValueError):
    """A store on disk does not match the documented schema."""


class StoreMismatchError(ValueError):
    """A store's provenance differs from what the caller expects (other checkpoint or datasets)."""


def provenance_diff(have: dict[str, Any], want: dict[str, Any]) -> list[str]:
    """Human-readable differences in the fields that decide whether a cache is still valid."""
    out = setting_diff(have.get("policy", {}), want.get("policy", {}), ("name", "ckpt", "type", "hash"),
                       have_name="store has", want_name="expected", prefix="policy ")
    hd = {d["name"]: d for d in have.get("datasets", [])}
    wd = {d["name"]: d for d in want.get("datasets", [])}
    if list(hd) != list(wd):
        out.append(f"datasets: store has {list(hd)}, expected {list(wd)}")
    for name in set(hd) & set(wd):
        out += setting_diff(hd[name], wd[name], ("fingerprint", "episodes", "frames"), have_name="store has",
                            want_name="expected", prefix=f"dataset {name} ")
    if have.get("horizon", HORIZON) != want.get("horizon", HORIZON):
        out.append(f"horizon: store has {have.get('horizon')}, expected {want.get('horizon')}")
    if "frame_step" in want and have.get("frame_step", 1) != want["frame_step"]:  # training takes any step
        out.append(f"frame step: store has {have.get('frame_step', 1)}, expected {want['frame_step']}")
    return out


class PerDatasetStore:
    """What the per-dataset stores (frames, target states) share: a Zarr group with one sub-group per dataset and
    ``provenance`` / ``complete`` attributes."""

    def __init__(self, group: zarr.Group, path: Path):
        self.group, self.path = group, path

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.group.attrs["provenance"])

    @property
    def complete(self) -> bool:
        return bool(self.group.attrs["complete"])

    @property
    def names(self) -> list[str]:
        return [d["name"] for d in self.provenance["datasets"]]


def dataset_problems(provenance: dict[str, Any], refs: list[DatasetRef], what: str) -> list[str]:
    """What keeps a per-dataset store (frames, target states) made with ``provenance`` from serving ``refs`` as they
    are on disk: datasets it lacks (``what``: what it holds of them, for the message) and changed ones."""
    have = {d["name"]: d for d in provenance["datasets"]}
    problems = []
    missing = [r.name for r in refs if r.name not in have]
    if missing:
        problems.append(f"the store has no {what} for {missing} (it holds {list(have)})")
    chosen = [r for r in refs if r.name in have]
    return problems + provenance_diff({"datasets": [have[r.name] for r in chosen]},
                                      {"datasets": [r.to_json() for r in chosen]})


def store_lock(store: str | Path, command: str, rank: int | None = None):
    """The writer lock of the store at ``store`` (one per rank where ranks write disjoint parts), held by the job
    ``command`` while it fills the store: a second writer is refused at once with one line naming both
    (:class:`~dynagrasp_data.files.BusyError`)."""
    path = Path(store).resolve()
    suffix = "" if rank is None else f".rank-{rank}"
    return writer_lock(path.parent / f".{path.name}{suffix}.lock",
                       f"another dynagrasp {command} is writing to {store}; wait for it or stop it")


def open_group(path: Path, mode: str, missing: str) -> zarr.Group:
    """The Zarr v3 group at ``path``: ``FileNotFoundError(missing)`` when there is none, :class:`StoreSchemaError`
    when the folder is not a Zarr v3 group."""
    if not path.exists():
        raise FileNotFoundError(missing)
    try:  # a writer reads every group's own metadata, never the consolidated copy a finished store carries
        return zarr.open_group(str(path), mode=mode, zarr_format=3, use_consolidated=None if mode == "r" else False)
    except Exception as e:  # zarr raises several types for a non-store folder
        raise StoreSchemaError(f"{path} is not a Zarr v3 group: {e}") from e


def rebuild_command(command: str, flags: str, refs: list[DatasetRef], out: str | Path) -> str:
    """The command line that rebuilds a store for ``refs`` at ``out``, for error messages:
    ``dynagrasp <command> <flags> --root R --task a,b --out OUT --overwrite``."""
    roots = sorted({str(Path(r.root).parent) for r in refs})
    where = f" --root {roots[0]}" if len(roots) == 1 else ""
    tasks = f" --task {','.join(r.name for r in refs)}" if refs else ""
    flags = f" {flags}" if flags else ""
    return f"`dynagrasp {command}{flags}{where}{tasks} --out {out} --overwrite`"


def _rows_text(rows) -> str:
    if isinstance(rows, slice):
        return f"{rows.start}..{rows.stop - 1}" if rows.stop is not None else f"{rows.start}.."
    if isinstance(rows, np.ndarray) and rows.size:
        return f"{int(rows.min())}..{int(rows.max())}"
    return str(rows)


class ChunkStore:
    def __init__(self, group: zarr.Group, path: Path):
        self.group, self.path = group, path

    # ------------------------------------------------------------------ create / open
    @classmethod
    def create(cls, path: str | Path, datasets: list[DatasetRef], provenance: dict[str, Any],
               rows_per_shard: int = ROWS_PER_SHARD, overwrite: bool = False, frame_step: int = 1) -> ChunkStore:
        path = Path(path)
        if rows_per_shard <= 0 or rows_per_shard % ROWS_PER_CHUNK:
            raise ValueError(f"rows_per_shard must be a positive multiple of {ROWS_PER_CHUNK}, got {rows_per_shard}")
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
        if frame_step < 1:
            raise ValueError(f"frame_step must be >= 1, got {frame_step}")
        index, episodes = [], []
        row = 0
        for d_id, ref in enumerate(datasets):
            for ep, length in enumerate(ref.episode_lengths):
                frames = np.arange(0, length, frame_step)
                index.append(np.stack([np.full(len(frames), d_id), np.full(len(frames), ep), frames], axis=1))
                episodes.append((d_id, ep, row, row + len(frames)))
                row += len(frames)
        n = row
        if n == 0:
            raise ValueError("no frames to cache: the selected datasets are empty")
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        z = checked_zstd()
        group.create_array("chunks", shape=(n, HORIZON, ACTION_DIM), dtype="float32", fill_value=np.nan,
                           chunks=(ROWS_PER_CHUNK, HORIZON, ACTION_DIM), shards=(rows_per_shard, HORIZON, ACTION_DIM),
                           dimension_names=("row", "step", "action"), compressors=z)
        group.create_array("index", data=np.concatenate(index).astype(np.int32), chunks=(65536, 3),
                           dimension_names=("row", "field"), compressors=z)
        group.create_array("episodes", data=np.array(episodes, dtype=np.int64), chunks=(65536, 4),
                           dimension_names=("episode", "field"), compressors=z)
        n_shards = -(-n // rows_per_shard)
        group.create_array("shard_done", shape=(n_shards,), dtype="bool", fill_value=False, chunks=(n_shards,),
                           compressors=z)
        group.attrs.update({
            "schema_version": SCHEMA_VERSION, "horizon": HORIZON, "action_dim": ACTION_DIM,
            "action_names": list(ACTION_NAMES), "rows_per_shard": rows_per_shard, "complete": False,
            "frame_step": frame_step,
            "provenance": {**provenance, "datasets": [d.to_json() for d in datasets], "horizon": HORIZON,
                           "frame_step": frame_step,
                           "code_version": __version__,
                           "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")},
        })
        return cls(group, path)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> ChunkStore:
        path = Path(path)
        store = cls(open_group(path, mode, f"no chunk store at {path}; make one with `dynagrasp cache-chunks`"), path)
        store.validate()
        return store

    def validate(self) -> None:
        g, a = self.group, self.group.attrs
        where = str(self.path)
        if a.get("schema_version") not in READ_SCHEMA_VERSIONS:
            raise StoreSchemaError(f"{where}: schema_version {a.get('schema_version')!r}, expected {SCHEMA_VERSION}")
        for key in ("horizon", "action_dim", "action_names", "rows_per_shard", "provenance", "complete"):
            if key not in a:
                raise StoreSchemaError(f"{where}: attribute {key!r} missing")
        h, d = a["horizon"], a["action_dim"]
        if h != HORIZON or d != ACTION_DIM or list(a["action_names"]) != list(ACTION_NAMES):
            raise StoreSchemaError(f"{where}: chunks are H={h} x {d} ({a['action_names']}), expected "
                                   f"H={HORIZON} x {ACTION_DIM} {list(ACTION_NAMES)}")
        expected = {"chunks": ("float32", 3), "index": ("int32", 2), "episodes": ("int64", 2), "shard_done": ("bool", 1)}
        for name, (dtype, ndim) in expected.items():
            if name not in g:
                raise StoreSchemaError(f"{where}: array {name!r} missing")
            arr = g[name]
            if str(arr.dtype) != dtype or arr.ndim != ndim:
                raise StoreSchemaError(f"{where}: {name} is {arr.dtype}{arr.shape}, expected {dtype} with {ndim} dims")
        n = g["chunks"].shape[0]
        if g["chunks"].shape[1:] != (h, d):
            raise StoreSchemaError(f"{where}: chunks shape {g['chunks'].shape}, expected (N, {h}, {d})")
        if g["index"].shape != (n, 3):
            raise StoreSchemaError(f"{where}: index shape {g['index'].shape}, expected ({n}, 3)")
        ep = g["episodes"][:]
        if ep.shape[1] != 4 or (len(ep) and (ep[0, 2] != 0 or ep[-1, 3] != n or np.any(ep[1:, 2] != ep[:-1, 3]))):
            raise StoreSchemaError(f"{where}: episodes do not tile the {n} rows contiguously")
        if g["shard_done"].shape != (-(-n // a["rows_per_shard"]),):
            raise StoreSchemaError(f"{where}: shard_done has {g['shard_done'].shape[0]} entries for {n} rows")

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.group.attrs["provenance"])

    @property
    def num_rows(self) -> int:
        return int(self.group["chunks"].shape[0])

    @property
    def rows_per_shard(self) -> int:
        return int(self.group.attrs["rows_per_shard"])

    @property
    def num_shards(self) -> int:
        return int(self.group["shard_done"].shape[0])

    @property
    def complete(self) -> bool:
        return bool(self.group.attrs["complete"])

    def shard_rows(self, s: int) -> tuple[int, int]:
        r = self.rows_per_shard
        return s * r, min((s + 1) * r, self.num_rows)

    def pending_shards(self) -> list[int]:
        return [int(s) for s in np.flatnonzero(~self.group["shard_done"][:])]

    def index(self, rows: slice | np.ndarray | None = None) -> np.ndarray:
        arr = self.group["index"]
        return arr[:] if rows is None else arr[rows]

    def episodes(self) -> np.ndarray:
        return self.group["episodes"][:]

    @property
    def frame_step(self) -> int:
        return int(self.group.attrs.get("frame_step", 1))

    def row_of(self, dataset_id: int, episode: int, frame: int) -> int:
        ep = self.episodes()
        hit = np.flatnonzero((ep[:, 0] == dataset_id) & (ep[:, 1] == episode))
        if not len(hit):
            raise KeyError(f"dataset {dataset_id} episode {episode} is not in {self.path}")
        start, end, step = ep[hit[0], 2], ep[hit[0], 3], self.frame_step
        if frame % step:
            raise KeyError(f"frame {frame} has no row: the store has a row every {step} frames")
        if not 0 <= frame // step < end - start:
            raise KeyError(f"frame {frame} outside episode {episode} ({end - start} rows, one every {step} frames)")
        return int(start + frame // step)

    # ------------------------------------------------------------------ data
    def write_shard(self, s: int, chunks: np.ndarray) -> None:
        """Write shard ``s`` whole (validated: shape, finite) and mark it done."""
        lo, hi = self.shard_rows(s)
        chunks = np.asarray(chunks, dtype=np.float32)
        if chunks.shape != (hi - lo, HORIZON, ACTION_DIM):
            raise ValueError(f"shard {s} needs chunks of shape {(hi - lo, HORIZON, ACTION_DIM)}, got {chunks.shape}")
        if not np.all(np.isfinite(chunks)):
            bad = np.flatnonzero(~np.isfinite(chunks).all(axis=(1, 2)))
            raise FloatingPointError(f"shard {s}: {len(bad)} chunks contain NaN/inf (first row {lo + int(bad[0])}); "
                                     "the policy produced non-finite actions, nothing was written")
        self.group["chunks"][lo:hi] = chunks
        self.group["shard_done"][s] = True

    def read(self, rows) -> np.ndarray:
        """Chunks at ``rows`` (int, slice or sorted int array): (..., H, 7) float32; :class:`StoreSchemaError` naming
        the store and its repair where a chunk's bytes fail their checksum or do not decode."""
        arr = self.group["chunks"]
        try:
            if isinstance(rows, np.ndarray):
                return arr.get_orthogonal_selection((rows, slice(None), slice(None)))
            return arr[rows]
        except (RuntimeError, ValueError, OSError) as e:
            raise StoreSchemaError(f"{self.path}: a chunk of rows {_rows_text(rows)} is damaged "
                                   f"({type(e).__name__}: {str(e).splitlines()[0][:120]}); `dynagrasp verify "
                                   f"{self.path}` names the shard and the cache-chunks command that rewrites it"
                                   ) from None

    def finalize(self) -> None:
        """Mark complete (when every shard is done) and consolidate the metadata."""
        done = self.group["shard_done"][:]
        if not done.all():
            raise RuntimeError(f"{self.path}: {int((~done).sum())} of {len(done)} shards not written yet")
        self.group.attrs["complete"] = True
        with warnings.catch_warnings():  # "consolidated metadata is not in the v3 spec": zarr-python reads it
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(self.path))
