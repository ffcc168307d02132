"""The base-policy protocol, the one registry of base policies, and how a checkpoint is found and identified.

A base policy is one object that serves both of its users (:class:`BasePolicy`):

* caching (``dynagrasp cache-chunks``): :meth:`BasePolicy.cache_shards` turns the frames of the recorded datasets into
  the chunks the chunk store holds, shard by shard;
* evaluation (``dynagrasp eval``, recovery collection): ``reset(env, seed)``, ``chunk(env, obs, info)`` for the live
  state, ``advance(n)`` after ``n`` of the chunk's actions ran; ``needs_images`` says whether it reads pixels.

Both go through the same per-frame code (the lerobot policies' ``chunk_batch``, the reactive policy's
``chunk_from_env``), so a chunk cached for a frame is the chunk evaluation computes at that state (tested).

Everything about one policy lives in its :class:`PolicySpec`, registered in :data:`POLICIES` by the policy's own
module: its builder, whether it has weights (a lerobot checkpoint per ``fine`` / ``coarse``), whether it can be cached
(``expert`` and ``random`` are evaluation-only sanity checks), its lerobot training flags and CPU-cost knobs, its
per-checkpoint settings (the reactive policy's observation noise) and its one-line help, which the CLI shows.
Adding a policy is one module (or one test file) that defines the class and calls ``POLICIES.add``.

Checkpoints live in ``checkpoints/<name>/<fine|coarse>/`` in lerobot's layout (``pretrained_model/`` holding
``config.json``, ``model.safetensors`` and the processor files). A loaded checkpoint is *frozen*: eval mode,
``requires_grad=False``, and identified by :func:`checkpoint_hash` wherever it is used.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from dynagrasp_data.features import ACTION_DIM, ACTION_NAMES
from dynagrasp_data.paths import CHECKPOINT_ROOT
from dynagrasp_data.registry import Registry

CHECKPOINT_KINDS = ("fine", "coarse")
DEFAULT_CHECKPOINT_ROOT = CHECKPOINT_ROOT


class MissingCheckpointError(FileNotFoundError):
    """No checkpoint where one was expected; the message says how to make one."""


class DamagedCheckpointError(ValueError):
    """A checkpoint whose files are not those its record describes (changed, truncated or damaged)."""


class ChunkShapeError(ValueError):
    """A policy returned a chunk of the wrong horizon or action dimension, or non-finite values."""


class BasePolicy(Protocol):
    """What caching and evaluation call on a frozen base policy (built by :meth:`PolicyRef.build`)."""

    type: str  # what the chunk store's provenance records (a lerobot policy type, "reactive", ...)
    hash: str  # the checkpoint's identity (:func:`checkpoint_hash`, or a named setting such as ``reactive-noise0.01``)
    needs_images: bool  # False: evaluation may skip rendering (~90 % of a control step) when nothing else needs pixels

    def reset(self, env, seed: int) -> None:
        """Start an evaluation episode: re-seed whatever the policy draws, from the episode's seed alone."""

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        """(1, H, 7) float32: the chunk for the env's current state (``obs``/``info`` from its last step)."""

    def advance(self, n: int) -> None:
        """The first ``n`` actions of the last chunk were executed."""

    # A policy that reads past observations (a lerobot checkpoint with an observation history) also has
    # ``frame_offsets`` ((T,) non-positive control-step offsets, oldest first) and ``observe(step, obs)``, which the
    # evaluation loop calls with every observation those offsets reach (rendered for it): :func:`reads_history`. A
    # policy that also reads the observations of fixed steps of the episode lists them in ``fixed_frames``.

    def cache_shards(self, refs: list, store, shards: list[int], *, batch_size: int, num_workers: int,
                     on_rows: Callable[[int], None]) -> Iterator[tuple[int, np.ndarray]]:
        """(shard, its chunks (rows, H, 7)) for each of ``shards`` of the chunk store ``store`` over the datasets
        ``refs``, each row a function of (checkpoint, row) alone; ``on_rows(n)`` as rows are done."""


