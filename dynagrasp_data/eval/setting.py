"""What one ``dynagrasp eval`` run is: its configuration, the resolved plan every process shares (checkpoints and
loop), and the fields of the records it writes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynagrasp_data.eval.loop import DynaWMRef, LoopConfig
from dynagrasp_data.features import DEFAULT_N_ACTION_STEPS
from dynagrasp_data.paths import CHECKPOINT_ROOT, RESULTS_DIR, results_name, run_tag
from dynagrasp_data.policies import POLICIES, PolicyRef, check_ckpt_kind, resolve_policy, short_hash
from dynagrasp_data.seeds import SPLIT_NAMES, SPLITS

RECORD_FIELDS = ("arm", "split", "task", "family", "seed", "episode", "success", "outcome", "goals_placed", "steps",
                 "target_speed", "latency_steps", "n_action_steps", "max_steps", "vla", "ckpt", "policy_hash",
                 "dynawm_variant", "dynawm_hash", "dynawm_name", "gripper", "wait_history", "gripper_partial", "chunks",
                 "dynawm_chunks", "base_ms", "dynawm_ms", "wall_s", "instruction", "video")

TIMING_FIELDS = ("base_ms", "dynawm_ms", "wall_s")  # differ between runs; everything else is a function of the seed

def partial_gripper_share(actions: np.ndarray) -> float:
    """The share of executed steps (``actions`` (steps, 7)) whose gripper command lies strictly between open (0)
    and closed (1): fingers half-closed. 0 for a base whose commands are binary or executed as a decision."""
    g = np.asarray(actions, np.float32)[:, 6]
    return round(float(np.mean((g > 0.0) & (g < 1.0))), 4) if len(g) else 0.0

def comparable(record: dict) -> dict:
    """A record without its timings: what must be equal between two runs of the same seeds."""
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}

class ResultsMismatchError(ValueError):
    """``out`` holds results of a different setting."""

@dataclass
class EvalConfig:
    """One ``dynagrasp eval`` run. The CLI has one flag per field with the same default (``--task`` sets ``tasks``,
    ``--checkpoints`` ``checkpoint_root``)."""

    vla: str
    ckpt: str = "coarse"
    tasks: list[str] = field(default_factory=list)  # empty: all 32
    episodes: int = 50
    policy_path: str | None = None
    checkpoint_root: Path = CHECKPOINT_ROOT
    dynawm: Path | None = None
    also_base: bool = False
    latency_steps: int = 0
    n_action_steps: int = DEFAULT_N_ACTION_STEPS
    workers: int = 1
    #: episodes each worker steps in lockstep, the base policy and DynaWM called once for all that replan at a step
    #: (records do not depend on it, up to the floating point of a batched forward pass). 8: the fastest measured on
    #: these cores for a network base (docs/results.md, "Evaluation speed"); 1 is the serial loop
    envs_per_worker: int = 8
    videos: int = 0  # per task and arm, the first episodes
    out: Path | None = None  # default results/<vla>-<ckpt>-<base|dynawm-<run name>>[-k<K>][-m<M>]
    seed_start: int | None = None  # None: the first seed of ``split``
    #: "val": the validation seeds (900,000..), on which checkpoints, thresholds and variants are chosen; "dev": the
    #: development seeds (1,000,000..), for diagnoses and comparisons; "test": the test seeds (2,000,000..), final
    #: numbers, one run per final setting (the test ledger)
    split: str = "dev"
    retest: str | None = None  # the test split: why a base checkpoint's test run is repeated with another setting
    #: evaluate a DynaWM under another loop than it was trained for (latency K, executed actions M)
    allow_loop_mismatch: bool = False
    flow_steps: int | None = None  # DynaWM Euler steps (None: the checkpoint's)
    sampling: str = "episode"  # DynaWM noise-start variants: "episode" | "fresh" | "zero"
    gripper: str = "hysteresis"  # DynaWM's gripper at execution: "hysteresis" (a decision) | "raw" | "release"
    #: DynaWM regenerates only once its frame history is real; the base's chunks run before (see eval.loop)
    wait_history: bool = False
    #: the base arm's gripper at execution: "raw" (the paper's base) | "hysteresis" (DynaWM's decision, as a control)
    #: | "release" (the decision, a release the chunk plans executed from its first action; eval/loop.py)
    base_gripper: str = "raw"
    max_steps: int | None = None  # step limit override (None: each task's own)
    torch_threads: int = 1
    device: str = "cpu"  # torch device of the base policy and DynaWM (bit-exact repeatability is a CPU property)
    overwrite: bool = False
    #: evaluate a DynaWM trained on another base policy's chunks (refused by default: weights are per base policy)
    allow_base_mismatch: bool = False

    def __post_init__(self) -> None:
        from dynagrasp_data.sim.tasks import get_task, task_names

        POLICIES.get(self.vla)  # UnknownNameError with suggestions
        check_ckpt_kind(self.ckpt)
        self.tasks = list(self.tasks) or task_names()
        for t in self.tasks:
            get_task(t)
        LoopConfig(n_action_steps=self.n_action_steps, latency_steps=self.latency_steps)  # validates both
        for name in ("episodes", "workers", "envs_per_worker", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.videos < 0:
            raise ValueError(f"--videos must be >= 0, got {self.videos}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {self.max_steps}")
        horizon = self.max_steps or min(get_task(t).max_steps for t in self.tasks)
        if self.latency_steps >= horizon:
            raise ValueError(f"--latency-steps {self.latency_steps} >= the episode's {horizon} steps: no chunk would "
                             "ever run")
        from dynagrasp_data.devices import check_device

        check_device(self.device)  # also for bases that run no torch: a typo must not pass silently
        if self.split not in SPLITS:
            raise ValueError(f"--split must be one of {tuple(SPLITS)}, got {self.split!r}")
        from dynagrasp_data.eval.loop import GRIPPER_MODES, SAMPLING

        if self.sampling not in SAMPLING:  # checked without --dynawm too: a typo must not pass silently
            raise ValueError(f"--sampling must be one of {SAMPLING}, got {self.sampling!r}")
        if self.gripper not in GRIPPER_MODES:
            raise ValueError(f"--gripper must be one of {GRIPPER_MODES}, got {self.gripper!r}")
        if self.base_gripper not in GRIPPER_MODES:
            raise ValueError(f"--base-gripper must be one of {GRIPPER_MODES}, got {self.base_gripper!r}")
        seeds = SPLITS[self.split]
        if self.seed_start is None:
            self.seed_start = seeds.start
        if self.seed_start not in seeds or self.seed_start + self.episodes > seeds.stop:
            raise ValueError(f"seeds {self.seed_start}..{self.seed_start + self.episodes - 1} must lie in the "
                             f"{SPLIT_NAMES[self.split]} range [{seeds.start}, {seeds.stop}) (--split "
                             f"{' | '.join(SPLITS)}; collection seeds are reserved)")
        if self.retest is not None and (self.split != "test" or not self.retest.strip()):
            raise ValueError("--retest REASON is for the test split (--split test) and needs a reason")
        if self.wait_history and self.dynawm is None:
            raise ValueError("--wait-history is a DynaWM setting; pass --dynawm too")
        if self.also_base and self.dynawm is None:
            raise ValueError("also_base needs a DynaWM checkpoint (--dynawm): without one only the base arm runs")
        self.checkpoint_root = Path(self.checkpoint_root)
        if self.dynawm is not None:
            self.dynawm = Path(self.dynawm)
        if self.out is None:
            tag = "base"
            if self.dynawm is not None:  # runs/act-coarse-full -> results/act-coarse-dynawm-full
                tag = "dynawm-" + run_tag(self.dynawm, self.vla, self.ckpt)
            tag += f"-k{self.latency_steps}" if self.latency_steps else ""
            tag += f"-m{self.n_action_steps}" if self.n_action_steps != DEFAULT_N_ACTION_STEPS else ""
            tag += {"hysteresis": "-basegrip", "release": "-baserelease"}.get(self.base_gripper, "")
            tag += "-release" if self.dynawm is not None and self.gripper == "release" else ""
            tag += "-waithist" if self.wait_history else ""
            tag += "" if self.split == "dev" else f"-{self.split}"
            self.out = RESULTS_DIR / results_name(self.vla, self.ckpt, tag)
        self.out = Path(self.out)

    @property
    def arms(self) -> tuple[str, ...]:
        if self.dynawm is None:
            return ("base",)
        return ("base", "dynawm") if self.also_base else ("dynawm",)

@dataclass(frozen=True)
class EvalPlan:
    """What every process needs: resolved checkpoints (paths and hashes) and the loop; picklable."""

    base: PolicyRef
    dynawm: DynaWMRef | None
    loop: LoopConfig
    arms: tuple[str, ...]
    max_steps: int | None
    torch_threads: int
    out: Path
    device: str = "cpu"
    split: str = "dev"
    loop_mismatch: tuple[str, ...] = ()  # how the loop differs from DynaWM's own, where --allow-loop-mismatch ran it

    def setting(self) -> dict:
        """What must match for two runs' records to share a results directory."""
        d = self.dynawm
        return {
            "split": self.split, "vla": self.base.vla, "ckpt": self.base.ckpt, "policy_path": self.base.path,
            "policy_hash": self.base.hash,
            "dynawm": None if d is None else {"path": d.path, "hash": d.hash, "variant": d.variant, "size": d.size,
                                               "name": d.name, "trained_on": d.trained_on, "flow_steps": d.flow_steps,
                                               "frame_stride": d.frame_stride, "sampling": d.sampling,
                                               "gripper": d.gripper, "wait_history": d.wait_history,
                                               "trained_for": {"latency_steps": d.trained_latency,
                                                               "n_action_steps": d.trained_n_action_steps}},
            "arms": list(self.arms), "latency_steps": self.loop.latency_steps, "n_action_steps": self.loop.n_action_steps,
            "horizon": self.loop.horizon, "history": self.loop.history, "base_gripper": self.loop.base_gripper,
            "max_steps": self.max_steps, "loop_mismatch": list(self.loop_mismatch),
            "torch_threads": self.torch_threads, "device": self.device,
        }

