"""The base-policy registry: which frozen policies DynaWM can sit on, and how to load one.

=========  ===========================  =====================  ===============================================
name       lerobot type / kind          published base         fine-tune budget (paper): fine / coarse epochs
=========  ===========================  =====================  ===============================================
smolvla    ``smolvla``                  lerobot/smolvla_base   4-5 / 0.5
xvla       ``xvla``                     lerobot/xvla-base      4-5 / 0.5
pi0        ``pi0``                      lerobot/pi0_base       2-3 / 0.5
pi05       ``pi05``                     lerobot/pi05_base      2-3 / 0.5
act        ``act`` (from scratch)       -                      4-5 / 0.5   (trainable on a CPU)
diffusion  ``diffusion`` (from scratch) -                      4-5 / 0.5   (trainable on a CPU)
reactive   privileged diagnostic        -                      no weights (``fine`` = exact state,
                                                                            ``coarse`` = noisy state)
=========  ===========================  =====================  ===============================================

Checkpoints live in ``checkpoints/<name>/<fine|coarse>/`` in lerobot's layout (``pretrained_model/`` holding
``config.json``, ``model.safetensors`` and the processor files). A loaded checkpoint is *frozen*: eval mode,
``requires_grad=False``, and identified by :func:`checkpoint_hash` wherever it is used.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynagrasp_data.features import ACTION_DIM, ACTION_NAMES
from dynagrasp_data.registry import Registry

CHECKPOINT_KINDS = ("fine", "coarse")
DEFAULT_CHECKPOINT_ROOT = Path("checkpoints")


class MissingCheckpointError(FileNotFoundError):
    """No checkpoint where one was expected; the message says how to make one."""


class ChunkShapeError(ValueError):
    """A policy returned a chunk of the wrong horizon or action dimension, or non-finite values."""


@dataclass(frozen=True)
class BasePolicySpec:
    name: str
    kind: str  # "lerobot" or "privileged"
    lerobot_type: str | None
    base_checkpoint: str | None  # hub id of the published base checkpoint fine-tuning starts from
    fine_epochs: float
    coarse_epochs: float = 0.5
    extra: str = ""  # lerobot extra that brings its dependencies
    note: str = ""


BASE_POLICIES: Registry[BasePolicySpec] = Registry("base policy")
for _spec in (
    BasePolicySpec("smolvla", "lerobot", "smolvla", "lerobot/smolvla_base", 4.5, extra="smolvla"),
    BasePolicySpec("xvla", "lerobot", "xvla", "lerobot/xvla-base", 4.5, extra="xvla",
                   note="X-VLA's default action head is 20-D (ee6d); fine-tune with --policy.action_mode=auto"),
    BasePolicySpec("pi0", "lerobot", "pi0", "lerobot/pi0_base", 2.5, extra="pi"),
    BasePolicySpec("pi05", "lerobot", "pi05", "lerobot/pi05_base", 2.5, extra="pi"),
    BasePolicySpec("act", "lerobot", "act", None, 4.5),
    BasePolicySpec("diffusion", "lerobot", "diffusion", None, 4.5, extra="diffusion"),
    BasePolicySpec("reactive", "privileged", None, None, 0.0,
                   note="aims at where the target is now; coarse adds observation noise"),
):
    BASE_POLICIES.add(_spec.name, _spec)


def check_ckpt_kind(ckpt: str) -> str:
    if ckpt not in CHECKPOINT_KINDS:
        import difflib

        close = difflib.get_close_matches(ckpt, CHECKPOINT_KINDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"checkpoint kind must be one of {CHECKPOINT_KINDS}, got {ckpt!r}{hint}")
    return ckpt


def checkpoint_dir(vla: str, ckpt: str, root: str | Path = DEFAULT_CHECKPOINT_ROOT) -> Path:
    BASE_POLICIES.get(vla)
    return Path(root) / vla / check_ckpt_kind(ckpt)


def resolve_policy_path(vla: str, ckpt: str, policy_path: str | Path | None = None,
                        root: str | Path = DEFAULT_CHECKPOINT_ROOT) -> Path | str:
    """A local ``pretrained_model`` directory or a hub id for ``vla``/``ckpt``; raises if there is none."""
    spec = BASE_POLICIES.get(vla)
    check_ckpt_kind(ckpt)
    if spec.kind == "privileged":
        raise ValueError(f"{vla!r} has no weights to load")
    if policy_path is not None:
        return check_policy_path(policy_path)
    d = checkpoint_dir(vla, ckpt, root) / "pretrained_model"
    if (d / "HUB_ID").is_file():  # registered with `finetune-base --policy-path <hub id>`
        return (d / "HUB_ID").read_text().strip()
    if not (d / "config.json").is_file():
        raise MissingCheckpointError(
            f"no {vla} {ckpt} checkpoint at {d}; make one with `dynagrasp finetune-base --vla {vla} --ckpt {ckpt}` "
            "or point --policy-path at a lerobot checkpoint directory or hub id"
        )
    return d


_HUB_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*")


def check_policy_path(policy_path: str | Path) -> Path | str:
    """``--policy-path``: a local LeRobot pretrained model (a directory holding ``config.json`` and
    ``model.safetensors``, or one whose ``pretrained_model/`` does) as its Path, or a well-formed Hub id
    (``owner/name``) as a str; :class:`MissingCheckpointError` / ValueError naming the value otherwise."""
    p = Path(policy_path)
    if p.exists():
        for d in (p / "pretrained_model", p):
            if (d / "config.json").is_file() and (d / "model.safetensors").is_file():
                return d
        raise ValueError(f"--policy-path {policy_path} is not a LeRobot pretrained model (no config.json + "
                         "model.safetensors in it or in its pretrained_model/)")
    text = str(policy_path)
    if text.startswith((".", "/", "~")) or text.count("/") != 1:
        raise MissingCheckpointError(f"--policy-path {policy_path} does not exist (and is not a Hub id owner/name)")
    if not _HUB_ID.fullmatch(text):
        raise ValueError(f"--policy-path {policy_path!r} is neither a local directory nor a well-formed Hub id "
                         "(owner/name: letters, digits, '-', '_', '.')")
    return text  # a hub id: loaded by lerobot (needs network access to the Hub)


def short_hash(h: str, n: int = 12) -> str:
    """A checkpoint hash as messages and reports show it: the first ``n`` hex digits of a sha256, a named hash
    (``reactive-noise0.01``, ``expert``) whole, so two different ones never print alike."""
    h = str(h)
    return h[:n] if len(h) == 64 and all(c in "0123456789abcdef" for c in h) else h


def checkpoint_hash(path: str | Path) -> str:
    """sha256 over a checkpoint directory's files (names and bytes, sorted), or of a hub id string."""
    p = Path(path)
    h = hashlib.sha256()
    if not p.exists():
        h.update(f"hub:{path}".encode())
        return h.hexdigest()
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    for f in files:
        h.update(f.relative_to(p if p.is_dir() else p.parent).as_posix().encode())
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def check_chunk(chunk, horizon: int, who: str) -> np.ndarray:
    """``chunk`` as float32 (B, horizon, 7), or :class:`ChunkShapeError` saying what came back."""
    arr = chunk.detach().cpu().numpy() if hasattr(chunk, "detach") else np.asarray(chunk)
    if arr.ndim != 3:
        raise ChunkShapeError(f"{who} returned an action chunk of shape {arr.shape}; expected (batch, >= {horizon}, "
                              f"{ACTION_DIM})")
    if arr.shape[2] != ACTION_DIM:
        raise ChunkShapeError(
            f"{who} returned {arr.shape[2]}-D actions; dynagrasp needs {ACTION_DIM}-D {list(ACTION_NAMES)}. "
            "(X-VLA's default action_mode 'ee6d' is 20-D: fine-tune it with --policy.action_mode=auto, which trims the "
            "output to the dataset's 7-D action, or franka_joint7.)")
    if arr.shape[1] < horizon:
        raise ChunkShapeError(f"{who} returned a chunk of {arr.shape[1]} steps; at least H={horizon} are needed "
                              "(raise the policy's chunk_size / n_action_steps)")
    arr = arr[:, :horizon].astype(np.float32)
    if not np.all(np.isfinite(arr)):
        raise ChunkShapeError(f"{who} returned NaN/inf actions; refusing to cache them")
    return arr
