"""The frame cache: every dataset frame's three views decoded once, resized to the model's input size, in Zarr v3.

Training DynaWM from video decodes 15 frames (3 views x 5) per sample, again at every epoch; on a CPU that caps the
loader far below what the ``cpu`` model trains at (docs/results.md, "The fast path"). ``dynagrasp cache-frames
--size S`` decodes each dataset's videos once, sequentially (one decoder per video file, frames in order), resizes
every frame to S x S with the video encoder's own resize (:func:`dynagrasp_data.images.resize_uint8`, so a
cached frame is bit for bit what the encoder makes of the decoded one), and stores it; ``train`` then reads 5-frame
windows with no decoding.

Schema (checked by :meth:`FrameStore.open`; a mismatch raises :class:`StoreSchemaError` naming what is wrong)::

    frames-<S>px.zarr/               group, attrs:
        format          str           == FORMAT
        size            int           S, the side of the stored frames
        cameras         list[str]     features.CAMERAS, the view order
        resize          str           RESIZE, how frames were resized
        compression     str           "none" | "zstd" (COMPRESSIONS; absent in stores made before it: "zstd")
        provenance      dict          datasets [{name, root, fingerprint, episodes, frames}], code_version, created
        complete        bool          every dataset's every episode written and metadata consolidated
      <dataset name>/                 one group per dataset, in provenance order
        frames        (F, K, 3, S, S) uint8   frame f of the dataset (its global index), views in CAMERAS order
        crc           (F,)            uint32  zlib CRC-32 of frame f's bytes, checked on every read of the raw layout
                                              (format 2; the zstd layout's chunks carry zstd checksums too)
        episode_done  (E,)            bool    episode e's frames written and flushed

Layout (``compression``, attribute of the store, chosen at creation with ``cache-frames --compression``):

- ``none`` (default): raw uint8 chunks of ``RAW_FRAMES_PER_CHUNK`` (256) frames, no codec but Zarr's ``bytes``, every
  chunk written (also all-zero ones). A raw chunk file is the C-order array itself, so ``train`` reads a frame with one
  ``pread`` of its ``K * 3 * S * S`` bytes at a computed offset (:class:`_RawFrames`): a batch of stride-3 windows
  loads about ten times faster than through Zarr's decoder pipeline (zstd below, same batches; docs/results.md,
  "The fast path, second round"), because Zarr's Python and asyncio cost per chunk dominates reads of 147 KB.
  Costs the disk: S * S * 9 bytes per frame (147 KB at 128 px, ~7 GB for Base + Speed).
- ``zstd``: Zarr chunks of ``FRAMES_PER_CHUNK`` (4) frames, zstd, inside shards of ``FRAMES_PER_SHARD`` frames;
  about 5x smaller, read through Zarr (the windows of a batch in one call per dataset), ~10x slower to read.

The write unit of a process is a whole dataset (so no two writers ever touch one chunk or shard file); inside it,
episodes are written in order and marked in ``episode_done``, so a killed run resumes at the first episode not
marked. Several processes (``--workers N``) take whole datasets each.

Once only: a complete store whose provenance matches the datasets on disk is "up to date"; one made from other
datasets or at another size is refused unless ``overwrite``.
"""

from __future__ import annotations

import datetime as _dt
import multiprocessing as mp
import os
import time
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from dynagrasp_data import __version__
from dynagrasp_data.datasets import repo_id
from dynagrasp_data.features import CAMERAS, FPS, OBS_IMAGES
from dynagrasp_data.images import RESIZE, RESIZE_ALIASES, resize_uint8
from dynagrasp_data.paths import CACHE_DIR, DATA_ROOT, frames_store_name, store_at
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

FORMAT = "dynagrasp-frames/2"
#: formats still read: 1 is the same layout without the per-frame CRC-32 (its damaged bytes read as pixels)
READ_FORMATS = ("dynagrasp-frames/1", FORMAT)
FRAMES_PER_CHUNK = 4  # zstd layout: frames per chunk ...
FRAMES_PER_SHARD = 256  # ... and per shard file
RAW_FRAMES_PER_CHUNK = 256  # raw layout: frames per chunk file
COMPRESSIONS = ("none", "zstd")