def prepare_eval(cfg: EvalConfig) -> EvalPlan:
    """Resolve the base checkpoint and DynaWM (``MissingCheckpointError`` / ``MissingDynaWMError`` / ``ValueError``
    saying what is wrong) without loading weights; under a launcher, check that every rank gets a unit."""
    from dynagrasp_data.distributed import world_size

    units = len(cfg.tasks) * cfg.episodes
    if world_size() > units:
        raise ValueError(f"{world_size()} ranks for {units} (task, seed) units: every rank needs one; launch at most "
                         f"{units} (--nproc-per-node x --nnodes) or evaluate more episodes")
    base = resolve_policy(cfg.vla, cfg.ckpt, cfg.policy_path, cfg.checkpoint_root)
    dynawm = DynaWMRef.resolve(cfg.dynawm, cfg.flow_steps, cfg.sampling, cfg.gripper,
                                                        cfg.wait_history) if cfg.dynawm is not None else None
    if dynawm is None and cfg.flow_steps is not None:
        raise ValueError("flow_steps is a DynaWM setting; pass --dynawm too")
    if dynawm is not None and dynawm.trained_on is not None and not cfg.allow_base_mismatch:
        t = dynawm.trained_on
        if (t["name"], t["ckpt"], t["hash"]) != (base.vla, base.ckpt, base.hash):
            raise ValueError(f"DynaWM at {dynawm.path} was trained on the chunks of {t['name']} {t['ckpt']} "
                             f"(checkpoint {short_hash(t['hash'])}), not of {base.vla} {base.ckpt} ({short_hash(base.hash)}); "
                             "DynaWM's weights are per base policy (pass --allow-base-mismatch to evaluate it anyway)")
    loop = LoopConfig(n_action_steps=cfg.n_action_steps, latency_steps=cfg.latency_steps,
                      base_gripper=cfg.base_gripper)
    diff = dynawm.loop_mismatch(loop) if dynawm is not None else []
    if diff and not cfg.allow_loop_mismatch:
        raise ValueError(f"DynaWM at {dynawm.path} was trained for another loop ({'; '.join(diff)}); evaluate it "
                         "under its own (--latency-steps / --n-action-steps) or pass --allow-loop-mismatch")
    return EvalPlan(base, dynawm, loop, cfg.arms, cfg.max_steps, cfg.torch_threads, cfg.out, cfg.device, cfg.split,
                    tuple(diff))
