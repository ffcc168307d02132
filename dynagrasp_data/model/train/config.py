"""``dynagrasp train``'s setting: the recipe's fields, their defaults per device (the measured recipe), their checks."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch

from dynagrasp_data.model.config import DEFAULT_VARIANT, MOTIONS, SIZES, VARIANTS, DynaWMConfig, make_config
from dynagrasp_data.paths import CACHE_DIR, DATA_ROOT, RUNS_DIR, chunk_store_name, run_name
from dynagrasp_data.policies import cacheable_spec, check_ckpt_kind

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


