"""``dynagrasp train``: fit DynaWM to one frozen base policy, from its chunk store and the demonstrations.

Inputs are read directly (no export step): the LeRobot task datasets under ``root`` and the chunk store
``caches/<vla>-<ckpt>.zarr``, whose provenance must match the datasets on disk (fingerprint, episodes, frames) and the
``--vla`` / ``--ckpt`` asked for, or the job refuses to start (:func:`dynagrasp_data.model.data.check_store`).
Samples and the split by episode: :mod:`dynagrasp_data.model.data`.

Recipe, one for every base policy (separate weights per base policy: the run directory is per vla-ckpt-variant):
  * flow matching as in ``dynawm.py`` (tau = 1 is data), loss on the unpadded action steps only;
  * AdamW (betas 0.9 / 0.95; weight decay on weight matrices only, not on biases, norms or 1-D tokens), linear
    warm-up over ``warmup_steps`` then cosine decay to ``min_lr_ratio * lr`` at ``steps`` (:func:`lr_factor`);
  * gradient clipping at ``grad_clip`` (global L2 norm); ``precision``: bf16 autocast where CUDA supports bf16, fp32
    elsewhere, unless set (``bf16`` runs the same autocast on the CPU, the CUDA path's code on any machine);
  * ``batch_size`` is per process: the global batch is ``batch_size x processes``;
  * optional, beyond the paper: ``aux_target`` > 0 adds ``aux_target x`` an auxiliary MSE asking the video tokens for
    the task target's x, y, vx, vy (privileged labels of ``dynagrasp cache-targets``, standardised on the training
    rows) through a linear head on the tokens pooled per view and time slice (:class:`TargetHead`, the probe's
    readout). The head lives in the training state only; checkpoints hold DynaWM as without it. DynaWM's gradient and
    the head's are clipped apart (``grad_clip`` each; with one global norm a weight of 1 had the head's gradient, norm
    2-8, scale every DynaWM update down 3-8x); ``grad_norm`` is DynaWM's; the logged ``loss`` is the flow term,
    ``aux_loss`` the head's MSE.

Normalisation convention (stated once, here): DynaWM's per-dimension normalisers ``(x - mean) / std`` are fitted once,
before step 0, on the TRAINING episodes only: the action normaliser on the cached base chunks (all H steps) together
with the demonstrated chunks (their unpadded steps) at the same rows, the state normaliser on the states at those
rows; at most ``stats_rows`` rows, evenly spaced through the training rows; std floored at ``norm_eps`` (1e-3, see
:class:`TrainConfig`). The statistics are buffers of the model (saved in ``model.safetensors``) and are also written,
readable, to ``normalization.json``.

Validation (every ``val_every`` steps and at the end): on a fixed set of held-out rows (``--val-fraction`` of each
dataset's episodes; with 0, on training rows, marked ``"on": "train"``), the flow loss with seeded noise and the
action error of the regenerated chunk against the demonstration next to the same error of the raw base chunk
(:meth:`TrainJob.validate`). Loading: ``num_workers`` DataLoader workers started with the ``spawn`` context (a worker
forked from a process that has decoded video fails), ``prefetch_factor`` batches each.

Several processes: ``torchrun --nproc-per-node N -m cli.main train ...`` or
``accelerate launch --multi_gpu --num_processes N -m cli.main train ...`` (DDP through accelerate; on a machine
without CUDA the processes use gloo on the CPU). Each rank reads its own slice of every global batch.

Run directory (``runs/<vla>-<ckpt>-<variant>``)::

    run.json           recipe, world size, precision, machine (CPU, torch's kernel ISA, torch), model config, data
                       (store provenance, datasets, split)
    metrics.jsonl      one JSON object per line: {"event": "train", step, loss, lr, grad_norm, samples_per_s, ...}
                       and {"event": "val", step, on, val_loss, err_*, pos_mm_*, rot_mrad_*, grip_acc_*, grip_switch_acc_*}
                       (* = dynawm | base; see TrainJob.validate)
    checkpoints/step-NNNNNNN/
        config.json, model.safetensors    DynaWM.save_pretrained (weights + normaliser buffers; with --ema, the
                                          moving average of the weights)
        normalization.json                the normaliser statistics and the convention
        provenance.json                   the chunk store's provenance, the datasets, the split, the recipe
        training_state.pt                 step, optimizer and LR-scheduler state (for --resume); with --ema, the
                                          trained weights; with --aux-target, the target head
    checkpoints/last -> step-NNNNNNN

Determinism and resume: the model is initialised from ``seed``; the batches of step ``s`` are a function of
``(seed, s, rank)`` (:class:`~dynagrasp_data.model.data.StepBatchSampler`) and so is the flow noise of step ``s``,
so a run stopped after a checkpoint and resumed with ``--resume`` continues the step count, the LR schedule, the
data order and the losses of a run that never stopped. Resuming refuses a changed recipe or changed data.
"""

from __future__ import annotations

import copy
import datetime as _dt
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from dynagrasp_data.devices import machine
from dynagrasp_data.features import ACTION, ACTION_NAMES, DEFAULT_N_ACTION_STEPS, OBS_STATE, STATE_NAMES
from dynagrasp_data.files import write_json
from dynagrasp_data.model.config import DEFAULT_VARIANT, MOTIONS, SIZES, VARIANTS, DynaWMConfig, make_config
from dynagrasp_data.model.data import (
    ACTION_IS_PAD,
    BASE_CHUNK,
    TARGET_STATE,
    VIDEO,
    StepBatchSampler,
    TrainingSources,
    WindowDataset,
    open_sources,
)
from dynagrasp_data.model.dynawm import DynaWM
from dynagrasp_data.paths import CACHE_DIR, DATA_ROOT, RUNS_DIR, chunk_store_name, run_name
from dynagrasp_data.policies import cacheable_spec, check_ckpt_kind
from dynagrasp_data.progress import OnEvent, Reporter
from dynagrasp_data.settings import setting_diff

RUN_FORMAT = "dynawm-run/1"
#: a closed-loop validator: validator(checkpoint, *, vla, ckpt, tasks, episodes, policy_path, latency_steps, workers,
#: out) -> (the episode records of both arms on the validation seeds, seconds); training never imports evaluation,
#: which is handed in (:func:`dynagrasp_data.eval.job.closed_loop_validation`)
ClosedLoop = Callable[..., tuple[list[dict], float]]
_JSON = {"indent": 1, "default": str, "durable": False}  # how the run's JSON files are written (write_json)
RUN_FILE, METRICS_FILE, CHECKPOINTS = "run.json", "metrics.jsonl", "checkpoints"
STATE_FILE, NORM_FILE, PROVENANCE_FILE = "training_state.pt", "normalization.json", "provenance.json"
NORMALIZATION = ("per-dimension (x - mean) / std (std floored at norm_eps); actions: cached base chunks (all H "
                 "steps) together with the demonstrated chunks (unpadded steps); state: the states; training episodes "
                 "only, at most stats_rows rows evenly spaced")
