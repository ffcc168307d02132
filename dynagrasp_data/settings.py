"""The one "is this the same setting?" comparison of the jobs that refuse to mix settings.

``collect`` (a dataset's features and codec), ``cache-chunks`` and ``cache-frames`` (a store's provenance),
``train --resume`` (a run's recipe) and ``eval`` (a results directory's setting) each keep what they were made with
and refuse to continue or overwrite with something else; :func:`setting_diff` lists what differs, one readable line
per field, for their one-line errors.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def setting_diff(have: Mapping[str, Any], want: Mapping[str, Any], keys: Iterable[str] | None = None, *,
                 have_name: str = "there", want_name: str = "now", prefix: str = "") -> list[str]:
    """``"<prefix><key>: <have_name> <old!r>, <want_name> <new!r>"`` for every key (``keys``, or all keys of
    either side, sorted) whose values differ; empty when the settings agree."""
    names = list(keys) if keys is not None else sorted(set(have) | set(want))
    return [f"{prefix}{k}: {have_name} {have.get(k)!r}, {want_name} {want.get(k)!r}" for k in names
            if have.get(k) != want.get(k)]
