"""``finetune-base``: make a base-policy checkpoint with lerobot's own training pipeline (``lerobot-train``).

Budget as in the paper: ``coarse`` ~0.5 epoch; ``fine`` 4-5 epochs for SmolVLA, X-VLA, ACT and Diffusion and 2-3
for pi0 / pi0.5 (the registry holds the mid-points). Epochs become optimiser steps as
``ceil(epochs * frames / batch_size)`` over the selected datasets. Several task datasets are first merged into
one with lerobot's ``aggregate_datasets`` (``lerobot-train`` reads one dataset), under
``<root>/_merged/<fingerprint>/``, reused while the sources are unchanged.

The checkpoint lands in ``checkpoints/<vla>/<ckpt>/pretrained_model`` (lerobot's layout), next to
``training_record.json`` (command, steps, epochs, frames, datasets and their fingerprints, wall time summed over
the invocations of a resumed run, kept in ``training_spans.json``, the log's last loss) and the full lerobot run
directory ``run/`` (its ``checkpoints/`` allow ``lerobot-train --resume``). lerobot keeps every checkpoint whole
(weights and optimiser state; 444 MB each for the 64 px Diffusion setting); ``--keep-checkpoints N`` thins all but
the newest N to their weights while the run goes on (still evaluable with ``--policy-path``, no longer resumable).
``--policy-path`` registers an existing checkpoint instead of training one: a local directory is copied, a hub id
is recorded and loaded by lerobot when used. ``--init-from`` trains, but starts the weights from a checkpoint (a
local one, e.g. a from-scratch policy pretrained on other DynaGrasp families, or a hub id) instead of the policy's
own start (its base checkpoint for a VLA, random weights for ACT and Diffusion): lerobot-train's ``--policy.path``,
which normalises with the new datasets' statistics. The checkpoint fixes the architecture: a local one's is read and
checked against the flags (its observation history and resolution are taken from it).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from dynagrasp_data.cache import train_runs
from dynagrasp_data.cache.train_runs import (
    RESUME_FLAGS,
    SETTING_FILE,
    SPANS_FILE,
    last_checkpoint,
    offline_env,
    resume_checkpoint,
    thinning,
    training_spans,
)
from dynagrasp_data.datasets import DatasetRef, dataset_refs, repo_id
from dynagrasp_data.features import ACTION
from dynagrasp_data.files import write_json
from dynagrasp_data.paths import CHECKPOINT_ROOT, DATA_ROOT
from dynagrasp_data.policies import POLICIES, check_ckpt_kind, check_policy_path, checkpoint_dir, checkpoint_hash

SAMPLERS = ("DDPM", "DDIM")  # lerobot 0.6.1's Diffusion noise_scheduler_type values
#: policy config fields of the registry's training flags that shape the weights (or what they mean): an
#: ``--init-from`` checkpoint must have been trained with the same
_ARCHITECTURE = ("horizon", "chunk_size", "action_mode")


@dataclass
class FinetuneConfig:
    """One ``dynagrasp finetune-base`` run. The CLI has one flag per field with the same default (``--task`` sets
    ``tasks``, ``--imagenet-backbone`` ``imagenet_backbone``), except the fields in ``INTERNAL``, which only the
    library sets (``extra_args``: lerobot-train flags appended as they are, for tests and scripts)."""

    INTERNAL: ClassVar[tuple[str, ...]] = ("extra_args",)
    vla: str
    ckpt: str
    root: Path = DATA_ROOT
    tasks: list[str] = field(default_factory=list)
    out: Path = CHECKPOINT_ROOT
    batch_size: int = 8
    steps: int | None = None  # overrides the epoch budget
    epochs: float | None = None  # overrides the registry's budget
    device: str = "cpu"
    num_workers: int = 0
    #: torch threads of lerobot-train (its OMP/MKL thread count; None: torch's, one per core). 1 where other jobs
    #: share the cores (an oversubscribed thread pool spin-waits; ``bench/bench_threads.py``).
    torch_threads: int | None = None
    policy_path: str | None = None  # register this checkpoint instead of training
    #: train, starting the weights from this checkpoint (local pretrained model or hub id; lerobot's --policy.path)
    init_from: str | None = None
    imagenet_backbone: bool = False  # ACT/Diffusion: start the ResNet from ImageNet weights (needs a download)
    extra_args: list[str] = field(default_factory=list)
    overwrite: bool = False
    save_every: int | None = None  # lerobot checkpoint interval in steps (None: only the last); a killed run resumes
    #: the newest N lerobot checkpoints stay whole (resumable); older ones keep only their weights (None: all whole)
    keep_checkpoints: int | None = None
    resize: int | None = None  # input resolution (px, square) the policy resizes its 256 px views to (COST_KNOBS)
    down_dims: tuple[int, ...] | None = None  # Diffusion's U-Net widths (COST_KNOBS)
    sampler: str | None = None  # Diffusion's noise scheduler at inference, DDPM or DDIM (COST_KNOBS; None: lerobot's)
    inference_steps: int | None = None  # its denoising steps per chunk (None: lerobot's, all training timesteps)
    #: an observation history (COST_KNOBS): ``obs_steps`` frames ``obs_stride`` control steps apart, trained as the
    #: policy's ``history_type`` (Diffusion: ``dynagrasp_diffusion``); None for both: one frame
    obs_steps: int | None = None
    obs_stride: int | None = None
    #: condition the policy on the episode's instruction (its words, ``instruction_vocab`` of the policy's
    #: ``history_type``; Diffusion: ``dynagrasp_diffusion``): a multi-task policy that reads only images and state
    #: cannot tell which basket an instruction asks for (docs/results.md)
    instruction: bool = False
    lr: float | None = None  # lerobot's peak learning rate (``--policy.optimizer_lr``; None: the policy's default)
    #: closed-loop success during training, by lerobot-train itself on DynaGrasp-32 (``--env.type=dynagrasp`` of the
    #: ``lerobot_env_dynagrasp`` plugin, the training tasks): every N steps, ``eval_episodes`` per task (seeds
    #: lerobot's ``--seed`` + k), logged by lerobot-train ("Suite <family> aggregated"). 0: none.
    eval_every: int = 0
    eval_episodes: int = 2
    eval_max_steps: int | None = None  # episode length of those evaluations (None: each task's own)
    #: ``perceived``: the perception net's epochs (None: 8 at the fine budget, the same fraction of it at others)
    perception_epochs: int | None = None

    def __post_init__(self) -> None:
        spec = POLICIES.get(self.vla)
        check_ckpt_kind(self.ckpt)
        if not spec.weights:
            raise ValueError(f"{self.vla!r} has no weights to fine-tune (policies that do: "
                             f"{', '.join(n for n in POLICIES.names() if POLICIES.get(n).weights)})")
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if self.steps is not None and self.steps <= 0:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError(f"epochs must be positive, got {self.epochs}")
        if self.save_every is not None and self.save_every <= 0:
            raise ValueError(f"save_every must be positive, got {self.save_every}")
        if self.keep_checkpoints is not None and self.keep_checkpoints < 1:
            raise ValueError(f"--keep-checkpoints must be >= 1 (the newest checkpoint is what a killed run resumes "
                             f"from), got {self.keep_checkpoints}")
        if self.lr is not None and not 0 < self.lr < 1:
            raise ValueError(f"--lr must be in (0, 1), got {self.lr}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads}")
        if self.eval_every < 0 or self.eval_episodes < 1 or (self.eval_max_steps is not None and self.eval_max_steps < 1):
            raise ValueError(f"--eval-every must be >= 0, --eval-episodes and --eval-max-steps >= 1; got "
                             f"{self.eval_every}, {self.eval_episodes}, {self.eval_max_steps}")
        if spec.trainer is not None and self.device != "cpu":
            raise ValueError(f"--device {self.device}: finetune-base trains {self.vla!r} on the CPU only (its loops "
                             "take minutes there); evaluate it on any device")
        from dynagrasp_data.devices import check_device

        check_device(self.device)
        if self.policy_path is not None:
            src = check_policy_path(self.policy_path)  # a local pretrained model or a well-formed hub id
            if self.vla == "perceived":
                from dynagrasp_data.policies.perceived import check_perceived_dir

                check_perceived_dir(src, self.policy_path, "--policy-path")
        for name in ("resize", "down_dims", "sampler", "inference_steps", "obs_steps", "obs_stride", "perception_epochs"):
            if getattr(self, name) is not None and name not in spec.cost_knobs:
                have = [n for n in POLICIES.names() if name in POLICIES.get(n).cost_knobs]
                raise ValueError(f"--{name.replace('_', '-')} is not an option of {self.vla!r} in lerobot 0.6.1; "
                                 f"policies that take it: {', '.join(have)}")
        if self.perception_epochs is not None and self.perception_epochs < 1:
            raise ValueError(f"--perception-epochs must be >= 1, got {self.perception_epochs}")
        if spec.trainer is not None:
            for name in ("imagenet_backbone", "instruction", "lr", "eval_every", "extra_args", "num_workers",
                         "keep_checkpoints"):
                if getattr(self, name):
                    raise ValueError(f"--{name.replace('_', '-')} is not an option of {self.vla!r}: finetune-base "
                                     "trains it with dynagrasp's own loop, in a fixed setting (cache/perceived.py)")
        if self.instruction and not spec.history_type:
            have = [n for n in POLICIES.names() if POLICIES.get(n).history_type]
            raise ValueError(f"--instruction is not an option of {self.vla!r} (policies that read no language and "
                             f"that finetune-base conditions on it: {', '.join(have)})")
        self.init_vocab: list[str] | None = None  # an --init-from checkpoint's instruction vocabulary, if it has one
        if self.init_from is not None and spec.trainer is not None:
            if self.policy_path is not None:
                raise ValueError("--init-from trains from a checkpoint and --policy-path registers one: pass only one")
            from dynagrasp_data.cache.perceived import take_init

            take_init(self)  # its words and input size; refuses a checkpoint of another setting
        elif self.init_from is not None:
            self._take_init_architecture(spec)
        if self.resize is not None and not 16 <= self.resize <= 256:
            raise ValueError(f"--resize must be in [16, 256] px (the views are 256 px), got {self.resize}")
        if self.down_dims is not None:
            self.down_dims = tuple(int(d) for d in self.down_dims)
            if not self.down_dims or any(d <= 0 or d % 8 for d in self.down_dims):
                raise ValueError(f"--down-dims must be positive multiples of 8 (GroupNorm groups), got {self.down_dims}")
        if self.sampler is not None:
            if self.sampler.upper() not in SAMPLERS:
                raise ValueError(f"--sampler must be one of {', '.join(x.lower() for x in SAMPLERS)}, got {self.sampler!r}")
            self.sampler = self.sampler.upper()
        if self.inference_steps is not None and not 1 <= self.inference_steps <= 1000:
            raise ValueError(f"--inference-steps must be in [1, 1000] (at most the training timesteps), "
                             f"got {self.inference_steps}")
        if self.obs_steps is not None and not 1 <= self.obs_steps <= max_obs_steps(spec):
            raise ValueError(f"--obs-steps must be in [1, {max_obs_steps(spec)}] (the frames of the history the policy "
                             f"sees; its chunk must still fit the horizon), got {self.obs_steps}")
        if self.obs_stride is not None and not 1 <= self.obs_stride <= 60:
            raise ValueError(f"--obs-stride must be in [1, 60] control steps (30 Hz), got {self.obs_stride}")
        if self.obs_stride is not None and (self.obs_steps or 1) < 2:
            raise ValueError("--obs-stride spaces the frames of a history: pass --obs-steps 2 or more with it")
        self.root, self.out = Path(self.root), Path(self.out)

    def _take_init_architecture(self, spec) -> None:
        """``--init-from``: refuse what cannot start the run (registering, ImageNet weights, another policy type, an
        architecture other than the flags'); the history and resolution knobs left unset are taken from the
        checkpoint's config (a hub id's is read through the Hub or its local cache), so that the command trains the
        architecture the weights belong to."""
        if self.policy_path is not None:
            raise ValueError("--init-from trains from a checkpoint and --policy-path registers one: pass only one")
        if self.imagenet_backbone:
            raise ValueError("--init-from starts every weight from its checkpoint: drop --imagenet-backbone")
        saved = _init_config(self.init_from)
        types = [t for t in (spec.lerobot_type, spec.history_type) if t]
        if saved.get("type") not in types:
            raise ValueError(f"--init-from {self.init_from} is a {saved.get('type')!r} checkpoint; {self.vla} trains "
                             f"from {' or '.join(map(repr, types))} ones")
        n_obs = int(saved.get("n_obs_steps") or 1)
        if n_obs > 1 and saved["type"] != spec.history_type:
            raise ValueError(f"--init-from {self.init_from} is a {saved['type']!r} checkpoint with n_obs_steps={n_obs}; "
                             f"finetune-base trains an observation history as {spec.history_type!r} (--obs-steps)")
        if saved.get("instruction_vocab"):  # a conditioned checkpoint stays conditioned, on its own words
            self.instruction, self.init_vocab = True, list(saved["instruction_vocab"])
        elif self.instruction and saved["type"] != spec.history_type:
            raise ValueError(f"--instruction: the --init-from checkpoint is a {saved['type']!r} one; finetune-base "
                             f"conditions {spec.history_type!r} checkpoints (train one with --obs-steps, or drop the flag)")
        taken = {}  # knob -> the checkpoint's value (None where it has none: e.g. resize None = native 256 px)
        if "obs_steps" in spec.cost_knobs:
            if n_obs == 1 and self.obs_stride is not None and self.obs_steps is None:
                raise ValueError(f"--obs-stride {self.obs_stride}: the --init-from checkpoint sees one frame (no "
                                 "history to space): drop the flag")
            taken["obs_steps"] = n_obs
            taken["obs_stride"] = int(saved.get("obs_stride") or 1) if n_obs > 1 else None
        if "resize" in spec.cost_knobs:
            taken["resize"] = None if saved.get("resize_shape") is None else int(saved["resize_shape"][0])
        if "down_dims" in spec.cost_knobs and saved.get("down_dims"):
            taken["down_dims"] = tuple(int(d) for d in saved["down_dims"])
        for name, theirs in taken.items():
            mine = getattr(self, name)
            mine = tuple(int(d) for d in mine) if name == "down_dims" and mine is not None else mine
            if mine is not None and mine != theirs:
                shown = "none (256 px)" if name == "resize" and theirs is None else theirs
                raise ValueError(f"--{name.replace('_', '-')} {mine} differs from the --init-from checkpoint's "
                                 f"{shown} (it fixes the architecture): drop the flag")
            if mine is None and not (name == "obs_steps" and theirs == 1):
                setattr(self, name, theirs)
        if spec.base_checkpoint:  # a VLA: the registry's flags already adapt its published base (chunk size)
            return
        for flag in spec.train_flags:  # the flags finetune-base trains such a policy with (horizon, chunk size)
            key, _, value = flag[len("--policy."):].partition("=")
            if key in _ARCHITECTURE and key in saved and str(saved[key]).lower() != value.lower():
                raise ValueError(f"--init-from {self.init_from} was trained with {key}={saved[key]}; finetune-base "
                                 f"trains {self.vla} with {key}={value}: start from a checkpoint finetune-base made")

    def init_record(self) -> dict | None:
        """What the run started from (``--init-from``): the value as given and, for a local checkpoint, its hash."""
        if self.init_from is None:
            return None
        src = check_policy_path(self.init_from, flag="--init-from")
        return {"init_from": str(self.init_from), "hash": checkpoint_hash(src) if isinstance(src, Path) else None}

    @property
    def history(self) -> bool:
        """True when the policy is trained with an observation history (``--obs-steps`` 2 or more)."""
        return (self.obs_steps or 1) > 1

    @property
    def budget_epochs(self) -> float:
        spec = POLICIES.get(self.vla)
        if self.epochs is not None:
            return self.epochs
        return spec.coarse_epochs if self.ckpt == "coarse" else spec.fine_epochs


def _init_config(init_from: str) -> dict:
    """The policy config (``config.json``) of an ``--init-from`` checkpoint: a local one's, or a hub id's through
    the Hub or its local cache (``HF_HUB_OFFLINE=1`` reads the cache only)."""
    src = check_policy_path(init_from, flag="--init-from")
    if isinstance(src, Path):
        return json.loads((src / "config.json").read_text())
    from huggingface_hub import hf_hub_download

    try:
        return json.loads(Path(hf_hub_download(src, "config.json")).read_text())
    except Exception as e:  # offline, unknown repo, no config.json: say which and why, in one line
        raise ValueError(f"--init-from {init_from}: cannot read its config.json from the Hub "
                         f"({type(e).__name__}); download the checkpoint and pass its directory") from None


def max_obs_steps(spec) -> int:
    """The longest observation history ``spec``'s training flags leave room for: Diffusion predicts ``horizon``
    actions from the first observation step on and executes ``n_action_steps`` from the current one, so
    n_obs_steps + n_action_steps - 1 <= horizon (7 for finetune-base's 16 and 10)."""
    given = dict(f[2:].split("=", 1) for f in spec.train_flags if "=" in f)
    return int(given.get("policy.horizon", 1)) - int(given.get("policy.n_action_steps", 1)) + 1


def _content(ref) -> dict:
    """A dataset reference without where it lies."""
    return {k: v for k, v in ref.to_json().items() if k != "root"}


def merged_dataset(root: Path, tasks: list[str]) -> tuple[str, Path]:
    """(repo_id, root) of one dataset holding ``tasks``: the task's own for one, an aggregate for several."""
    if len(tasks) == 1:
        return repo_id(tasks[0]), root / tasks[0]
    from lerobot.datasets.aggregate import aggregate_datasets

    refs = dataset_refs(root, tasks)
    # named by the sources' content, not their paths: a moved tree keeps its merged dataset's repo id (and so a
    # killed fine-tune on it can resume)
    key = hashlib.sha256(json.dumps([_content(r) for r in refs], sort_keys=True).encode()).hexdigest()[:16]
    target = root / "_merged" / key
    if not (target / "meta" / "info.json").is_file():
        if target.exists():
            shutil.rmtree(target)
        tmp = target.with_name(f".{key}.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        aggregate_datasets([repo_id(t) for t in tasks], repo_id(f"merged-{key}"),
                           roots=[root / t for t in tasks], aggr_root=tmp)
        tmp.rename(target)
        (target / "meta" / "dynagrasp_merged.json").write_text(json.dumps({"tasks": tasks}, indent=2))
    return repo_id(f"merged-{key}"), target


def instruction_vocab(refs: list[DatasetRef]) -> list[str]:
    """(V,) the sorted words of every instruction the datasets hold (their ``meta/tasks.parquet``)."""
    from lerobot.datasets.io_utils import load_tasks
    from lerobot_env_dynagrasp.configuration_dynagrasp_diffusion import instruction_words

    words = set()
    for r in refs:
        for text in load_tasks(Path(r.root)).index:  # indexed by the instruction, as lerobot reads it
            words.update(instruction_words(str(text)))
    return sorted(words)


def lerobot_train_command(cfg: FinetuneConfig, repo_id: str, ds_root: Path, steps: int, run_dir: Path,
                          vocab: list[str] | None = None) -> list[str]:
    """The lerobot-train command of ``cfg``; ``vocab``: the instruction's words (``cfg.instruction``)."""
    spec = POLICIES.get(cfg.vla)
    if cfg.instruction and not vocab:
        raise ValueError("--instruction: the datasets hold no instruction words to condition on")
    cmd = [sys.executable, "-m", "dynagrasp_data.cache.resumable_train"]  # lerobot-train, exact on --resume
    flags = list(spec.train_flags)
    if cfg.history:
        # the history's n_obs_steps and the frames its sampler drops at an episode's end in place of the one-frame
        # ones: drop_n_last_frames = horizon - n_action_steps - n_obs_steps + 1 (lerobot's rule)
        given = dict(f[2:].split("=", 1) for f in flags)
        n_obs = cfg.obs_steps or 1
        drop = int(given["policy.horizon"]) - int(given["policy.n_action_steps"]) - n_obs + 1
        flags = [f for f in flags if not f.startswith(("--policy.n_obs_steps=", "--policy.drop_n_last_frames="))]
        flags += [f"--policy.drop_n_last_frames={drop}"]
    start = cfg.init_from or spec.base_checkpoint  # weights to start from (their config is the policy's type)
    if start:
        cmd.append(f"--policy.path={check_policy_path(start, flag='--init-from') if cfg.init_from else start}")
    else:
        cmd.append(f"--policy.type={spec.history_type if cfg.history or cfg.instruction else spec.lerobot_type}")
    cmd += [
        f"--dataset.repo_id={repo_id}", f"--dataset.root={ds_root}", f"--steps={steps}",
        f"--batch_size={cfg.batch_size}", f"--output_dir={run_dir}", "--policy.push_to_hub=false",
        "--wandb.enable=false", f"--policy.device={cfg.device}", f"--save_freq={min(steps, cfg.save_every or steps)}",
        f"--log_freq={max(1, min(100, steps // 10))}", f"--num_workers={cfg.num_workers}",
        *flags,
    ]
    if spec.lerobot_type in ("act", "diffusion") and not cfg.imagenet_backbone:
        # no ImageNet download (an --init-from checkpoint's weights replace the backbone's anyway)
        cmd.append("--policy.pretrained_backbone_weights=null")
        if spec.lerobot_type == "diffusion" and not cfg.init_from:
            # BatchNorm -> GroupNorm: lerobot's advice for a ResNet from scratch (a checkpoint keeps its own norm)
            cmd.append("--policy.use_group_norm=true")
    knobs = spec.cost_knobs
    if cfg.history:
        cmd += [knobs["obs_steps"].format(v=cfg.obs_steps or 1), knobs["obs_stride"].format(v=cfg.obs_stride or 1)]
    if cfg.resize is not None:
        cmd.append(knobs["resize"].format(v=cfg.resize))
    if cfg.down_dims is not None:
        cmd.append(knobs["down_dims"].format(v=",".join(map(str, cfg.down_dims))))
    for name in ("sampler", "inference_steps"):
        if getattr(cfg, name) is not None:
            cmd.append(knobs[name].format(v=getattr(cfg, name)))
    if cfg.instruction:
        # JSON: lerobot parses overrides of a --policy.path config through draccus, which reads [a,b] only as numbers
        cmd.append(f"--policy.instruction_vocab={json.dumps(vocab, separators=(',', ':'))}")
    if cfg.lr is not None:  # every registered lerobot policy's config has optimizer_lr
        cmd.append(f"--policy.optimizer_lr={cfg.lr}")
    if cfg.eval_every:
        cmd += ["--env.type=dynagrasp", f"--env.task={','.join(cfg.tasks)}", f"--env_eval_freq={cfg.eval_every}",
                f"--eval.n_episodes={cfg.eval_episodes}", "--eval.batch_size=1", "--eval.use_async_envs=false"]
        if cfg.eval_max_steps is not None:
            cmd.append(f"--env.episode_length={cfg.eval_max_steps}")
    return cmd + list(cfg.extra_args)


def run_finetune(cfg: FinetuneConfig, log=print) -> Path:
    """Train (or register) the checkpoint; return its ``pretrained_model`` directory."""
    from dynagrasp_data.sim.tasks import select_tasks

    dest = checkpoint_dir(cfg.vla, cfg.ckpt, cfg.out)
    spec = POLICIES.get(cfg.vla)
    start = cfg.init_from or spec.base_checkpoint
    if not cfg.policy_path and start and spec.trainer is None:  # before anything is written: a refusal leaves nothing
        from dynagrasp_data.hub import require

        require(start, f"{cfg.vla}'s starting weights", f"--init-from <local directory> (a {cfg.vla} checkpoint), "
                "or --policy-path <local directory> to register a fine-tuned one")
    model_dir = dest / "pretrained_model"
    if model_dir.exists() and not (dest / "training_record.json").is_file() and (dest / "run").is_dir():
        shutil.rmtree(model_dir)  # a copy cut short before its record: made again from the run's checkpoint below
    if model_dir.exists() and not cfg.overwrite:
        raise FileExistsError(f"{model_dir} exists; pass --overwrite to replace it")
    if cfg.init_from and dest.exists() and cfg.overwrite and Path(cfg.init_from).resolve().is_relative_to(dest.resolve()):
        raise ValueError(f"--init-from {cfg.init_from} lies in {dest}, which --overwrite would delete: copy it elsewhere")
    if dest.exists() and cfg.overwrite:
        shutil.rmtree(dest)
    dest.mkdir(parents=True, exist_ok=True)
    t0 = train_runs.clock()
    if cfg.policy_path:
        src = check_policy_path(cfg.policy_path)
        if isinstance(src, Path):
            shutil.copytree(src, model_dir)
            record = {"registered_from": str(src.resolve())}
        else:
            model_dir.mkdir()
            (model_dir / "HUB_ID").write_text(cfg.policy_path)
            record = {"registered_from": cfg.policy_path, "hub": True}
        record.update({"vla": cfg.vla, "ckpt": cfg.ckpt, "hash": checkpoint_hash(model_dir)})
        write_json(dest / "training_record.json", record)
        return model_dir
    if spec.trainer is not None:  # a policy dynagrasp trains itself (perceived)
        import importlib

        module, name = spec.trainer.split(":")
        return getattr(importlib.import_module(module), name)(cfg, dest, log)

    tasks = cfg.tasks or select_tasks("all")
    refs = dataset_refs(cfg.root, tasks)
    frames = sum(r.frames for r in refs)
    steps = cfg.steps or max(1, math.ceil(cfg.budget_epochs * frames / cfg.batch_size))
    repo_id, ds_root = merged_dataset(cfg.root, tasks)
    run_dir = dest / "run"
    vocab = None
    if cfg.instruction:
        vocab = cfg.init_vocab or instruction_vocab(refs)
        unseen = sorted(set(instruction_vocab(refs)) - set(vocab))
        if unseen:
            log(f"--instruction: the --init-from checkpoint's vocabulary lacks {', '.join(unseen)} (ignored)")
    cmd = lerobot_train_command(cfg, repo_id, ds_root, steps, run_dir, vocab)
    init = cfg.init_record()
    # what a resumed run must share (trees may move: a local --init-from counts by its hash, not its path)
    setting = {"datasets": [_content(r) for r in refs],
               "command": [a for a in cmd[3:] if not a.startswith((*RESUME_FLAGS, "--output_dir=", "--dataset.root="))
                           and not (init and init["hash"] and a.startswith("--policy.path="))]}
    if init:
        setting["init_from"] = init["hash"] or init["init_from"]
    setting_file = dest / SETTING_FILE
    resume = resume_checkpoint(run_dir, setting_file, cmd, setting, steps)
    # written before lerobot-train starts, so that a run killed at any point is checked against it when resumed
    write_json(setting_file, setting)
    if resume is None:
        if run_dir.exists():  # a run killed before its first checkpoint: nothing in it to keep
            shutil.rmtree(run_dir)
        run_cmd = cmd
    else:
        # lerobot resumes from the checkpoint's own train config; the step budget, intervals, device and paths
        # are passed again (the paths so that a moved output tree resumes where it now is)
        run_cmd = [*cmd[:3], f"--config_path={resume[1] / 'pretrained_model' / 'train_config.json'}", "--resume=true",
                   *(a for a in cmd[3:] if a.startswith((*RESUME_FLAGS, "--output_dir=", "--dataset.root=")))]
    resumed_from = None if resume is None else resume[0]
    log(f"lerobot-train: {steps} steps x batch {cfg.batch_size} = {steps * cfg.batch_size / frames:.2f} epochs "
        f"of {frames} frames ({len(tasks)} tasks)"
        + (f"; resuming the interrupted run at step {resumed_from}" if resumed_from is not None else ""))
    log_path = dest / "train.log"
    spans = training_spans(dest, resume, t0)
    if resumed_from != steps:  # a run killed after its last checkpoint only needs the copy below
        with log_path.open("a" if resume is not None else "w") as fh, thinning(run_dir, cfg.keep_checkpoints):
            proc = subprocess.run(run_cmd, stdout=fh, stderr=subprocess.STDOUT, env=offline_env(cfg.torch_threads))
        if proc.returncode != 0:
            tail = "".join(log_path.read_text().splitlines(keepends=True)[-15:])
            raise RuntimeError(f"lerobot-train failed (exit {proc.returncode}); log {log_path}:\n{tail}")
    spans[-1].update(ended=train_runs.clock(), to_step=steps)
    write_json(dest / SPANS_FILE, spans)
    done = last_checkpoint(run_dir)
    if done is None or done[0] != steps:
        raise RuntimeError(f"lerobot-train ended without a checkpoint at step {steps} in {run_dir / 'checkpoints'} "
                           f"(last: {None if done is None else done[0]}); log {log_path}")
    tmp = dest / ".pretrained_model.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(done[1] / "pretrained_model", tmp)
    os.replace(tmp, model_dir)  # the model appears whole or not at all
    losses = re.findall(r"loss:([0-9.]+)", log_path.read_text())
    record = {
        "vla": cfg.vla, "ckpt": cfg.ckpt, "command": cmd, "steps": steps, "batch_size": cfg.batch_size,
        "epochs": steps * cfg.batch_size / frames, "budget_epochs": cfg.budget_epochs, "frames": frames,
        "datasets": [r.to_json() for r in refs], "train_dataset": str(ds_root), "device": cfg.device,
        # the checkpoint's cost over every invocation that led to it (a killed one up to its last checkpoint)
        "wall_time_s": round(sum(s["ended"] - s["started"] for s in spans), 1),
        "invocation_wall_times_s": [round(s["ended"] - s["started"], 1) for s in spans],
        "last_loss": float(losses[-1]) if losses else None,
        "hash": checkpoint_hash(model_dir), "action_key": ACTION, "resumed_from_step": resumed_from,
        "init_from": init,  # None: the policy's own start (a VLA's base checkpoint, or random weights)
    }
    write_json(dest / "training_record.json", record)
    return model_dir
