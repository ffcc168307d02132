"""Integrity checks for what dynagrasp writes and reads: task datasets, chunk stores, frame caches.

``dynagrasp verify PATH...`` runs them from the command line; the jobs call them where damage would otherwise surface
later as a traceback that names no file (``dataset_refs`` for every command that reads datasets, ``cache-chunks``
before it says "up to date", ``train`` on the chunk store it fits its normaliser on, ``collect`` before it appends).

Cheap by default (metadata, file presence and sizes, parquet footers, mp4 headers, a chunk store's values, which are
a few hundred bytes a frame); ``full=True`` also decodes the last frame of every episode in every video and reads
every frame of a frame cache.

Each check returns a list of :class:`Problem` (empty: intact); each problem names the file, what is wrong, and the
command that repairs it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dynagrasp_data.features import CAMERAS, FPS, OBS_IMAGES


@dataclass(frozen=True)
class Problem:
    path: str  # the damaged file (or directory)
    what: str  # what is wrong with it
    fix: str  # the command (or action) that repairs it
    shard: int | None = None  # chunk stores: the damaged shard, which cache-chunks rewrites

    def __str__(self) -> str:
        return f"{self.path}: {self.what}; {self.fix}"


class DamagedError(ValueError):
    """An input failed its integrity check; the message lists each problem with its repair."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        head = problems[0]
        more = f" (and {len(problems) - 1} more problems: `dynagrasp verify {head.path}` lists them)" \
            if len(problems) > 1 else ""
        super().__init__(f"damaged: {head}{more}")


def raise_if(problems: list[Problem]) -> None:
    if problems:
        raise DamagedError(problems)


# ---------------------------------------------------------------------------------------------- datasets
def _recollect(ds: Path) -> str:
    return (f"re-collect it: move {ds} away and run `dynagrasp collect --task {ds.name} --root {ds.parent}` "
            "(the seeds are deterministic, so the same episodes come back)")


def check_dataset(ds: str | Path, decode: bool = False, open_videos: bool = True) -> list[Problem]:
    """A LeRobot v3 task dataset as ``dynagrasp collect`` writes it: ``meta/info.json`` (fps, counts), the episodes
    table, every data file's parquet footer and row count, every video file present and non-empty (``open_videos``:
    its header read and its frame count checked; ``decode``: the last frame of each episode decoded
    too), and our sidecar's episode count. An empty dataset (no episode yet) is intact."""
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
    from dynagrasp_data.collect.recorder import read_sidecar

    side = None
    try:
        side = read_sidecar(ds)
    except (OSError, ValueError) as e:
        problems.append(Problem(str(ds / "meta" / "dynagrasp.json"), f"unreadable ({e})", fix))
    if side is not None and len(side.get("episodes", [])) != n_eps:
        problems.append(Problem(str(ds / "meta" / "dynagrasp.json"), f"lists {len(side.get('episodes', []))} "
                                f"episodes, the dataset has {n_eps}", fix))
    return problems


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
    from dynagrasp_data.cache.store import ChunkStore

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
        want = np.concatenate([np.stack([np.full(b - a, d), np.full(b - a, e), np.arange(b - a)], axis=1)
                               for d, e, a, b in eps]) if len(eps) else np.zeros((0, 3))
        if not np.array_equal(index, want):
            raise ValueError("differs from the episodes table")
    except Exception as e:
        problems.append(Problem(str(path / "index"), f"row index damaged ({type(e).__name__}: {e})",
                                f"rebuild the store: the command below with --overwrite ({fix})"))
    return problems


def check_frame_store(path: str | Path, full: bool = False) -> list[Problem]:
    """A frame cache: its schema, every episode marked written, every chunk (raw layout: with its exact size) or
    shard file present; ``full``: every frame read."""
    from dynagrasp_data.cache.frames import FrameStore

    path = Path(path)
    rebuild = f"rebuild it: `dynagrasp cache-frames --size S --out {path} --overwrite` (the size it was made at)"
    try:
        store = FrameStore.open(path)
    except (FileNotFoundError, ValueError) as e:
        return [Problem(str(path), str(e).splitlines()[0], rebuild)]
    rebuild = rebuild.replace("--size S", f"--size {store.size}").replace(" (the size it was made at)", "")
    problems: list[Problem] = []
    for name in store.names:
        arr = store.group[name]["frames"]
        pending = store.pending(name)
        if pending:
            problems.append(Problem(str(path / name), f"{len(pending)} episodes not written",
                                    f"`dynagrasp cache-frames --size {store.size} --out {path}` finishes it"))
        n = arr.shape[0]
        per = int(arr.shards[0]) if getattr(arr, "shards", None) else int(arr.chunks[0])
        size = int(np.prod(arr.chunks)) if store.compression == "none" else None
        for c in range(-(-n // per)):
            f = path / name / "frames" / arr.metadata.encode_chunk_key((c,) + (0,) * (arr.ndim - 1))
            if not f.is_file():
                problems.append(Problem(str(f), f"frames {c * per}..{min(n, (c + 1) * per) - 1} missing", rebuild))
            elif size is not None and f.stat().st_size != size:
                problems.append(Problem(str(f), f"{f.stat().st_size} bytes, expected {size} (truncated)", rebuild))
        if full and not problems:
            for lo in range(0, n, per):
                try:
                    store.read(name, slice(lo, min(n, lo + per)))
                except Exception as e:
                    problems.append(Problem(str(path / name), f"frames {lo}.. unreadable ({type(e).__name__})", rebuild))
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


def check_path(path: str | Path, full: bool = False) -> tuple[str, list[Problem]]:
    """(kind, problems) for whatever ``path`` is (see :func:`kind_of`)."""
    kind = kind_of(path)
    if kind == "dataset":
        return kind, check_dataset(path, decode=full)
    if kind == "collection":
        return kind, [p for d in sorted(Path(path).iterdir()) if (d / "meta" / "info.json").is_file()
                      for p in check_dataset(d, decode=full)]
    if kind == "chunk-store":
        return kind, check_chunk_store(path)
    return kind, check_frame_store(path, full=full)
