"""Where things live by default: every path convention of the project, in one place.

The default layout of a working directory (each command's ``--out`` / ``--cache`` / ``--checkpoints`` overrides
its part)::

    data/dynagrasp/<task>/              collect: one LeRobot dataset per task
    checkpoints/<vla>/<ckpt>/           finetune-base: a base checkpoint, its pretrained_model/ and training record
    caches/<vla>-<ckpt>.zarr            cache-chunks: the chunk store of one base checkpoint
    caches/frames-<S>px.zarr            cache-frames: the frame cache at S px
    caches/target-state.zarr            cache-targets: the target-state labels
    runs/<vla>-<ckpt>-<variant>/        train: one DynaWM run (its checkpoints/ inside)
    results/<vla>-<ckpt>-<tag>/         eval: one setting's results directory

A store's ``--out`` is a folder (the store is named as above inside it) or a path ending in ``.zarr`` (the store
itself).
"""

from __future__ import annotations

from pathlib import Path

DATA_ROOT = Path("data/dynagrasp")
CHECKPOINT_ROOT = Path("checkpoints")
CACHE_DIR = Path("caches")
RUNS_DIR = Path("runs")
RESULTS_DIR = Path("results")
#: a base checkpoint's lerobot files, inside its checkpoint directory
PRETRAINED = "pretrained_model"
TARGETS_STORE = "target-state.zarr"


def store_at(out: str | Path, name: str) -> Path:
    """``out`` itself when it ends in ``.zarr``, else the store ``name`` inside the folder ``out``."""
    out = Path(out)
    return out if out.suffix == ".zarr" else out / name


def chunk_store_name(vla: str, ckpt: str) -> str:
    return f"{vla}-{ckpt}.zarr"


def frames_store_name(size: int) -> str:
    return f"frames-{size}px.zarr"


def run_name(vla: str, ckpt: str, variant: str) -> str:
    """A DynaWM run's default name; :func:`run_tag` reads it back."""
    return f"{vla}-{ckpt}-{variant}"


def run_tag(run: str | Path, vla: str, ckpt: str) -> str:
    """What a run directory's name adds to its base policy's (``runs/act-coarse-full`` -> ``full``)."""
    return Path(run).resolve().name.removeprefix(f"{vla}-{ckpt}-")


def results_name(vla: str, ckpt: str, tag: str) -> str:
    return f"{vla}-{ckpt}-{tag}"