#: Recipe fields added after runs were made, with the value a run that does not record them had.
RECIPE_ADDED = {"latency_steps": 0, "init_from": None, "ema": 0.0, "takeover_skip": 0, "motion": "none", "aux_target": 0.0,
                "video_weights": None, "schedule_steps": None}
#: Recipe fields a resumed run must share with the run it continues.
RECIPE = ("vla", "ckpt", "tasks", "size", "variant", "frame_stride", "motion", "latency_steps", "steps", "batch_size", "lr",
          "weight_decay", "warmup_steps", "min_lr_ratio", "grad_clip", "seed", "split_seed", "val_fraction", "stats_rows",
          "norm_eps", "init_from", "ema", "takeover_skip", "aux_target", "video_weights", "schedule_steps")
#: What ``train`` runs for a size where a flag is not given: the measured recipe. ``cpu`` (the default without CUDA):
#: 1,500 steps of a 4,500-step cosine at 3e-4, warm-up 200, history frames 3 steps apart, the recipe behind the
#: results page's DynaWM rows (docs/reproduce.md, section 6). The others (``paper``, the default with CUDA): 30,000
#: steps at 1e-4, warm-up min(1000, steps / 20), the size's own frame stride.
SIZE_RECIPES = {
    "cpu": {"steps": 1500, "schedule_steps": 4500, "lr": 3e-4, "warmup_steps": 200, "frame_stride": 3},
    "paper": {"steps": 30_000, "lr": 1e-4},
    "small": {"steps": 30_000, "lr": 1e-4},
    "debug": {"steps": 30_000, "lr": 1e-4},
}


def default_size() -> str:
    """The size ``train`` builds unless told: ``paper`` where CUDA is, ``cpu`` (the CPU recipe) elsewhere."""
    return "paper" if torch.cuda.is_available() else "cpu"


