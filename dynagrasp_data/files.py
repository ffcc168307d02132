"""Writing files so that a kill never leaves half of one (the one atomic JSON writer of the package), and one writer at
a time (:func:`writer_lock`)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def fsync_dir(path: Path) -> None:
    """Make a rename inside ``path`` durable (the directory entry reaches the disk)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json(path: str | Path, obj: Any, indent: int = 2, default: Any = None, durable: bool = True) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically: a temporary file beside it (named per process, so two writers
    never share one), flushed, then renamed over ``path``; a reader sees the old file or the new one, never a torn
    one. ``durable``: fsync the file and its directory too (commit points that must survive a power cut)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=indent, default=default)
        if durable:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        fsync_dir(path.parent)
    return path


class BusyError(RuntimeError):
    """Another process is writing what this one was to write; the message names it."""


@contextlib.contextmanager
def writer_lock(lock: str | Path, busy: str) -> Iterator[None]:
    """Hold an advisory ``flock`` on the file ``lock`` while inside (freed when the holder dies), or raise
    :class:`BusyError` with the message ``busy`` at once where another process holds it."""
    import fcntl

    lock = Path(lock)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BusyError(busy) from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def file_sha256(path: Path) -> str:
    """The sha256 of a file's bytes, read a MiB at a time."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
