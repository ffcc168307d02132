"""Integrity checks for what dynagrasp writes and reads: task datasets, chunk stores, frame caches.

``dynagrasp verify PATH...`` runs them from the command line; the jobs call them where damage would otherwise surface
later as a traceback that names no file (``dataset_refs`` for every command that reads datasets, ``cache-chunks``
before it says "up to date", ``train`` on the chunk store it fits its normaliser on, ``collect`` before it appends).

Cheap by default (metadata, file presence and sizes, parquet footers, mp4 headers, a chunk store's values, which are
a few hundred bytes a frame); ``full=True`` also decodes the last frame of every episode in every video and reads
every frame of a frame cache.

Each check returns a list of :class:`~dynagrasp_data.problems.Problem` (empty: intact); each problem names the file,
what is wrong, and the command that repairs it. The dataset check lives with the datasets
(:func:`dynagrasp_data.datasets.check_dataset`, which every job that opens one runs); this module checks the stores
and dispatches a path to its check.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dynagrasp_data.datasets import check_dataset
from dynagrasp_data.problems import DamagedError, Problem, raise_if
from dynagrasp_data.stores.chunks import ChunkStore, rebuild_command
from dynagrasp_data.stores.frames import FrameStore


# ---------------------------------------------------------------------------------------------- stores
def _rebuild_chunks(path: Path, store: Any | None) -> str:
    if store is None:
        return f"rebuild it: `dynagrasp cache-chunks ... --out {path} --overwrite` with the policy that made it"
    p = store.provenance["policy"]
    root = Path(store.provenance["datasets"][0]["root"]).parent if store.provenance.get("datasets") else "ROOT"
    tasks = ",".join(d["name"] for d in store.provenance.get("datasets", []))
    return (f"`dynagrasp cache-chunks --vla {p['name']} --ckpt {p['ckpt']} --root {root} --task {tasks} "
            f"--out {path}` rewrites the damaged shards")


def check_chunk_store(path: str | Path) -> list[Problem]:
    """A chunk store: its schema, every shard marked written readable and finite (the values are read: ~280 bytes a
    row), its index equal to the one its episodes table implies. A damaged shard carries its number, so
    ``cache-chunks`` can rewrite just that shard."""

    path = Path(path)
    try:
        store = ChunkStore.open(path)
    except (FileNotFoundError, ValueError) as e:
        return [Problem(str(path), str(e).splitlines()[0], _rebuild_chunks(path, None))]
    fix = _rebuild_chunks(path, store)
    problems: list[Problem] = []
    done = store.group["shard_done"][:]
    arr = store.group["chunks"]
    for s in range(store.num_shards):
        if not done[s]:
            continue
        lo, hi = store.shard_rows(s)
        shard_file = path / "chunks" / arr.metadata.encode_chunk_key((s, 0, 0))
        if not shard_file.is_file():
            problems.append(Problem(str(shard_file), f"shard {s} (rows {lo}..{hi - 1}) missing", fix, shard=s))
            continue
        try:
            x = store.read(slice(lo, hi))
        except Exception as e:  # zarr/numcodecs raise several types for damaged bytes
            problems.append(Problem(str(shard_file), f"shard {s} unreadable ({type(e).__name__})", fix, shard=s))
            continue
        bad = ~np.isfinite(x).all(axis=(1, 2))
        if bad.any():
            problems.append(Problem(str(shard_file), f"shard {s}: {int(bad.sum())} rows are NaN/inf (first row "
                                    f"{lo + int(np.flatnonzero(bad)[0])})", fix, shard=s))
    try:
        index, eps = store.group["index"][:], store.episodes()
        step = store.frame_step
        want = np.concatenate([np.stack([np.full(b - a, d), np.full(b - a, e), np.arange(b - a) * step], axis=1)
                               for d, e, a, b in eps]) if len(eps) else np.zeros((0, 3))
        if not np.array_equal(index, want):
            raise ValueError("differs from the episodes table")
    except Exception as e:
        problems.append(Problem(str(path / "index"), f"row index damaged ({type(e).__name__}: {e})",
                                f"rebuild the store: the command below with --overwrite ({fix})"))
    return problems


def check_frame_store(path: str | Path, full: bool = False) -> list[Problem]:
    """A frame cache: its schema, every episode marked written, every chunk (raw layout: with its exact size) or
    shard file present; ``full``: every frame read. The repair of each problem is ``cache-frames`` with the store's
    own setting, which rewrites what is missing or damaged."""
    path = Path(path)
    try:
        store = FrameStore.open(path)
    except (FileNotFoundError, ValueError) as e:
        return [Problem(str(path), str(e).splitlines()[0], f"rebuild it: `dynagrasp cache-frames --size S --out {path} "
                        "--overwrite` with the --root, --task and --size it was made with")]
    refs = [SimpleNamespace(name=d["name"], root=d["root"]) for d in store.provenance["datasets"]]
    fix = rebuild_command("cache-frames", f"--size {store.size} --compression {store.compression}", refs, path)
    fix = fix.removesuffix(" --overwrite`") + "` rewrites it"
    problems: list[Problem] = []
    for name in store.names:
        pending = store.pending(name)
        if pending:
            problems.append(Problem(str(path / name), f"{len(pending)} episodes not written", fix))
        problems += [Problem(str(f), why, fix) for f, _, _, why in store.damaged_files(name)]
        if full and not problems:
            arr = store.group[name]["frames"]
            n = arr.shape[0]
            per = int(arr.shards[0]) if getattr(arr, "shards", None) else int(arr.chunks[0])
            for lo in range(0, n, per):
                try:
                    store.read(name, slice(lo, min(n, lo + per)))
                except Exception as e:
                    problems.append(Problem(str(path / name), f"frames {lo}.. unreadable ({type(e).__name__})",
                                            fix.replace("` rewrites it", " --overwrite` rebuilds it")))
    return problems


# ---------------------------------------------------------------------------------------------- dispatch
def kind_of(path: str | Path) -> str:
    """"dataset" | "collection" (a root of task datasets) | "chunk-store" | "frame-store"; ValueError otherwise."""
    path = Path(path)
    if (path / "meta" / "info.json").is_file():
        return "dataset"
    if (path / "zarr.json").is_file():
        try:
            attrs = json.loads((path / "zarr.json").read_text()).get("attributes", {})
        except ValueError:
            attrs = {}
        if "schema_version" in attrs:
            return "chunk-store"
        if str(attrs.get("format", "")).startswith("dynagrasp-frames/"):
            return "frame-store"
        raise ValueError(f"{path} is a Zarr store but neither a chunk store nor a frame cache")
    if path.is_dir() and any((d / "meta" / "info.json").is_file() for d in path.iterdir() if d.is_dir()):
        return "collection"
    raise ValueError(f"{path} is not a dataset, a collection root, a chunk store or a frame cache")


def _incomplete_chunk_store(path: Path) -> list[Problem]:
    """A chunk store not yet complete, as ``train`` sees it (it refuses one): the command that finishes it."""

    try:
        store = ChunkStore.open(path)
    except (FileNotFoundError, ValueError):
        return []  # check_chunk_store names it
    left = int((~store.group["shard_done"][:]).sum())
    if not left:
        return []
    return [Problem(str(path), f"incomplete: {left} of {store.num_shards} shards not written yet (train refuses it)",
                    _rebuild_chunks(path, store).replace("rewrites the damaged shards", "writes the rest"))]


def check_path(path: str | Path, full: bool = False) -> tuple[str, list[Problem]]:
    """(kind, problems) for whatever ``path`` is (see :func:`kind_of`)."""
    kind = kind_of(path)
    if kind == "dataset":
        return kind, check_dataset(path, decode=full)
    if kind == "collection":
        return kind, [p for d in sorted(Path(path).iterdir()) if (d / "meta" / "info.json").is_file()
                      for p in check_dataset(d, decode=full)]
    if kind == "chunk-store":
        return kind, check_chunk_store(path) + _incomplete_chunk_store(Path(path))
    return kind, check_frame_store(path, full=full)


__all__ = ["DamagedError", "Problem", "check_chunk_store", "check_dataset", "check_frame_store", "check_path",
           "kind_of", "raise_if"]