@dataclass
class TrainConfig:
    """One ``dynagrasp train`` run. The CLI has one flag per field with the same default (``--task`` sets ``tasks``;
    ``tests/cli/test_flags.py`` keeps them in step), except the fields in ``INTERNAL``, which only the library sets."""

    INTERNAL: ClassVar[tuple[str, ...]] = ("min_lr_ratio", "split_seed", "prefetch_factor", "stats_rows")

    vla: str
    ckpt: str = "coarse"
    root: Path = DATA_ROOT
    tasks: list[str] = field(default_factory=list)  # task names; empty: every dataset under root
    cache: Path | None = None  # the chunk store; None: caches/<vla>-<ckpt>.zarr
    size: str | None = None  # None: default_size() (paper with CUDA, cpu without)
    variant: str = DEFAULT_VARIANT
    #: control steps between the video history's frames (None: the size's recipe, 3 for cpu, else the size's, 1 = the paper's)
    frame_stride: int | None = None
    #: the video encoder's per-frame input: ``none`` (RGB, the paper) or ``diff`` (RGB and the difference from the
    #: oldest history frame; from-scratch encoders); None: the size's
    motion: str | None = None
    #: the video encoder's starting weights: None, the size's (the paper size's pretrained V-JEPA 2 ViT-L, by hub id;
    #: from scratch for the others); "random", the size's architecture with random weights (no download); or a
    #: local path or hub id of a V-JEPA 2 checkpoint of that architecture
    video_weights: str | None = None
    #: the frame cache (``dynagrasp cache-frames``); None: ``frames-<crop>px.zarr`` beside the chunk store when it
    #: exists, else frames are decoded from the videos
    frames: Path | None = None
    frame_cache: bool = True  # False: decode the videos even where a frame cache is there
    #: K of the closed loop this DynaWM is for: its targets are the demonstrated chunk K steps after the observation
    #: plus the held steps' motion (:meth:`~dynagrasp_data.model.data.WindowDataset._target`); 0: the paper's
    latency_steps: int = 0
    #: recovery episodes (``collect --source recovery``): also drop the first k expert frames after the takeover from
    #: the targets (the expert re-planning from the arm's state); 0: every expert frame is a target
    takeover_skip: int = 0
    #: weight of the auxiliary target-state loss (see the module docstring; needs a variant with vision and a
    #: target-state store); 0: none, the paper
    aux_target: float = 0.0
    #: the target-state store (``dynagrasp cache-targets``); None: ``target-state.zarr`` beside the chunk store
    targets: Path | None = None
    steps: int | None = None  # optimizer steps of the run; None: the size's recipe (SIZE_RECIPES)
    #: length of the warm-up + cosine schedule the steps follow (the run may stop before its end); None: the size's
    #: recipe, else ``steps``
    schedule_steps: int | None = None
    batch_size: int = 32  # per process
    lr: float | None = None  # peak learning rate; None: the size's recipe
    weight_decay: float = 0.01
    warmup_steps: int | None = None  # None: min(1000, steps // 20)
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    #: decay of an exponential moving average of the weights, updated after every step (warmed up as
    #: min(ema, (1 + n) / (10 + n)) at step n); checkpoints, validation and closed-loop validation use the average, the
    #: training state keeps the trained weights. 0: none (checkpoints hold the trained weights).
    ema: float = 0.0
    seed: int = 0
    split_seed: int = 0  # the held-out episodes depend on this, not on seed
    val_fraction: float = 0.1  # of each dataset's episodes, held out; 0: validate on the training episodes
    val_every: int = 1000
    val_samples: int = 256  # evenly spaced through the held-out rows, the same at every validation
    save_every: int = 1000
    keep_checkpoints: int = 2
    log_every: int = 10
    #: DataLoader worker processes (spawned) decoding video; 0 decodes in the training process.
    num_workers: int = 2
    #: torch threads of the training process (None: torch's, one per core). 1 where other jobs share the cores: an
    #: oversubscribed thread pool spin-waits for descheduled threads (measured here: ~6x fewer samples/s, see
    #: ``bench/bench_threads.py``). Float sums may run in another order on another count; not part of the recipe
    #: (``run.json`` records the count of the run's first invocation).
    torch_threads: int | None = None
    #: "bf16" (autocast, as on CUDA) | "no" (fp32); None: bf16 where CUDA supports it, fp32 elsewhere
    precision: str | None = None
    prefetch_factor: int = 2  # batches in flight per worker
    stats_rows: int = 20_000
    #: Floor of the normalisers' std (overrides the size's ``norm_eps``, saved in the model config). Some action
    #: dimensions are almost constant (on base-2 / speed-1 the yaw command is 0 at 98 % of the steps and at most
    #: 6.5e-4 rad): a floor of 1e-6 turns those rare values into |z| ~ 45 and the flow loss into a loss on them;
    #: 1e-3 (1 mm or 1 mrad per 33 ms step) keeps them at unit scale and leaves every dimension that moves untouched.
    norm_eps: float = 1e-3
    out: Path | None = None  # None: runs/<vla>-<ckpt>-<variant>
    #: start from this DynaWM checkpoint's weights and normalisers (a checkpoint dir or a run dir, as ``eval --dynawm``)
    #: instead of a fresh initialisation; the optimizer and schedule start fresh (fine-tuning). The recipe records
    #: the checkpoint's hash. None: from scratch.
    init_from: str | None = None
    resume: bool = False
    stop_after: int | None = None  # end this invocation (with a checkpoint) after this step; resume later
    #: closed-loop validation every N steps (at a checkpoint, and at the end): both arms on the validation seeds
    #: (900,000..), never the evaluation seeds; ``checkpoints/best`` points at the checkpoint whose DynaWM arm
    #: succeeded most (the earliest on ties). 0: none.
    closed_loop_every: int = 0
    closed_loop_episodes: int = 2  # per task
    closed_loop_latency: int | None = None  # K of the closed-loop validation (None: latency_steps)
    closed_loop_workers: int = 2  # episode processes (training waits meanwhile)

    def __post_init__(self) -> None:
        if self.size is None:
            self.size = default_size()
        SIZES.get(self.size)
        recipe = SIZE_RECIPES.get(self.size, SIZE_RECIPES["paper"])
        explicit_steps = self.steps is not None
        for name, value in recipe.items():
            # the schedule and its warm-up belong to the recipe's step count: another --steps sets its own
            if getattr(self, name) is None and not (name in ("schedule_steps", "warmup_steps") and explicit_steps):
                setattr(self, name, value)
        if self.schedule_steps is not None and self.schedule_steps == self.steps:
            self.schedule_steps = None  # the schedule is the run: recorded as before the field
        if self.schedule_steps is not None and self.schedule_steps < self.steps:
            raise ValueError(f"schedule_steps {self.schedule_steps} < steps {self.steps}: the schedule must span the run")
        if self.precision not in (None, "bf16", "no"):
            raise ValueError(f"--precision must be bf16 or no, got {self.precision!r}")
        cacheable_spec(self.vla)
        check_ckpt_kind(self.ckpt)
        SIZES.get(self.size)
        VARIANTS.get(self.variant)
        self.root = Path(self.root)
        self.tasks = list(self.tasks)
        self.cache = Path(self.cache) if self.cache is not None else CACHE_DIR / chunk_store_name(self.vla, self.ckpt)
        self.out = Path(self.out) if self.out is not None else RUNS_DIR / run_name(self.vla, self.ckpt, self.variant)
        if self.latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {self.latency_steps!r}")
        if self.takeover_skip < 0:
            raise ValueError(f"takeover_skip must be >= 0, got {self.takeover_skip!r}")
        if self.frame_stride is not None and self.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {self.frame_stride!r}")
        if self.frame_stride is None:
            self.frame_stride = SIZES.get(self.size).video.frame_stride
        if self.motion is None:
            self.motion = SIZES.get(self.size).video.motion
        if self.motion not in MOTIONS:
            raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.motion != "none" and not VARIANTS.get(self.variant).vision:
            raise ValueError(f"--motion {self.motion} needs a variant with vision; {self.variant!r} has none")
        if not (self.aux_target >= 0 and math.isfinite(self.aux_target)):
            raise ValueError(f"aux_target must be a finite weight >= 0, got {self.aux_target!r}")
        if self.aux_target and not VARIANTS.get(self.variant).vision:
            raise ValueError(f"--aux-target asks the video tokens for the target; {self.variant!r} has no vision")
        if self.warmup_steps is None:
            self.warmup_steps = min(1000, (self.schedule_steps or self.steps) // 20)
        for name in ("steps", "batch_size", "val_every", "val_samples", "save_every", "keep_checkpoints", "log_every",
                     "prefetch_factor", "stats_rows"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("lr", "grad_clip", "norm_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema must be in [0, 1), got {self.ema!r}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        if not 0 <= self.warmup_steps < self.steps:
            raise ValueError(f"warmup_steps must be in [0, steps={self.steps}), got {self.warmup_steps!r}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers!r}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads!r}")
        if self.closed_loop_latency is None:
            self.closed_loop_latency = self.latency_steps
        if self.closed_loop_every < 0 or self.closed_loop_episodes < 1 or self.closed_loop_latency < 0 \
                or self.closed_loop_workers < 1:
            raise ValueError("closed_loop_every must be >= 0, closed_loop_episodes and closed_loop_workers >= 1, "
                             "closed_loop_latency >= 0")
        if self.stop_after is not None and not 1 <= self.stop_after <= self.steps:
            raise ValueError(f"stop_after must be in [1, steps={self.steps}], got {self.stop_after!r}")
        self.model_config()  # validates the combination (e.g. a motion input with a pretrained encoder)

    def recipe(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in RECIPE}
        if self.init_from is not None:
            from dynagrasp_data.policies import checkpoint_hash

            out["init_from"] = checkpoint_hash(self.init_dir())
        return out

    def init_dir(self) -> Path:
        """The DynaWM checkpoint directory ``init_from`` names (``MissingDynaWMError`` saying what is wrong)."""
        from dynagrasp_data.model.dynawm import find_dynawm_dir

        return find_dynawm_dir(self.init_from, flag="--init-from")

    def model_config(self) -> DynaWMConfig:
        return make_config(self.size, self.variant, frame_stride=self.frame_stride, motion=self.motion,
                           norm_eps=self.norm_eps, video_weights=self.video_weights)

    def targets_path(self) -> Path:
        """The target-state store ``aux_target`` reads (see ``targets``)."""
        from dynagrasp_data.stores.targets import default_targets_path

        return Path(self.targets) if self.targets is not None else default_targets_path(Path(self.cache).parent)

    def frames_path(self) -> Path | None:
        """The frame cache to read (see ``frames``), or None to decode the videos."""
        from dynagrasp_data.stores.frames import default_frames_path

        if not self.frame_cache:
            return None
        if self.frames is not None:
            return Path(self.frames)
        auto = default_frames_path(Path(self.cache).parent, self.model_config().video.crop_size)
        return auto if auto.exists() else None


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """LR multiplier of optimizer step ``step`` (0-based): linear warm-up to 1 over ``warmup`` steps, then cosine
    decay to ``min_ratio`` at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def static_history(video: torch.Tensor) -> torch.Tensor:
    """(b, K, L, 3, H, W) -> the same shape with every frame the newest: the history without its motion."""
    return video[:, :, -1:].expand_as(video).contiguous()


def noise_seed(seed: int, step: int, rank: int, stream: int = 0) -> int:
    """The seed of the flow noise of one step on one rank (stream 1: validation batch ``step``)."""
    return int(np.random.SeedSequence([seed, stream, step, rank]).generate_state(1, np.uint64)[0] >> 1)


def resolve_tasks(root: Path, selector: str = "all") -> list[str]:
    """Task names for a CLI selector: ``all`` is every task with a dataset under ``root``."""
    from dynagrasp_data.collect.recorder import dataset_dirs
    from dynagrasp_data.sim.tasks import select_tasks

    names = select_tasks(selector)
    if selector == "all":
        present = {p.name for p in dataset_dirs(root)}
        names = [n for n in names if n in present]
        if not names:
            raise FileNotFoundError(f"no task datasets under {root}; collect some with `dynagrasp collect`")
    return names


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over ``model``'s parameters (the objective's: DynaWM's, then the target head's if any)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    rest = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    # fused: one kernel for all parameters (several times cheaper a step for size cpu; docs/results.md), same update rule
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}],
                             lr=cfg.lr, betas=(0.9, 0.95), fused=True)


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, partial(lr_factor, warmup=cfg.warmup_steps, total=cfg.schedule_steps or cfg.steps,
                           min_ratio=cfg.min_lr_ratio))


class TargetHead(nn.Module):
    """The auxiliary readout of ``aux_target``: video tokens (b, K*T'*P, D) -> pooled per view and time slice
    (b, K*T'*D) -> linear -> the target's standardised x, y, vx, vy (b, 4). ``mean`` / ``std`` (4,): the labels'
    statistics over the training rows."""

    def __init__(self, num_views: int, slices: int, width: int, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.num_views, self.slices = num_views, slices
        self.proj = nn.Linear(num_views * slices * width, 4)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-6).clone())

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, D = tokens.shape[0], tokens.shape[-1]
        pooled = tokens.reshape(b, self.num_views, self.slices, -1, D).mean(dim=3)  # (b, K, T', D)
        return self.proj(pooled.reshape(b, -1))  # (b, 4) standardised

    def standardise(self, target: torch.Tensor) -> torch.Tensor:
        return (target - self.mean) / self.std  # (b, 4)


class FlowObjective(nn.Module):
    """The training forward pass (what DDP wraps): a batch of samples -> DynaWM's flow-matching loss, plus
    ``aux_weight`` times the target head's MSE when there is a head (``last_flow`` / ``last_aux``: the two terms of
    the last call, detached)."""

    def __init__(self, model: DynaWM, head: TargetHead | None = None, aux_weight: float = 0.0):
        super().__init__()
        self.model, self.head, self.aux_weight = model, head, aux_weight
        self.last_flow: torch.Tensor | None = None
        self.last_aux: torch.Tensor | None = None

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        args = (batch[BASE_CHUNK], batch.get(VIDEO), batch[OBS_STATE], batch[ACTION])
        if self.head is None:
            return self.model.loss(*args, action_is_pad=batch[ACTION_IS_PAD], generator=generator)
        loss, tokens = self.model.loss(*args, action_is_pad=batch[ACTION_IS_PAD], generator=generator,
                                       return_tokens=True)
        aux = (self.head(tokens) - self.head.standardise(batch[TARGET_STATE])).pow(2).mean()
        self.last_flow, self.last_aux = loss.detach(), aux.detach()
        return loss + self.aux_weight * aux


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # a decoding worker does not need torch's thread pool


def _collate(items: list[dict[str, torch.Tensor]] | dict[str, Any]) -> dict[str, Any]:
    """A batch from a list of samples, or one already built by :class:`_Batches` as it is (runs in the worker)."""
    return items if isinstance(items, dict) else torch.utils.data.default_collate(items)


def _tensors(batch: dict[str, Any]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


class BatchLoader:
    """The training DataLoader, yielding batches of tensors (the workers send the small arrays as numpy)."""

    def __init__(self, loader: torch.utils.data.DataLoader):
        self.loader = loader
        self.dataset: WindowDataset = loader.dataset.data

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return map(_tensors, self.loader)


class _Batches(torch.utils.data.Dataset):
    """A :class:`WindowDataset` whose DataLoader fetches build whole batches (:meth:`WindowDataset.batch`)."""

    def __init__(self, data: WindowDataset):
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def __getitems__(self, indices: list[int]) -> dict[str, Any]:
        """The batch, its small arrays as numpy: a worker pickles those by value, while each tensor would travel
        as its own shared-memory segment, file descriptor and socket round trip; the video (built in shared memory)
        stays a tensor."""
        return {k: v if v.nbytes > 1 << 16 else v.numpy() for k, v in self.data.batch(indices).items()}


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path | None
    step: int
    status: str  # "trained" | "stopped" (stop_after) | "up-to-date" (a resumed run that was already complete)
    train: dict[str, Any] | None = None  # the last train record
    val: dict[str, Any] | None = None  # the last validation record
    model: DynaWM | None = None  # what the checkpoints hold (the moving average of the weights with ema)


class TrainJob:
    """Set up (everything that can be refused is checked here) and :meth:`run` one training run."""

    def __init__(self, cfg: TrainConfig, closed_loop: ClosedLoop | None = None):
        from accelerate import Accelerator

        from dynagrasp_data.datasets import dataset_refs

        self.cfg = cfg
        if cfg.closed_loop_every and closed_loop is None:
            raise ValueError("closed_loop_every needs a closed-loop validator: TrainJob(cfg, closed_loop=...), e.g. "
                             "dynagrasp_data.eval.job.closed_loop_validation (the CLI passes it)")
        self.validator = closed_loop
        if cfg.torch_threads is not None:
            torch.set_num_threads(cfg.torch_threads)
        cuda = torch.cuda.is_available()
        self.precision = cfg.precision or ("bf16" if cuda and torch.cuda.is_bf16_supported() else "no")
        from accelerate.state import AcceleratorState

        if AcceleratorState._shared_state and AcceleratorState().mixed_precision != self.precision:
            AcceleratorState._reset_state()  # a job in this process ran at another precision (accelerate keeps one)
        self.acc = Accelerator(cpu=not cuda, mixed_precision=self.precision)
        self.rank, self.world = self.acc.process_index, self.acc.num_processes
        self.run_dir = cfg.out
        tasks = cfg.tasks or resolve_tasks(cfg.root)
        self.sources: TrainingSources = open_sources(dataset_refs(cfg.root, tasks), cfg.cache, cfg.vla, cfg.ckpt,
                                                     cfg.val_fraction, cfg.split_seed, cfg.takeover_skip)
        self.recipe = {**cfg.recipe(), "tasks": tasks}
        self.data_record = self.sources.describe()
        self.frames = cfg.frames_path() if VARIANTS.get(cfg.variant).vision else None
        if self.frames is not None:
            from dynagrasp_data.stores.frames import FrameStore
            from dynagrasp_data.verify import check_frame_store, raise_if

            FrameStore.open(self.frames).check(self.sources.refs, size=cfg.model_config().video.crop_size)
            raise_if(check_frame_store(self.frames))  # files present (and raw chunks whole); cheap
        self.step = 0
        resume_from = self._check_run_dir()
        self.acc.wait_for_everyone()  # every rank has checked the run directory before the main one writes to it

        if resume_from is not None:
            model = DynaWM.from_pretrained(resume_from)
            if model.config.to_dict() != cfg.model_config().to_dict():
                raise ValueError(f"{resume_from}: the checkpoint's model config differs from size {cfg.size!r} / "
                                 f"variant {cfg.variant!r}")
        elif cfg.init_from is not None:
            torch.manual_seed(cfg.seed)
            init = cfg.init_dir()
            model = DynaWM.from_pretrained(init)
            if model.config.to_dict() != cfg.model_config().to_dict():
                raise ValueError(f"--init-from {init}: the checkpoint's model config differs from size {cfg.size!r} / "
                                 f"variant {cfg.variant!r} / frame stride {cfg.frame_stride} / motion {cfg.motion} / norm eps "
                                 f"{cfg.norm_eps}")
            self.stats_counts = {"init_from": str(init)}  # its normalisers are kept, fitted on its own data
        else:
            torch.manual_seed(cfg.seed)
            model = DynaWM(cfg.model_config())
            base, actions, states = WindowDataset.from_sources(self.sources, "train", vision=False).statistics_arrays(
                cfg.stats_rows)
            model.fit_normalizers(torch.from_numpy(base), torch.from_numpy(actions), torch.from_numpy(states))
            self.stats_counts = {"rows": len(base), "base_chunk_steps": int(base.shape[0] * base.shape[1]),
                                 "demonstrated_steps": len(actions), "states": len(states)}
        self.model = model.to(self.acc.device)
        #: the weights checkpoints and validations use: the trained ones' moving average, or None (the trained ones).
        #: A resumed run's checkpoint holds the average; its training state holds the trained weights.
        self.ema = copy.deepcopy(self.model).requires_grad_(False).eval() if cfg.ema else None
        self.vision = model.variant.vision
        #: store dataset id -> the target-state labels (F, 4) by global frame, with ``aux_target``; else None
        self.targets = self._target_labels() if cfg.aux_target else None
        self.head = self._target_head() if self.targets is not None else None
        flow = FlowObjective(self.model, self.head, cfg.aux_target).to(self.acc.device)
        self._flow = flow
        optimizer = make_optimizer(flow, cfg)
        self.scheduler = make_scheduler(optimizer, cfg)
        if resume_from is not None:
            state = torch.load(resume_from / STATE_FILE, map_location="cpu", weights_only=True)
            if self.ema is not None:
                self.model.load_state_dict(state["model"])
            if self.head is not None:
                self.head.load_state_dict(state["target_head"])
            optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.step = int(state["step"])
            self.stats_counts = state.get("stats_counts", {})
        self.objective, self.optimizer = self.acc.prepare(flow, optimizer)
        self._val_data: WindowDataset | None = None
        if self.acc.is_main_process:
            self._start_files(resumed=resume_from is not None)
        self.acc.wait_for_everyone()

    def _target_labels(self) -> dict[int, np.ndarray]:
        """The target-state store's labels of the training datasets' first goal, (F, 4) each (refused unless the
        store matches them)."""
        from dynagrasp_data.stores.targets import TargetStore

        path = self.cfg.targets_path()
        try:
            store = TargetStore.open(path)
        except FileNotFoundError:
            raise FileNotFoundError(
                f"--aux-target needs the target-state store {path}; make it with `dynagrasp cache-targets --root "
                f"{self.cfg.root} --task {','.join(r.name for r in self.sources.refs)} --out {path}`") from None
        store.check(self.sources.refs)
        return {d: store.read(ref.name)[:, 0] for d, ref in zip(self.sources.store_ids, self.sources.refs, strict=True)}

    def _target_head(self) -> TargetHead:
        """A fresh target head (seeded after the model), its label statistics over the training rows."""
        rows = []
        for d, ref in zip(self.sources.store_ids, self.sources.refs, strict=True):
            mine = self.sources.train[self.sources.train[:, 1] == d]  # (n_d, 4) row, d, episode, frame
            starts = np.concatenate([[0], np.cumsum(ref.episode_lengths)])
            rows.append(self.targets[d][starts[mine[:, 2]] + mine[:, 3]])
        labels = torch.from_numpy(np.concatenate(rows).astype(np.float64))  # (n, 4)
        v = self.model.config.video
        torch.manual_seed(self.cfg.seed + 1)
        return TargetHead(v.num_views, v.padded_frames // v.tubelet_size, self.model.config.dit.width,
                          labels.mean(0).float(), labels.std(0).float()).to(self.acc.device)

    @property
    def is_main(self) -> bool:
        return self.acc.is_main_process

    @property
    def served(self) -> DynaWM:
        """The model a checkpoint holds: the moving average if there is one, else the trained weights."""
        return self.ema if self.ema is not None else self.model

    # ------------------------------------------------------------------ run directory
    def _check_run_dir(self) -> Path | None:
        """The checkpoint to resume from (None: a fresh run); refuses what must not be overwritten or continued."""
        run = self.run_dir / RUN_FILE
        last = self.run_dir / CHECKPOINTS / "last"
        has_checkpoint = (last / STATE_FILE).is_file()
        if not self.cfg.resume:
            if run.exists():
                what = "pass --resume to continue it" if has_checkpoint else \
                    "it ended before its first checkpoint: pass --resume to start it again from step 0"
                raise FileExistsError(f"{self.run_dir} holds a run already; {what}, or --out to train elsewhere")
            return None
        if not run.is_file():
            raise FileNotFoundError(f"--resume: no run in {self.run_dir} (no {RUN_FILE}); drop --resume to start one "
                                    "there")
        saved = json.loads(run.read_text())
        had = {**RECIPE_ADDED, **saved["recipe"]}
        diffs = setting_diff(had, self.recipe, self.recipe, have_name="run has")
        if saved.get("world_size") != self.world:
            diffs.append(f"processes: run has {saved.get('world_size')}, now {self.world} (the data order depends on it)")

        def same(d: dict) -> list:  # the datasets by content, wherever they now live
            return [{k: v for k, v in x.items() if k != "root"} for x in d["datasets"]] + [d["split"]]

        if same(saved["data"]) != same(json.loads(json.dumps(self.data_record))):
            diffs.append("data: the datasets (fingerprints, episodes) or the split changed since the run started")
        if saved["data"]["store_provenance"].get("policy") != self.data_record["store_provenance"].get("policy"):
            diffs.append("the chunk store's base policy changed since the run started")
        if diffs:
            raise ValueError(f"--resume: {self.run_dir} was started with another recipe or data:\n  " + "\n  ".join(diffs))
        # a run killed before its first checkpoint has nothing to continue: it starts again from step 0 (same recipe,
        # same seed: the run an uninterrupted one would have been)
        return last.resolve() if has_checkpoint else None

    def _start_files(self, resumed: bool) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        metrics = self.run_dir / METRICS_FILE
        if resumed:  # drop records written after the checkpoint we continue from (they will be written again)
            keep = [ln for ln in metrics.read_text().splitlines() if (r := _record(ln)) and r["step"] <= self.step] \
                if metrics.exists() else []  # (a line torn by a kill or a full disk is dropped)
            metrics.write_text("".join(ln + "\n" for ln in keep))
            return
        record = {
            "format": RUN_FORMAT,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "recipe": self.recipe,
            "world_size": self.world,
            "torch_threads": torch.get_num_threads(),
            "global_batch": self.cfg.batch_size * self.world,
            "mixed_precision": self.precision,
            "machine": machine(),  # not compared on --resume: recorded to tell why a rebuild elsewhere differs
            "model": self.model.config.to_dict(),
            "normalization": NORMALIZATION,
            "data": self.data_record,
            "frames": str(self.frames) if self.frames is not None else "decoded from the videos",
        }
        write_json(self.run_dir / RUN_FILE, record, **_JSON)
        metrics.write_text("")

    def _log(self, record: dict[str, Any], on_event: OnEvent | None) -> None:
        with open(self.run_dir / METRICS_FILE, "a") as f:
            f.write(json.dumps(record) + "\n")
        if on_event:
            on_event(record)

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Path:
        """Write the checkpoint of the current step (main process) and point ``last`` at it."""
        ckpts = self.run_dir / CHECKPOINTS
        final = ckpts / f"step-{self.step:07d}"
        tmp = ckpts / f".{final.name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        self.served.save_pretrained(tmp)
        norm = {"convention": NORMALIZATION, "fitted_on": self.stats_counts}
        for name, n, names in (("action", self.model.action_norm, ACTION_NAMES), ("state", self.model.state_norm, STATE_NAMES)):
            norm[name] = {"names": list(names), "mean": n.mean.tolist(), "std": n.std.tolist()}
        write_json(tmp / NORM_FILE, norm, **_JSON)
        write_json(tmp / PROVENANCE_FILE, {**self.data_record, "recipe": self.recipe, "step": self.step,
                                           "loop": self.loop_record()}, **_JSON)
        state = {"step": self.step, "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "world_size": self.world, "stats_counts": self.stats_counts}
        if self.ema is not None:
            state["model"] = self.model.state_dict()  # the trained weights (the checkpoint holds their average)
        if self.head is not None:
            state["target_head"] = self.head.state_dict()
        torch.save(state, tmp / STATE_FILE)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        self._point("last", final)
        best = (ckpts / "best").resolve() if (ckpts / "best").is_symlink() else None
        for old in sorted(p for p in ckpts.glob("step-*") if p.is_dir())[:-self.cfg.keep_checkpoints]:
            if old.resolve() != best:
                shutil.rmtree(old)
        return final

    def _point(self, name: str, target: Path) -> None:
        ckpts = self.run_dir / CHECKPOINTS
        link = ckpts / f".{name}.tmp"
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target.name)
        os.replace(link, ckpts / name)

    def loop_record(self) -> dict[str, Any]:
        """The closed loop this DynaWM is for, which ``eval`` checks: latency K (its targets), the frame stride of
        its history, and the executed actions M of the closed-loop validation that chooses among its checkpoints
        (None without one: M is then no property of the checkpoint, whose targets are whole chunks)."""
        return {"latency_steps": self.cfg.latency_steps, "frame_stride": self.model.config.video.frame_stride,
                "n_action_steps": DEFAULT_N_ACTION_STEPS if self.cfg.closed_loop_every else None}

    # ------------------------------------------------------------------ closed-loop validation
    def closed_loop(self, checkpoint: Path) -> dict[str, Any]:
        """Both arms (frozen base, base + this checkpoint) on ``closed_loop_episodes`` validation seeds per task,
        run by the validator handed in (:data:`ClosedLoop`); its results go to ``closed_loop/<checkpoint>/``."""
        cfg = self.cfg
        policy = self.data_record["store_provenance"].get("policy", {})
        records, seconds = self.validator(checkpoint, vla=cfg.vla, ckpt=cfg.ckpt, tasks=self.recipe["tasks"],
                                          episodes=cfg.closed_loop_episodes, policy_path=policy.get("path"),
                                          latency_steps=cfg.closed_loop_latency, workers=cfg.closed_loop_workers,
                                          out=self.run_dir / "closed_loop" / checkpoint.name)
        rate = {arm: [r["success"] for r in records if r["arm"] == arm] for arm in ("base", "dynawm")}
        per_task = {t: sum(r["success"] for r in records if r["arm"] == "dynawm" and r["task"] == t)
                    for t in self.recipe["tasks"]}
        return {"event": "closed_loop", "step": self.step, "split": "val", "latency_steps": cfg.closed_loop_latency,
                "episodes": len(rate["dynawm"]), "success_dynawm": float(np.mean(rate["dynawm"])),
                "success_base": float(np.mean(rate["base"])), "dynawm_successes_per_task": per_task,
                "seconds": seconds}

    def _best_so_far(self) -> float:
        metrics = self.run_dir / METRICS_FILE
        recs = [json.loads(ln) for ln in metrics.read_text().splitlines() if ln] if metrics.exists() else []
        return max((r["success_dynawm"] for r in recs if r["event"] == "closed_loop"), default=-1.0)

    # ------------------------------------------------------------------ validation
    def _val_rows(self) -> tuple[str, np.ndarray]:
        on, table = ("val", self.sources.val) if len(self.sources.val) else ("train", self.sources.train)
        pick = np.unique(np.linspace(0, len(table) - 1, min(len(table), self.cfg.val_samples)).round().astype(np.int64))
        return on, table[pick]

    @torch.no_grad()
    def validate(self) -> dict[str, Any]:
        """Flow loss and per-channel errors on the fixed validation rows, sharded over the ranks and summed.

        For the regenerated chunk (``*_dynawm``: 10 Euler steps; seeded noise for the noise-start variants) and the
        raw base chunk (``*_base``), against the demonstration, over the unpadded steps:
        ``pos_mm_*`` mean L2 of (dx, dy, dz) in mm per step; ``rot_mrad_*`` mean L2 of (drx, dry, drz) in mrad;
        ``grip_acc_*`` the gripper as a decision (command >= 0.5 means closed) agreeing with the demonstration's;
        ``grip_switch_acc_*`` the same over the steps of chunks in which the demonstration opens or closes (where
        the decision and its timing matter). ``err_*`` (7-D L2, gripper beside metres) is kept for comparison with
        older runs; it is dominated by the gripper and is not a model-selection metric. ``motion_mm`` (variants with
        vision): mean L2 in mm per step between the regenerated chunk and the one regenerated from a *static*
        history (every frame the newest, :func:`static_history`): how much the chunk depends on the motion the
        history shows; near 0, the model ignores the target's motion."""
        on, rows = self._val_rows()
        if self._val_data is None:
            self._val_data = WindowDataset(self.sources.store_path, dict(zip(self.sources.store_ids, self.sources.refs,
                                                                             strict=True)), rows, vision=self.vision,
                                           frames=self.frames, stride=self.model.config.video.frame_stride,
                                           latency=self.cfg.latency_steps, targets=self.targets)
        mine = np.arange(len(rows))[self.rank::self.world]
        model, dev = self.served, self.acc.device
        model.eval()
        names = ["loss", "steps", "err_dynawm", "err_base", "pos_dynawm", "pos_base", "rot_dynawm", "rot_base",
                 "grip_dynawm", "grip_base", "switch_steps", "switch_dynawm", "switch_base", "motion"]
        sums = torch.zeros(len(names), dtype=torch.float64, device=dev)
        aux = torch.zeros(3, 4, dtype=torch.float64, device=dev)  # per field: squared error, sum y, sum y^2
        for k, lo in enumerate(range(0, len(mine), self.cfg.batch_size)):
            batch = self._val_data.batch(mine[lo:lo + self.cfg.batch_size].tolist())
            batch = {key: v.to(dev) for key, v in batch.items()}
            g = torch.Generator(device=dev).manual_seed(noise_seed(self.cfg.seed, k, self.rank, stream=1))
            with self.acc.autocast():
                loss, tokens = model.loss(batch[BASE_CHUNK], batch.get(VIDEO), batch[OBS_STATE], batch[ACTION],
                                          action_is_pad=batch[ACTION_IS_PAD], generator=g, return_tokens=True)
                if self.head is not None:
                    if self.ema is not None:  # the head was fitted to the trained weights' tokens, not the average's
                        tokens = self.model.video_encoder(batch[VIDEO])
                    y = self.head.standardise(batch[TARGET_STATE]).double()  # (b, 4)
                    aux += torch.stack([(self.head(tokens).double() - y).pow(2).sum(0), y.sum(0), y.pow(2).sum(0)])
                noise_state = g.get_state()
                pred = model.generate(batch[BASE_CHUNK], batch.get(VIDEO), batch[OBS_STATE], generator=g)
                static = None
                if VIDEO in batch:  # the same noise: only the history's motion differs
                    g.set_state(noise_state)
                    static = model.generate(batch[BASE_CHUNK], static_history(batch[VIDEO]), batch[OBS_STATE], generator=g)
            valid = ~batch[ACTION_IS_PAD]  # (b, H)
            act = batch[ACTION].double()  # (b, H, 7)
            demo_closed = act[..., 6] >= 0.5  # (b, H)
            switch = (demo_closed != demo_closed[:, :1]).any(dim=1, keepdim=True) & valid  # (b, H)
            row = [loss.double() * valid.sum(), valid.sum().double()]
            for part in ("err", "pos", "rot", "grip", "switch"):
                for chunk in (pred.double(), batch[BASE_CHUNK].double()):
                    d = chunk - act  # (b, H, 7)
                    if part == "err":
                        row.append(d.norm(dim=-1)[valid].sum())
                    elif part == "pos":
                        row.append(1e3 * d[..., :3].norm(dim=-1)[valid].sum())
                    elif part == "rot":
                        row.append(1e3 * d[..., 3:6].norm(dim=-1)[valid].sum())
                    else:
                        agree = ((chunk[..., 6] >= 0.5) == demo_closed).double()  # (b, H)
                        row.append(agree[valid if part == "grip" else switch].sum())
                if part == "grip":
                    row.append(switch.sum().double())
            moved = torch.zeros((), dtype=torch.float64, device=dev) if static is None else \
                1e3 * (pred.double() - static.double())[..., :3].norm(dim=-1)[valid].sum()
            row.append(moved)
            sums += torch.stack(row)
        self.model.train()
        sums = self.acc.reduce(sums, "sum") if self.world > 1 else sums
        aux = self.acc.reduce(aux, "sum") if self.world > 1 else aux
        s = dict(zip(names, sums.tolist(), strict=True))
        steps, sw = max(s["steps"], 1.0), max(s["switch_steps"], 1.0)
        out = {"event": "val", "step": self.step, "on": on, "samples": len(rows), "val_loss": s["loss"] / steps}
        for arm in ("dynawm", "base"):
            out |= {f"err_{arm}": s[f"err_{arm}"] / steps, f"pos_mm_{arm}": s[f"pos_{arm}"] / steps,
                    f"rot_mrad_{arm}": s[f"rot_{arm}"] / steps, f"grip_acc_{arm}": s[f"grip_{arm}"] / steps,
                    f"grip_switch_acc_{arm}": s[f"switch_{arm}"] / sw if s["switch_steps"] else None}
        out["switch_steps"] = int(s["switch_steps"])
        out["motion_mm"] = s["motion"] / steps if self.vision else None
        if self.head is not None:  # R^2 of the head on the held-out rows, per field (1: exact, 0: the mean's)
            from dynagrasp_data.stores.targets import FIELDS

            n = max(len(rows), 1)
            sst = (aux[2] - aux[1].pow(2) / n).tolist()  # per field; ~0 for a field that does not vary there
            out["aux_mse"] = aux[0].sum().item() / (4 * n)
            out["aux_r2"] = {f: (1 - e / t if t > 1e-9 * n else None) for f, e, t in zip(FIELDS, aux[0].tolist(), sst,
                                                                                          strict=True)}
        return out

    # ------------------------------------------------------------------ training
    def loader(self, start: int, end: int) -> BatchLoader:
        """This rank's training batches of steps ``start .. end - 1``."""
        cfg = self.cfg
        data = WindowDataset.from_sources(self.sources, "train", vision=self.vision, frames=self.frames,
                                          stride=self.model.config.video.frame_stride, latency=cfg.latency_steps,
                                          targets=self.targets)
        sampler = StepBatchSampler(len(data), cfg.batch_size, cfg.seed, end, start, self.rank, self.world)
        extra: dict[str, Any] = {}
        if cfg.num_workers:
            extra = {"multiprocessing_context": "spawn", "prefetch_factor": cfg.prefetch_factor,
                     "worker_init_fn": _worker_init}
        return BatchLoader(torch.utils.data.DataLoader(_Batches(data), batch_sampler=sampler,
                                                       num_workers=cfg.num_workers, collate_fn=_collate,
                                                       pin_memory=self.acc.device.type == "cuda", **extra))

    def update(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, float]:
        """One optimizer step on ``batch`` (already on the device): (loss, grad norm before clipping, lr used)."""
        g = torch.Generator(device=self.acc.device).manual_seed(noise_seed(self.cfg.seed, self.step, self.rank))
        with self.acc.autocast():
            loss = self.objective(batch, g)
        self.acc.backward(loss)
        grad_norm = self.acc.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        if self.head is not None:  # clipped apart: the fresh head's large gradient must not shrink DynaWM's update
            self.acc.clip_grad_norm_(self.head.parameters(), self.cfg.grad_clip)
        lr = self.scheduler.get_last_lr()[0]
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            d = min(self.cfg.ema, (1 + self.step) / (10 + self.step))
            with torch.no_grad():
                torch._foreach_lerp_(list(self.ema.parameters()), list(self.model.parameters()), 1 - d)
        self.step += 1
        return loss.detach(), grad_norm.detach(), lr

    def run(self, on_event: OnEvent | None = None) -> TrainResult:
        """Train from the current step to ``steps`` (or ``stop_after``). ``on_event`` (main process only) gets the
        job's progress (:mod:`dynagrasp_data.progress`; units are optimizer steps, ``total`` = ``steps``; ``start``
        also carries ``end``, ``train_samples``, ``val_samples``) and every metrics record as it is written
        (``train``, ``val``, ``closed_loop``), plus ``{"event": "checkpoint", "step", "path"}``."""
        cfg = self.cfg
        end = min(cfg.steps, cfg.stop_after) if cfg.stop_after else cfg.steps
        on_event = on_event if self.is_main else None
        last_ckpt = (self.run_dir / CHECKPOINTS / "last").resolve() if self.step else None
        if self.step >= end:
            return TrainResult(self.run_dir, last_ckpt, self.step, "up-to-date", model=self.served)
        report = Reporter("train", on_event, cfg.steps, self.step, end=end, train_samples=len(self.sources.train),
                          val_samples=len(self.sources.val))
        with report:
            return self._run(end, last_ckpt, report, on_event)

    def _run(self, end: int, last_ckpt: Path | None, report: Reporter, on_event: OnEvent | None) -> TrainResult:
        cfg, acc = self.cfg, self.acc
        self.model.train()
        train_rec = val_rec = None
        loss_sum, n, t_log = torch.zeros((), device=acc.device), 0, time.perf_counter()
        aux_sum = torch.zeros((), device=acc.device)
        for batch in self.loader(self.step, end):
            batch = {k: v.to(acc.device, non_blocking=True) for k, v in batch.items()}
            loss, grad_norm, lr = self.update(batch)
            if self.head is not None:  # log the flow loss as "loss" (comparable with val_loss and other runs)
                loss, aux_sum = self._flow.last_flow, aux_sum + self._flow.last_aux
            loss_sum += loss
            n += 1
            report.advance(self.step)
            if self.step % cfg.log_every == 0 or self.step == end:
                mean = (acc.reduce(loss_sum, "mean") if self.world > 1 else loss_sum).item() / n
                if not math.isfinite(mean):
                    raise FloatingPointError(f"training loss is {mean} at step {self.step}; last checkpoint "
                                             f"{last_ckpt}")
                dt = time.perf_counter() - t_log
                train_rec = {"event": "train", "step": self.step, "loss": mean, "lr": lr, "grad_norm": grad_norm.item(),
                             "samples_per_s": n * cfg.batch_size * self.world / dt,
                             "epoch": self.step * cfg.batch_size * self.world / len(self.sources.train)}
                if self.head is not None:  # the target head's MSE (standardised units); the step's loss adds W x it
                    train_rec["aux_loss"] = (acc.reduce(aux_sum, "mean") if self.world > 1 else aux_sum).item() / n
                if self.is_main:
                    self._log(train_rec, on_event)
                loss_sum, n, t_log = torch.zeros((), device=acc.device), 0, time.perf_counter()
                aux_sum = torch.zeros((), device=acc.device)
            if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                val_rec = self.validate()
                if self.is_main:
                    self._log(val_rec, on_event)
                t_log = time.perf_counter()
            loop_due = cfg.closed_loop_every and (self.step % cfg.closed_loop_every == 0 or self.step == cfg.steps)
            if self.step % cfg.save_every == 0 or self.step == end or loop_due:
                if self.is_main:
                    last_ckpt = self.save()
                    report.emit("checkpoint", step=self.step, path=str(last_ckpt))
                    if loop_due:
                        best = self._best_so_far()
                        rec = self.closed_loop(last_ckpt)
                        self._log(rec, on_event)
                        if rec["success_dynawm"] > best:
                            self._point("best", last_ckpt)
                acc.wait_for_everyone()
                t_log = time.perf_counter()
        acc.wait_for_everyone()
        status = "trained" if self.step >= cfg.steps else "stopped"
        return TrainResult(self.run_dir, last_ckpt, self.step, status, train_rec, val_rec, self.served)


def run_train(cfg: TrainConfig, on_event: OnEvent | None = None, closed_loop: ClosedLoop | None = None) -> TrainResult:
    """Set up and run ``cfg`` (see :class:`TrainJob`)."""
    return TrainJob(cfg, closed_loop).run(on_event)


def _record(line: str) -> dict | None:
    try:
        return json.loads(line) if line else None
    except json.JSONDecodeError:
        return None


__all__ = ["TrainConfig", "TrainJob", "TrainResult", "lr_factor", "make_optimizer", "make_scheduler", "run_train"]