@dataclass(frozen=True)
class PolicySpec:
    """Everything about one base policy (see the module docstring); picklable, so spawned workers build it."""

    name: str
    help: str  # one line: what it is (the CLI's --vla help, the docs' table)
    builder: Callable[..., BasePolicy]  # builder(ref: PolicyRef, device: str) -> BasePolicy (a module-level callable)
    weights: bool = False  # True: a lerobot checkpoint per fine / coarse, found by resolve_policy_path
    cacheable: bool = True  # False: evaluation only (nothing is cached or trained for it; --ckpt changes nothing)
    settings: Mapping[str, Any] = field(default_factory=dict)  # per checkpoint kind (fine / coarse)
    hash_format: str = "{name}"  # the identity of a policy without weights, formatted with name, ckpt, setting
    # lerobot training (policies with weights; ``finetune-base``)
    lerobot_type: str | None = None
    base_checkpoint: str | None = None  # hub id of the published base checkpoint fine-tuning starts from
    fine_epochs: float = 0.0
    coarse_epochs: float = 0.5
    extra: str = ""  # lerobot extra that brings its dependencies
    train_flags: tuple[str, ...] = ()  # lerobot-train flags that make its chunks H x 7 with one observation
    cost_knobs: Mapping[str, str] = field(default_factory=dict)  # FinetuneConfig field -> lerobot-train flag format
    #: lerobot type trained instead when ``--obs-steps`` / ``--obs-stride`` ask for an observation history (its
    #: ``n_obs_steps`` frames ``obs_stride`` control steps apart); None: the policy sees one frame
    history_type: str | None = None
    #: trains the checkpoint instead of lerobot-train, named ``"module:function"`` (imported by ``finetune-base``, so
    #: a policy never imports the training jobs above it): function(cfg: FinetuneConfig, dest: Path, log) -> its
    #: pretrained_model directory (a module-level callable); None: ``lerobot-train`` with the fields above
    trainer: str | None = None
    #: reads the simulator's state (not a deployable policy): its rows are controls, labelled so, never averaged with
    #: the learned bases'
    privileged: bool = False
    #: the benchmark's ceiling (the scripted expert that collected the demonstrations): the report sets its rates
    #: beside Tables 1 and 2 instead of pairing it with a DynaWM
    ceiling: bool = False
    note: str = ""

    def setting(self, ckpt: str) -> Any:
        return self.settings.get(check_ckpt_kind(ckpt))

    def weightless_hash(self, ckpt: str) -> str:
        return self.hash_format.format(name=self.name, ckpt=ckpt, setting=self.setting(ckpt))


POLICIES: Registry[PolicySpec] = Registry("base policy")


def fork_policy(policy):
    """A policy for another episode run beside ``policy``'s: the same frozen weights, its own episode state
    (``policy.fork()`` where the policy defines it; a shallow copy otherwise, for policies whose ``reset`` replaces
    every per-episode attribute)."""
    import copy

    return policy.fork() if hasattr(policy, "fork") else copy.copy(policy)


def chunk_many(policies: list, envs: list, obss: list[dict], infos: list[dict]) -> np.ndarray:
    """(B, H, 7): the chunk of every episode that replans now, ``policies`` being forks of one policy (one per
    episode): one batched call where the policy's class has ``chunk_many``, else one ``chunk`` per episode."""
    batched = getattr(type(policies[0]), "chunk_many", None)
    if batched is not None:
        return np.asarray(batched(policies, envs, obss, infos), np.float32)
    return np.concatenate([p.chunk(e, o, i) for p, e, o, i in zip(policies, envs, obss, infos, strict=True)])


def frame_offsets(policy) -> tuple[int, ...]:
    """The control-step offsets (oldest first) of the observations ``policy``'s chunk reads; (0,) for the current
    observation alone (every policy without ``frame_offsets``)."""
    return tuple(getattr(policy, "frame_offsets", (0,)))


def reads_history(policy) -> bool:
    """Whether ``policy`` reads observations before the current one (and so must be shown them: ``observe``)."""
    return frame_offsets(policy) != (0,)


@dataclass(frozen=True)
class PolicyRef:
    """A resolved base policy: what a process needs to build it (picklable, checked once in the main process)."""

    spec: PolicySpec
    ckpt: str
    path: str | None  # lerobot checkpoint dir or hub id (policies with weights)
    hash: str

    @property
    def vla(self) -> str:
        return self.spec.name

    @property
    def setting(self) -> Any:
        return self.spec.setting(self.ckpt)

    def build(self, device: str = "cpu") -> BasePolicy:
        return self.spec.builder(self, device)


def resolve_policy(vla: str, ckpt: str, policy_path: str | Path | None = None,
                   checkpoint_root: str | Path = DEFAULT_CHECKPOINT_ROOT, *, cacheable: bool = False) -> PolicyRef:
    """Check ``vla`` / ``ckpt`` and find the checkpoint (``UnknownNameError``, ``ValueError`` or
    :class:`MissingCheckpointError` saying what is wrong) without loading any weights. ``cacheable``: refuse the
    evaluation-only policies."""
    spec = cacheable_spec(vla) if cacheable else POLICIES.get(vla)
    check_ckpt_kind(ckpt)
    if spec.weights:
        path = resolve_policy_path(vla, ckpt, policy_path, checkpoint_root)
        return PolicyRef(spec, ckpt, str(path), verified_hash(path))  # refused here when it changed since it was trained
    if policy_path is not None:
        raise ValueError(f"--policy-path is for lerobot checkpoints; {vla!r} has no weights")
    return PolicyRef(spec, ckpt, None, spec.weightless_hash(ckpt))


