"""Published weights by Hugging Face Hub id: where they are on this machine, and a refusal before any work starts
where they cannot be had (the Hub offline and the weights not in its cache).

Loading code stays real (a hub id, or a local directory in its place); this only decides, before a job writes
anything, whether the load can succeed, so an offline machine gets one line naming what to download and where to
put it instead of retries and a traceback.
"""

from __future__ import annotations

import os
from pathlib import Path


class MissingWeightsError(FileNotFoundError):
    """Published weights that are neither a local directory nor to be had from the Hub."""


def offline() -> bool:
    """Whether the Hub is declared unreachable (``HF_HUB_OFFLINE=1``, as on machines without access to it)."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def cached(name: str) -> str | None:
    """A local directory holding ``name`` (a path, or a hub id's snapshot in the Hugging Face cache), or None."""
    if Path(name).exists():
        return name
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    try:
        return snapshot_download(name, local_files_only=True)
    except (LocalEntryNotFoundError, ValueError, OSError):
        return None


def require(name: str, what: str, options: str) -> str:
    """A local directory for ``name``, or ``name`` itself where the Hub may be reached; :class:`MissingWeightsError`
    at once where it is offline and ``name`` is not in the cache. ``what`` names the weights for the message,
    ``options`` the flags that replace them."""
    local = cached(name)
    if local is not None:
        return local
    if offline():
        raise MissingWeightsError(
            f"{what} {name!r} are not in the Hugging Face cache and the Hub is offline (HF_HUB_OFFLINE=1): download "
            f"them where the Hub is reachable (`huggingface-cli download {name}`, into the cache HF_HOME points at), "
            f"or pass {options}")
    return name