def default_frames_path(cache_dir: str | Path, size: int) -> Path:
    """Where ``cache-frames`` writes, and ``train`` looks for, the frame cache of input size ``size``."""
    return Path(cache_dir) / frames_store_name(size)


def resize_frames(frames: np.ndarray | Any, size: int) -> np.ndarray:
    """(N, 3, H, W) uint8 -> (N, 3, size, size) uint8, exactly as the video encoder resizes uint8 frames."""
    import torch


    x = torch.as_tensor(frames)
    if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"frames must be (N, 3, H, W) uint8, got {tuple(x.shape)} {x.dtype}")
    return resize_uint8(x, size).numpy()


class FrameStore(PerDatasetStore):
    def __init__(self, group: zarr.Group, path: Path):
        super().__init__(group, path)
        self._arrays: dict[str, Any] = {}  # dataset name -> its frames array (a group lookup is slow next to a frame read)
        self._raw: dict[str, _RawFrames] = {}  # dataset name -> its direct reader (raw layout, read-only stores)

    # ------------------------------------------------------------------ create / open
    @classmethod
    def create(cls, path: str | Path, refs: list[DatasetRef], size: int, overwrite: bool = False,
               compression: str = "none") -> FrameStore:
        path = Path(path)
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if size < 8:
            raise ValueError(f"frame size must be >= 8 px, got {size}")
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
        if not refs or not any(r.frames for r in refs):
            raise ValueError("no frames to cache: the selected datasets are empty")
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        K = len(CAMERAS)
        for r in refs:
            sub = group.create_group(r.name)
            n = max(r.frames, 1)
            if compression == "none":  # see the module docstring: _RawFrames reads these files directly
                layout: dict[str, Any] = {"chunks": (min(RAW_FRAMES_PER_CHUNK, n), K, 3, size, size),
                                          "compressors": None, "filters": None,
                                          "config": {"write_empty_chunks": True}}
            else:
                layout = {"chunks": (FRAMES_PER_CHUNK, K, 3, size, size), "compressors": checked_zstd(),
                          "shards": (min(FRAMES_PER_SHARD, -(-n // FRAMES_PER_CHUNK) * FRAMES_PER_CHUNK), K, 3, size,
                                     size)}
            sub.create_array("frames", shape=(r.frames, K, 3, size, size), dtype="uint8", fill_value=0,
                             dimension_names=("frame", "view", "channel", "y", "x"), **layout)
            sub.create_array("crc", shape=(r.frames,), dtype="uint32", fill_value=0, chunks=(max(1, r.frames),),
                             compressors=checked_zstd())
            sub.create_array("episode_done", shape=(len(r.episode_lengths),), dtype="bool", fill_value=False,
                             chunks=(max(1, len(r.episode_lengths)),))
        group.attrs.update({
            "format": FORMAT, "size": size, "cameras": list(CAMERAS), "resize": RESIZE, "compression": compression,
            "complete": False,
            "provenance": {"datasets": [r.to_json() for r in refs], "code_version": __version__,
                           "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")},
        })
        return cls(group, path)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> FrameStore:
        path = Path(path)
        store = cls(open_group(path, mode, f"no frame cache at {path}; make one with `dynagrasp cache-frames`"), path)
        store.validate()
        return store

    def validate(self) -> None:
        a, where = self.group.attrs, str(self.path)
        if a.get("format") not in READ_FORMATS:
            raise StoreSchemaError(f"{where}: format {a.get('format')!r}, expected {FORMAT!r}")
        for key in ("size", "cameras", "resize", "provenance", "complete"):
            if key not in a:
                raise StoreSchemaError(f"{where}: attribute {key!r} missing")
        if list(a["cameras"]) != list(CAMERAS):
            raise StoreSchemaError(f"{where}: views {a['cameras']}, expected {list(CAMERAS)}")
        if a.get("compression", "zstd") not in COMPRESSIONS:
            raise StoreSchemaError(f"{where}: compression {a['compression']!r}, expected one of {COMPRESSIONS}")
        S, K = int(a["size"]), len(CAMERAS)
        for d in a["provenance"]["datasets"]:
            if d["name"] not in self.group:
                raise StoreSchemaError(f"{where}: group {d['name']!r} missing")
            sub = self.group[d["name"]]
            for name in ("frames", "episode_done"):
                if name not in sub:
                    raise StoreSchemaError(f"{where}/{d['name']}: array {name!r} missing")
            fr = sub["frames"]
            if str(fr.dtype) != "uint8" or fr.shape != (d["frames"], K, 3, S, S):
                raise StoreSchemaError(f"{where}/{d['name']}: frames is {fr.dtype}{fr.shape}, expected uint8"
                                       f"{(d['frames'], K, 3, S, S)}")
            if sub["episode_done"].shape != (d["episodes"],):
                raise StoreSchemaError(f"{where}/{d['name']}: episode_done has {sub['episode_done'].shape[0]} "
                                       f"entries for {d['episodes']} episodes")

    # ------------------------------------------------------------------ metadata
    @property
    def size(self) -> int:
        return int(self.group.attrs["size"])

    @property
    def compression(self) -> str:
        return str(self.group.attrs.get("compression", "zstd"))

    def pending(self, name: str) -> list[int]:
        return [int(e) for e in np.flatnonzero(~self.group[name]["episode_done"][:])]

    def check(self, refs: list[DatasetRef], size: int | None = None) -> None:
        """Raise :class:`StoreMismatchError` unless this complete store holds ``refs`` as they are on disk."""
        problems = []
        if size is not None and size != self.size:
            problems.append(f"size: store has {self.size} px, expected {size} px")
        if self.group.attrs["resize"] not in (RESIZE, *RESIZE_ALIASES):
            problems.append(f"resize: store made with {self.group.attrs['resize']!r}, this version uses {RESIZE!r}")
        problems += dataset_problems(self.provenance, refs, "frames")
        if not self.complete:
            problems.append("the store is incomplete; finish it with `dynagrasp cache-frames`")
        if problems:
            raise StoreMismatchError(f"frame cache {self.path} does not match the datasets:\n  " + "\n  ".join(problems)
                                     + "\nrebuild it: "
                                     + rebuild_command("cache-frames", f"--size {size or self.size}", refs, self.path))

    # ------------------------------------------------------------------ data
    def read(self, name: str, frames: np.ndarray | slice) -> np.ndarray:
        """Frames of dataset ``name`` at global indices ``frames`` (a slice, or sorted ints): (n, K, 3, S, S) uint8."""
        if name not in self._arrays:
            self._arrays[name] = self.group[name]["frames"]
            if self.complete and self.group.read_only and _RawFrames.applies(self._arrays[name]):
                crc = self.group[name]["crc"][:] if "crc" in self.group[name] else None
                self._raw[name] = _RawFrames(self.path / name / "frames", self._arrays[name], crc)
        arr = self._arrays[name]
        if name in self._raw:
            idx = np.arange(arr.shape[0])[frames] if isinstance(frames, slice) else np.asarray(frames, np.int64)
            return self._raw[name].read(idx)
        if isinstance(frames, slice):
            return arr[frames]
        return arr.get_orthogonal_selection((np.asarray(frames), slice(None), slice(None), slice(None), slice(None)))

    def read_windows(self, name: str, windows: np.ndarray, out: np.ndarray, rows: np.ndarray) -> None:
        """Fill ``out[rows[i], :, j] = frame windows[i, j]`` of dataset ``name``: ``windows`` (m, L) global frame
        indices, ``out`` (b, K, L, 3, S, S) uint8 (C-contiguous), ``rows`` (m,) indices into its first axis."""
        if name not in self._arrays:
            self.read(name, np.zeros(0, np.int64))  # opens the array (and its direct reader)
        raw = self._raw.get(name)
        if raw is not None:
            raw.read_windows(windows, out, rows)
            return
        frames, where = np.unique(windows, return_inverse=True)  # (u,), (m * L,)
        got = self.read(name, frames)  # (u, K, 3, S, S)
        out[rows] = got[where.reshape(windows.shape)].swapaxes(1, 2)  # (m, L, K, ...) -> (m, K, L, ...)

    def write_episode(self, name: str, episode: int, start: int, frames: np.ndarray) -> None:
        sub = self.group[name]
        S, K = self.size, len(CAMERAS)
        if frames.dtype != np.uint8 or frames.shape[1:] != (K, 3, S, S):
            raise ValueError(f"episode frames must be (n, {K}, 3, {S}, {S}) uint8, got {frames.shape} {frames.dtype}")
        sub["frames"][start:start + len(frames)] = frames
        if "crc" in sub:
            sub["crc"][start:start + len(frames)] = frame_crcs(frames)
        sub["episode_done"][episode] = True

    def damaged_files(self, name: str) -> list[tuple[Path, int, int, str]]:
        """Dataset ``name``'s chunk (raw layout) or shard (zstd) files that are missing, or of another size than a
        raw chunk has: (file, first frame, end frame, what is wrong) each. Cheap (no file is read); a damaged byte
        inside a present file is found when it is read (CRC-32 / zstd checksum)."""
        arr = self.group[name]["frames"]
        n = arr.shape[0]
        per = int(arr.shards[0]) if getattr(arr, "shards", None) else int(arr.chunks[0])
        size = int(np.prod(arr.chunks)) if self.compression == "none" else None
        out = []
        for c in range(-(-n // per)):
            f = self.path / name / "frames" / arr.metadata.encode_chunk_key((c,) + (0,) * (arr.ndim - 1))
            lo, hi = c * per, min(n, (c + 1) * per)
            if not f.is_file():
                out.append((f, lo, hi, f"frames {lo}..{hi - 1} missing"))
            elif size is not None and f.stat().st_size != size:
                out.append((f, lo, hi, f"{f.stat().st_size} bytes, expected {size} (truncated)"))
        return out

    def reopen_damaged(self, name: str, damaged: list[tuple[Path, int, int, str]], lengths: list[int]) -> int:
        """Mark every episode with a frame in a damaged file as not written and delete those files, so that
        filling the store rewrites them whole (an episode's frames are a function of its recording). Returns the
        episodes reopened."""
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        done = self.group[name]["episode_done"]
        flags = done[:]
        for f, lo, hi, _ in damaged:
            flags[(starts[:-1] < hi) & (starts[1:] > lo)] = False  # episodes overlapping the file's frames
            f.unlink(missing_ok=True)
        reopened = int(np.sum(done[:] & ~flags))
        done[:] = flags
        self.group.attrs["complete"] = False
        return reopened

    def finalize(self) -> None:
        left = {n: len(self.pending(n)) for n in self.names if self.pending(n)}
        if left:
            raise RuntimeError(f"{self.path}: episodes not written yet: {left}")
        self.group.attrs["complete"] = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(self.path))


def frame_crcs(frames: np.ndarray) -> np.ndarray:
    """(n,) uint32: the zlib CRC-32 of each frame's bytes (C order), as the ``crc`` array stores them."""
    return np.array([zlib.crc32(np.ascontiguousarray(f)) for f in frames], np.uint32)


class _RawFrames:
    """Frames of one raw-layout array (codecs: ``bytes`` only, regular chunks along the frame axis), read with one
    ``os.preadv`` per frame straight into the output: a raw Zarr v3 chunk file is its C-order array, so frame ``f``
    lies at byte ``(f % chunk) * frame_bytes`` of chunk ``f // chunk``. Each chunk file's size is checked when first
    opened, so a truncated or missing file is named instead of read as zeros, and each frame read is checked against
    its CRC-32 (``crc``, format 2), so a flipped byte is named instead of read as pixels."""

    def __init__(self, path: Path, arr: Any, crc: np.ndarray | None = None):
        self.path, self.shape, self.crc = path, tuple(arr.shape), crc
        self.per_chunk = int(arr.chunks[0])
        self.frame_bytes = int(np.prod(self.shape[1:]))
        self._key = arr.metadata.encode_chunk_key
        self._fds: dict[int, int] = {}

    @staticmethod
    def applies(arr: Any) -> bool:
        from zarr.codecs import BytesCodec

        meta = arr.metadata
        return (getattr(meta, "zarr_format", None) == 3 and str(arr.dtype) == "uint8"
                and len(meta.codecs) == 1 and isinstance(meta.codecs[0], BytesCodec)
                and tuple(arr.chunks[1:]) == tuple(arr.shape[1:]))

    def _fd(self, c: int) -> int:
        fd = self._fds.get(c)
        if fd is None:
            file = self.path / self._key((c,) + (0,) * (len(self.shape) - 1))
            want = self.per_chunk * self.frame_bytes
            try:
                fd = os.open(file, os.O_RDONLY)
            except FileNotFoundError:
                raise StoreSchemaError(f"frame cache chunk {file} is missing; run the `dynagrasp cache-frames` that made "
                                       f"the store again (`dynagrasp verify {self.path.parent.parent}` prints it): it "
                                       "rewrites what is missing") from None
            if os.fstat(fd).st_size != want:
                os.close(fd)
                raise StoreSchemaError(f"frame cache chunk {file} has {os.path.getsize(file)} bytes, expected {want} "
                                       "(damaged); run the `dynagrasp cache-frames` that made the store again "
                                       f"(`dynagrasp verify {self.path.parent.parent}` prints it): it rewrites it")
            self._fds[c] = fd
        return fd

    def read(self, frames: np.ndarray) -> np.ndarray:
        """(n,) frame indices -> (n, *frame shape) uint8."""
        if len(frames) and (frames.min() < 0 or frames.max() >= self.shape[0]):
            raise IndexError(f"frames outside [0, {self.shape[0]}) in {self.path}")
        out = np.empty((len(frames), *self.shape[1:]), np.uint8)
        if not len(frames):
            return out
        view, fb = memoryview(out).cast("B"), self.frame_bytes
        for k, f in enumerate(frames.tolist()):
            c, o = divmod(f, self.per_chunk)
            buf = view[k * fb:(k + 1) * fb]
            if os.preadv(self._fd(c), [buf], o * fb) != fb:
                raise StoreSchemaError(f"short read in {self.path} chunk {c}; the store is damaged")
            self._check(f, zlib.crc32(buf))
        return out

    def _check(self, f: int, crc: int) -> None:
        if self.crc is not None and crc != int(self.crc[f]):
            c = f // self.per_chunk
            file = self.path / self._key((c,) + (0,) * (len(self.shape) - 1))
            raise StoreSchemaError(f"frame cache chunk {file}: frame {f} fails its CRC-32 (damaged); delete the file "
                                   "and run the `dynagrasp cache-frames` that made the store again (`dynagrasp verify "
                                   f"{self.path.parent.parent}` prints it): it rewrites the file's episodes")

    def read_windows(self, windows: np.ndarray, out: np.ndarray, rows: np.ndarray) -> None:
        """See :meth:`FrameStore.read_windows`: one ``preadv`` per (sample, frame) scatters the frame's K views straight
        into ``out[row, :, j]`` (a view's 3 * S * S bytes are contiguous in both the file and ``out``)."""
        m, L = windows.shape
        K = self.shape[1]
        if out.dtype != np.uint8 or not out.flags.c_contiguous or out.shape[1:] != (K, L, *self.shape[2:]):
            raise ValueError(f"out must be C-contiguous uint8 (b, {K}, {L}, {self.shape[2:]}), got {out.shape}")
        if m and (windows.min() < 0 or windows.max() >= self.shape[0]):
            raise IndexError(f"frames outside [0, {self.shape[0]}) in {self.path}")
        if not m:
            return
        fb, vb = self.frame_bytes, self.frame_bytes // K
        flat = memoryview(out).cast("B")
        step_v, step_b = L * vb, K * L * vb  # bytes between views / samples in out
        for i, row in enumerate(rows.tolist()):
            for j, f in enumerate(windows[i].tolist()):
                c, o = divmod(f, self.per_chunk)
                at = row * step_b + j * vb
                bufs = [flat[at + v * step_v:at + v * step_v + vb] for v in range(K)]
                if os.preadv(self._fd(c), bufs, o * fb) != fb:
                    raise StoreSchemaError(f"short read in {self.path} chunk {c}; the store is damaged")
                if self.crc is not None:
                    crc = 0
                    for b in bufs:
                        crc = zlib.crc32(b, crc)
                    self._check(f, crc)

    def __del__(self, _close: Callable[[int], None] = os.close) -> None:  # os may be gone at interpreter exit
        for fd in self._fds.values():
            _close(fd)


# ---------------------------------------------------------------------------------------------- decoding
class EpisodeDecoder:
    """One dataset's videos, decoded sequentially: ``episode(e) -> (n, K, 3, H, W)`` uint8 at full resolution.

    Frame ``t`` of episode ``e`` is the video frame at index ``round((from_timestamp_e + t / fps) * average_fps)``,
    the frame ``LeRobotDataset`` returns for it (``decode_video_frames_torchcodec``)."""

    def __init__(self, ref: DatasetRef):
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        self.root = Path(ref.root)
        self.meta = LeRobotDatasetMetadata(repo_id(ref.name), root=self.root)
        if int(self.meta.fps) != FPS:
            raise StoreMismatchError(f"{self.root}: fps {self.meta.fps} in meta/info.json, expected {FPS}")
        self._decoders: dict[Path, Any] = {}

    def episode(self, e: int) -> np.ndarray:
        ep = self.meta.episodes[e]
        n = int(ep["length"])
        views = []
        for c in CAMERAS:
            key = OBS_IMAGES[c]
            path = self.root / self.meta.get_video_file_path(e, key)
            dec = self._decoders.get(path) or self._decoder_for(path)
            fps = dec.metadata.average_fps
            idx = [round((float(ep[f"videos/{key}/from_timestamp"]) + t / FPS) * fps) for t in range(n)]
            views.append(dec.get_frames_at(indices=idx).data.numpy())  # (n, 3, H, W)
        return np.stack(views, axis=1)  # (n, K, 3, H, W)

    def _decoder_for(self, path: Path):
        from torchcodec.decoders import VideoDecoder

        if not path.is_file():
            raise FileNotFoundError(f"video {path} is missing; re-collect the dataset (`dynagrasp collect`)")
        self._decoders[path] = VideoDecoder(str(path), seek_mode="exact")
        if len(self._decoders) > 2 * len(CAMERAS):  # keep the current files' decoders only
            self._decoders.pop(next(iter(self._decoders)))
        return self._decoders[path]


def _fill_dataset(path: Path, ref: DatasetRef, on_episode: Callable[[int], None] | None = None) -> int:
    """Write every pending episode of ``ref`` into the store at ``path``; the number of frames written."""
    store = FrameStore.open(path, mode="r+")
    pending = store.pending(ref.name)
    if not pending:
        return 0
    import torch

    torch.set_num_threads(1)
    dec = EpisodeDecoder(ref)
    starts = np.concatenate([[0], np.cumsum(ref.episode_lengths)]).astype(np.int64)
    written = 0
    for e in pending:
        full = dec.episode(e)  # (n, K, 3, H, W)
        n, K = full.shape[:2]
        small = resize_frames(full.reshape(n * K, *full.shape[2:]), store.size).reshape(n, K, 3, store.size, store.size)
        store.write_episode(ref.name, e, int(starts[e]), small)
        written += n
        if on_episode:
            on_episode(n)
    return written


def _worker(args: tuple[str, DatasetRef]) -> tuple[str, int]:
    path, ref = args
    return ref.name, _fill_dataset(Path(path), ref)


@dataclass
class FramesConfig:
    """One ``dynagrasp cache-frames`` run. The CLI has one flag per field with the same default (``--task`` sets
    ``tasks``)."""

    size: int
    root: Path = DATA_ROOT
    tasks: list[str] = field(default_factory=list)
    out: Path = CACHE_DIR  # a directory (frames-<S>px.zarr inside) or a path ending in .zarr
    workers: int = 1
    overwrite: bool = False
    compression: str = "none"  # COMPRESSIONS: "none" reads faster, "zstd" is smaller on disk

    def __post_init__(self) -> None:
        self.root, self.out = Path(self.root), Path(self.out)
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"--compression must be one of {', '.join(COMPRESSIONS)}, got {self.compression!r}")
        if not 8 <= self.size <= 1024:
            raise ValueError(f"--size must be in [8, 1024] px, got {self.size}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")

    @property
    def store_path(self) -> Path:
        return store_at(self.out, frames_store_name(self.size))


@dataclass
class FramesResult:
    store: Path
    status: str  # "up-to-date" | "written" | "resumed" | "repaired" (missing or truncated files rewritten)
    frames: int
    frames_written: int
    seconds: float
    bytes: int


def _disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def run_cache_frames(cfg: FramesConfig, on_event: OnEvent | None = None) -> FramesResult:
    """Fill (or bring up to date) the frame cache of ``cfg``; ``on_event`` gets the job's progress
    (:mod:`dynagrasp_data.progress`; units are frames). A second writer of the same store is
    refused at once (:class:`~dynagrasp_data.files.BusyError`)."""
    with store_lock(cfg.store_path, "cache-frames"):
        return _run_cache_frames(cfg, on_event)


def _run_cache_frames(cfg: FramesConfig, on_event: OnEvent | None = None) -> FramesResult:
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.sim.tasks import select_tasks

    t0 = time.perf_counter()
    tasks = cfg.tasks or select_tasks("all")
    refs = dataset_refs(cfg.root, tasks)
    path = cfg.store_path
    status = "written"
    if path.exists() and not cfg.overwrite:
        store = FrameStore.open(path, mode="r+")
        diff = provenance_diff(store.provenance, {"datasets": [r.to_json() for r in refs]})
        if store.size != cfg.size:
            diff.insert(0, f"size: store has {store.size} px, asked for {cfg.size} px")
        if store.group.attrs["resize"] not in (RESIZE, *RESIZE_ALIASES):
            diff.insert(0, f"resize: store made with {store.group.attrs['resize']!r}, this version uses {RESIZE!r}")
        if store.compression != cfg.compression:
            diff.insert(0, f"compression: store is {store.compression!r}, asked for {cfg.compression!r}")
        if diff:
            raise StoreMismatchError(f"{path} was made from something else and would be overwritten:\n  "
                                     + "\n  ".join(diff) + "\npass --overwrite to rebuild it, or --out elsewhere")
        damaged = {r.name: (store.damaged_files(r.name), r.episode_lengths) for r in refs}
        repaired = sum(store.reopen_damaged(name, d, lengths) for name, (d, lengths) in damaged.items() if d)
        if store.complete and not repaired:
            return FramesResult(path, "up-to-date", sum(r.frames for r in refs), 0, time.perf_counter() - t0,
                                _disk_bytes(path))
        status = "repaired" if repaired else "resumed"
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        store = FrameStore.create(path, refs, cfg.size, overwrite=cfg.overwrite, compression=cfg.compression)
    total_all = sum(r.frames for r in refs)
    todo = [r for r in refs if store.pending(r.name)]
    total = sum(int(np.sum(np.asarray(r.episode_lengths)[store.pending(r.name)])) for r in todo)
    report = Reporter("cache-frames", on_event, total_all, total_all - total, store=str(path), size=cfg.size)
    with report:
        if cfg.workers == 1 or len(todo) <= 1:
            for r in todo:
                _fill_dataset(path, r, lambda n: report.advance(by=n))
        else:
            with mp.get_context("spawn").Pool(min(cfg.workers, len(todo))) as pool:
                for _, n in pool.imap_unordered(_worker, [(str(path), r) for r in todo]):
                    report.advance(by=n)
    done = report.done - (total_all - total)
    store = FrameStore.open(path, mode="r+")
    store.finalize()
    return FramesResult(path, status, total_all, done, time.perf_counter() - t0, _disk_bytes(path))