def cacheable_spec(vla: str) -> PolicySpec:
    """The spec of ``vla`` if its chunks can be cached (and DynaWM trained on them); ``UnknownNameError`` or
    ``ValueError`` naming the ones that can otherwise."""
    spec = POLICIES.get(vla)
    if not spec.cacheable:
        have = ", ".join(n for n in POLICIES.names() if POLICIES.get(n).cacheable)
        raise ValueError(f"{vla!r} is an evaluation-only sanity check: it has no chunks to cache or train on "
                         f"(policies that do: {have})")
    return spec


def policy_help(cacheable: bool = False, weights: bool = False) -> str:
    """The CLI's ``--vla`` help, from the registry: the names of the policies that can be cached (``cacheable``) or
    fine-tuned (``weights``), or all of them."""
    specs = [POLICIES.get(n) for n in POLICIES.names()]
    names = [s.name for s in specs if (s.cacheable or not cacheable) and (s.weights or not weights)]
    return "base policy: " + ", ".join(names)


def check_ckpt_kind(ckpt: str) -> str:
    if ckpt not in CHECKPOINT_KINDS:
        import difflib

        close = difflib.get_close_matches(ckpt, CHECKPOINT_KINDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"checkpoint kind must be one of {CHECKPOINT_KINDS}, got {ckpt!r}{hint}")
    return ckpt


def checkpoint_dir(vla: str, ckpt: str, root: str | Path = DEFAULT_CHECKPOINT_ROOT) -> Path:
    POLICIES.get(vla)
    return Path(root) / vla / check_ckpt_kind(ckpt)


def resolve_policy_path(vla: str, ckpt: str, policy_path: str | Path | None = None,
                        root: str | Path = DEFAULT_CHECKPOINT_ROOT) -> Path | str:
    """A local ``pretrained_model`` directory or a hub id for ``vla``/``ckpt``; raises if there is none."""
    spec = POLICIES.get(vla)
    check_ckpt_kind(ckpt)
    if not spec.weights:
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


def check_policy_path(policy_path: str | Path, flag: str = "--policy-path") -> Path | str:
    """``--policy-path`` (or the option ``flag``): a local LeRobot pretrained model (a directory holding
    ``config.json`` and ``model.safetensors``, or one whose ``pretrained_model/`` does) as its Path, or a well-formed
    Hub id (``owner/name``) as a str; :class:`MissingCheckpointError` / ValueError naming the value otherwise."""
    p = Path(policy_path)
    if p.exists():
        for d in (p / "pretrained_model", p):
            if (d / "config.json").is_file() and (d / "model.safetensors").is_file():
                return d
        raise ValueError(f"{flag} {policy_path} is not a LeRobot pretrained model (no config.json + "
                         "model.safetensors in it or in its pretrained_model/)")
    text = str(policy_path)
    if text.startswith((".", "/", "~")) or text.count("/") != 1:
        raise MissingCheckpointError(f"{flag} {policy_path} does not exist (and is not a Hub id owner/name)")
    if not _HUB_ID.fullmatch(text):
        raise ValueError(f"{flag} {policy_path!r} is neither a local directory nor a well-formed Hub id "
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


def verified_hash(path: str | Path) -> str:
    """:func:`checkpoint_hash` of a local checkpoint directory, checked against the hash ``finetune-base`` recorded
    beside it (``<dir>/../training_record.json``, where there is one): a checkpoint that changed since it was trained
    is :class:`DamagedCheckpointError`, before any of its weights are read."""
    h = checkpoint_hash(path)
    record = Path(path).parent / "training_record.json"
    if Path(path).is_dir() and record.is_file():
        try:
            want = json.loads(record.read_text()).get("hash")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            raise DamagedCheckpointError(f"{record} is unreadable: restore it, or retrain the checkpoint with "
                                         "`dynagrasp finetune-base ... --overwrite`") from None
        if want and want != h:
            raise DamagedCheckpointError(
                f"{path} is not the checkpoint {record.name} describes (its files hash to {short_hash(h)}, the record "
                f"says {short_hash(want)}): a file changed or is damaged; restore it, or retrain it with "
                "`dynagrasp finetune-base ... --overwrite`")
    return h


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
