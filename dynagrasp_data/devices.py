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


def machine() -> dict:
    """What decides a run's floating-point results beyond its recipe and data, for ``run.json``: the CPU model, the
    instruction set torch's CPU kernels dispatch to (``AVX2``, ``AVX512``, ...: they round differently, so two
    machines can train the same recipe on the same bytes to other weights), torch's version and the CUDA device."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None}
