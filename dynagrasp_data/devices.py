"""The torch devices a command may be asked for, checked before any work starts."""

from __future__ import annotations

import re


def check_device(device: str, flag: str = "--device") -> str:
    """``device`` if this machine has it: ``cpu``, ``cuda`` / ``cuda:N`` (with CUDA available), ``mps``;
    ValueError naming the value and what this machine offers otherwise."""
    import torch

    offers = ["cpu"] + (["cuda"] if torch.cuda.is_available() else []) + \
        (["mps"] if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available() else [])
    m = re.fullmatch(r"(cpu|cuda|mps)(?::(\d+))?", device)
    if m is None:
        raise ValueError(f"{flag} {device!r} is not a torch device; this machine offers: {', '.join(offers)}")
    kind, index = m.group(1), m.group(2)
    if kind not in offers:
        raise ValueError(f"{flag} {device!r}: this machine has no {kind.upper()} device; it offers: {', '.join(offers)}")
    if kind == "cuda" and index is not None and int(index) >= torch.cuda.device_count():
        raise ValueError(f"{flag} {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device
