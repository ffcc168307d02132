"""``dynagrasp eval``: tasks x episodes of one base policy, with or without DynaWM, in parallel and resumable.

Episodes. Episode ``i`` of every task uses seed ``seed_start + i`` of the split's range (:mod:`dynagrasp_data.seeds`:
``val`` for choices, ``dev`` for development, ``test`` for final numbers, each disjoint from the collection seeds), and
both arms (the frozen base alone, ``base``, and base + DynaWM, ``dynawm``) use the same seeds, so they face the same
draws. A run on the test split is written to the results root's test ledger first (:mod:`dynagrasp_data.eval.ledger`),
which refuses a second choice for the same base checkpoint and condition unless ``retest`` says why.
``also_base`` runs both arms in one job; otherwise a job with ``dynawm`` runs the DynaWM arm and one without runs
the base arm, and ``dynagrasp report`` pairs them.

Determinism. An episode is a function of its seed: the env is reset from it, the base policy and DynaWM's flow noise
are re-seeded from it (:mod:`dynagrasp_data.policies`, :class:`~dynagrasp_data.eval.loop.Regenerator`), and every
process runs torch on ``torch_threads`` threads (default 1; kernels may sum in another order on another thread
count). So ``workers=N`` gives the records ``workers=1`` gives, timings aside; parallelism comes from ``workers``,
spawned processes (each loads the base policy and DynaWM once, and keeps the environments of its last two tasks).

Outputs, in ``out``::

    config.json      the setting (base policy + checkpoint hash, DynaWM path + hash + variant + size, K, M, seeds,
                     step limit, torch threads), the tasks and episodes asked for, seed ranges, code version, the
                     machines that ran its episodes (CPU, kernel instruction set, torch, CUDA device; results written
                     before the field list only those since)
    episodes.jsonl   one record per episode (fields: :data:`RECORD_FIELDS`), appended as episodes finish and
                     rewritten in job order (arm-interleaved, task, seed) at the end
    summary.json     per arm: success per task, per family (macro over its tasks) and overall (macro over tasks, and
                     pooled), median ms per chunk of the base policy and of DynaWM, DynaWM's share of the loop's time;
                     with both arms, the gain and Up/Tie/Down (:mod:`dynagrasp_data.eval.report`)
    videos/<arm>/<task>-<seed>-<success|failure>.mp4   the first ``videos`` episodes of every task: the three views
                     tiled (front | side | wrist), with a 0.7 s end card bordered green (success) or red (failure)

Resume: run the same command again and the episodes already in ``episodes.jsonl`` are kept, the rest are run; a
different setting in the same ``out`` is refused unless ``overwrite``. More tasks or episodes may be added to a
results directory this way; ``summary.json`` covers every record in it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from dynagrasp_data import __version__
from dynagrasp_data.eval.loop import DynaWMRef, Episode, LoopConfig, Regenerator, run_lockstep
from dynagrasp_data.features import DEFAULT_N_ACTION_STEPS
from dynagrasp_data.files import write_json, writer_lock
from dynagrasp_data.paths import CHECKPOINT_ROOT, RESULTS_DIR, results_name, run_tag
from dynagrasp_data.policies import POLICIES, PolicyRef, check_ckpt_kind, resolve_policy, short_hash
from dynagrasp_data.progress import OnEvent, Reporter
from dynagrasp_data.seeds import SEED_RANGES, SPLIT_NAMES, SPLITS, split_of
from dynagrasp_data.settings import setting_diff
from dynagrasp_data.sim.media import RolloutVideo

RECORD_FIELDS = ("arm", "split", "task", "family", "seed", "episode", "success", "steps", "target_speed", "latency_steps",
                 "n_action_steps", "max_steps", "vla", "ckpt", "policy_hash", "dynawm_variant", "dynawm_hash", "dynawm_name",
                 "gripper", "wait_history", "gripper_partial", "chunks", "dynawm_chunks", "base_ms", "dynawm_ms", "wall_s",
                 "instruction", "video")
TIMING_FIELDS = ("base_ms", "dynawm_ms", "wall_s")  # differ between runs; everything else is a function of the seed


def partial_gripper_share(actions: np.ndarray) -> float:
    """The share of executed steps (``actions`` (steps, 7)) whose gripper command lies strictly between open (0)
    and closed (1): fingers half-closed. 0 for a base whose commands are binary or executed as a decision."""
    g = np.asarray(actions, np.float32)[:, 6]
    return round(float(np.mean((g > 0.0) & (g < 1.0))), 4) if len(g) else 0.0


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


# ---------------------------------------------------------------------------------------------- episodes
@dataclass(frozen=True)
class Job:
    index: int  # position in job order
    arm: str
    task: str
    seed: int
    episode: int
    video: bool


class EpisodeRunner:
    """Runs jobs in one process, ``slots`` episodes in lockstep (:func:`~dynagrasp_data.eval.loop.run_lockstep`):
    the base policy and DynaWM are loaded once (each episode gets a fork of the base), environments kept per task
    (one per episode running; the free ones of the last tasks stay open)."""

    def __init__(self, plan: EvalPlan, slots: int = 1):
        self.plan, self.slots = plan, slots
        self.base = plan.base.build(plan.device)
        self.regen = Regenerator(plan.dynawm, plan.device) if "dynawm" in plan.arms else None
        self.free: dict[str, list] = {}  # task -> environments no episode runs in, the last used last

    def _env(self, task: str):
        from dynagrasp_data.sim.env import make_env

        envs = self.free.get(task)
        if envs:
            env = envs.pop()
            if not envs:
                del self.free[task]
            return env
        return make_env(task, render_images=False, max_steps=self.plan.max_steps)

    def _release(self, env) -> None:
        name = env.spec_task.name
        self.free[name] = [*self.free.pop(name, []), env]  # the last used last
        while sum(map(len, self.free.values())) > self.slots + 1:
            oldest = next(iter(self.free))
            self.free[oldest].pop(0).close()
            if not self.free[oldest]:
                del self.free[oldest]

    def start(self, job: Job) -> Episode:
        """The episode of ``job``, reset and ready to step, in an environment of its own."""
        from dynagrasp_data.policies import fork_policy

        plan = self.plan
        env = self._env(job.task)
        regen = self.regen if job.arm == "dynawm" else None
        base = fork_policy(self.base)
        env.render_images = bool(base.needs_images or (regen is not None and regen.needs_images) or job.video)
        video = None
        if job.video:
            path = plan.out / "videos" / job.arm / f"{job.task}-{job.seed}.mp4"
            video = RolloutVideo(path, f"{job.task} seed {job.seed} {plan.base.vla}-{plan.base.ckpt} {job.arm}")
        try:
            ep = Episode(env, base, job.seed, plan.loop, regen, on_frame=video.add if video else None)
        except BaseException:
            if video is not None:
                video.abort()
            self._release(env)
            raise
        ep.job, ep.video = job, video
        return ep

    def record(self, ep: Episode, r) -> dict:
        """The job's result (``{"index", "record"}``) once its episode ended; its environment is free again."""
        plan, job = self.plan, ep.job
        try:
            video_path = ep.video.finish(r.success) if ep.video is not None else None
        finally:
            self._release(ep.env)
        d = plan.dynawm if job.arm == "dynawm" else None
        record = {
            "arm": job.arm, "split": plan.split, "task": r.task, "family": r.family, "seed": r.seed,
            "episode": job.episode, "success": r.success, "steps": r.steps, "target_speed": r.target_speed,
            "latency_steps": plan.loop.latency_steps, "n_action_steps": plan.loop.n_action_steps,
            "max_steps": plan.max_steps,  # the step-limit override (None: the task's own)
            "vla": plan.base.vla, "ckpt": plan.base.ckpt, "policy_hash": plan.base.hash,
            "dynawm_variant": d.variant if d else None, "dynawm_hash": d.hash if d else None,
            "dynawm_name": d.name if d else None,
            "gripper": d.gripper if d else plan.loop.base_gripper,  # how this arm's gripper commands were executed
            "wait_history": d.wait_history if d else None,  # DynaWM ran only once its frame history was real
            "gripper_partial": partial_gripper_share(r.actions),
            "chunks": r.chunks, "base_ms": round(r.base_ms, 3),
            "dynawm_chunks": r.dynawm_chunks if d else None,
            "dynawm_ms": round(r.dynawm_ms, 3) if r.dynawm_ms is not None else None, "wall_s": round(r.wall_s, 4),
            "instruction": r.instruction,
            "video": str(video_path.relative_to(plan.out)) if video_path is not None else None,
        }
        return {"index": job.index, "record": record}

    def run_many(self, next_job: Callable[[bool], Job | None], consume: Callable[[Job, dict], None]) -> None:
        """The jobs ``next_job(idle)`` gives (None: none now; the end when ``idle``), ``slots`` at a time in lockstep;
        ``consume(job, result)`` as each episode ends. On an error, the videos of the episodes running are dropped."""
        live: list[Episode] = []

        def next_episode(idle: bool) -> Episode | None:
            job = next_job(idle)
            if job is None:
                return None
            live.append(self.start(job))
            return live[-1]

        def done(ep: Episode, r) -> None:
            live.remove(ep)
            consume(ep.job, self.record(ep, r))

        try:
            run_lockstep(next_episode, self.slots, done)
        except BaseException:
            for ep in live:
                if ep.video is not None:
                    ep.video.abort()
                self._release(ep.env)
            raise

    def run(self, job: Job) -> dict:
        out: list[dict] = []
        jobs = [job]
        self.run_many(lambda idle: jobs.pop() if jobs else None, lambda j, res: out.append(res))
        return out[0]

    def close(self) -> None:
        for envs in self.free.values():
            for e in envs:
                e.close()
        self.free.clear()


def eval_worker(jobs, results, plan: EvalPlan, slots: int = 1) -> None:
    """An episode process of :class:`~dynagrasp_data.collect.workers.WorkerPool`: :class:`Job` in, ``slots`` run in
    lockstep, ``("done", job, result)`` or ``("error", job, traceback)`` out (job None: its start-up failed); None
    ends it once the episodes it runs are done."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software rasterizer on one core per worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's: it stops the workers
    job = runner = None
    ended = False

    def next_job(idle: bool) -> Job | None:
        nonlocal job, ended
        if ended or not (idle or jobs.poll()):
            return None  # nothing now: the episodes running go on
        try:
            got = jobs.recv()
        except EOFError:  # the parent is gone
            got = None
        if got is None:
            ended = True
            return None
        job = got
        return got

    try:
        import torch

        torch.set_num_threads(plan.torch_threads)
        runner = EpisodeRunner(plan, slots)
        try:
            runner.run_many(next_job, lambda j, result: results.send(("done", j, result)))
        except OSError:
            return  # the parent is gone
    except Exception:
        with contextlib.suppress(OSError):
            results.send(("error", job, traceback.format_exc()))
    finally:
        if runner is not None:
            runner.close()


# ---------------------------------------------------------------------------------------------- the job
@dataclass
class EvalOutcome:
    out: Path
    records: list[dict]  # every record in the results directory, in job order
    summary: dict
    ran: int  # episodes run by this call
    seconds: float
    stopped: bool = False


def jobs_for(cfg: EvalConfig) -> list[Job]:
    jobs = []
    for task in cfg.tasks:
        for i in range(cfg.episodes):
            for arm in cfg.arms:
                jobs.append(Job(len(jobs), arm, task, cfg.seed_start + i, i, i < cfg.videos))
    return jobs


def _read_records(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a crash: that episode runs again
            continue
    return out


def _identity(setting: dict, seed_start: int | None = None) -> dict:
    """The setting without where the checkpoints lie (they are identified by their hashes); ``seed_start`` names the
    split of a setting written before it carried one."""
    out = {k: v for k, v in setting.items() if k != "policy_path"}
    if "split" not in out and seed_start is not None:
        out["split"] = split_of(seed_start)
    out.setdefault("base_gripper", "raw")  # results written before the option existed executed the base's commands
    out.setdefault("loop_mismatch", [])  # results written before the check ran DynaWM under the loop asked for
    if out.get("dynawm"):
        # the loop it was trained for is a property of its hash, recorded for the reader, not compared
        out["dynawm"] = {k: v for k, v in out["dynawm"].items() if k not in ("path", "name", "trained_for")}
        out["dynawm"].setdefault("wait_history", False)  # results written before the option regenerated every chunk
    return out


def _check_results(cfg: EvalConfig, plan: EvalPlan) -> None:
    """:class:`ResultsMismatchError` where ``out`` holds another setting's results (and ``overwrite`` is off); reads
    only."""
    cfg_file = cfg.out / "config.json"
    if cfg.overwrite or not cfg_file.is_file():
        return
    old = json.loads(cfg_file.read_text())
    diff = setting_diff(_identity(old["setting"], old.get("seed_start")), _identity(plan.setting()))
    if diff:
        raise ResultsMismatchError(f"{cfg.out} holds results of another setting ({', '.join(diff)}); pass --overwrite "
                                   "or another --out")


def _open_results(cfg: EvalConfig, plan: EvalPlan) -> list[dict]:
    """Create ``out`` or check that it holds this setting's results; returns the records already there."""
    out = cfg.out
    cfg_file = out / "config.json"
    if cfg.overwrite and out.exists():
        for name in ("config.json", "episodes.jsonl", "summary.json"):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "videos", ignore_errors=True)
        shutil.rmtree(out / PARTS, ignore_errors=True)
    if cfg_file.is_file():
        old = json.loads(cfg_file.read_text())
        there, now = _identity(old["setting"], old.get("seed_start")), _identity(plan.setting())
        diff = setting_diff(there, now)
        if diff:
            what = ", ".join(diff)
            raise ResultsMismatchError(f"{out} holds results of another setting ({what}); pass --overwrite or another --out")
        tasks = list(dict.fromkeys([*old["tasks"], *cfg.tasks]))
        episodes = max(old["episodes"], cfg.episodes)
    else:
        tasks, episodes = cfg.tasks, cfg.episodes
    out.mkdir(parents=True, exist_ok=True)
    before = json.loads(cfg_file.read_text()) if cfg_file.is_file() else {}
    meta = {
        "setting": plan.setting(), "tasks": tasks, "episodes": episodes, "seed_start": cfg.seed_start,
        "seed_ranges": SEED_RANGES, "workers": cfg.workers, "envs_per_worker": cfg.envs_per_worker,
        "videos": cfg.videos, "code_version": __version__,
    }
    if "machines" in before:  # run_eval adds this machine when it runs an episode here
        meta["machines"] = before["machines"]
    # ``updated``: when the results last changed. A resumed run that finds nothing to do and the same meta leaves the
    # file (and so summary.json) as it was; run_eval stamps it again once an episode is added
    unchanged = "updated" in before and {k: v for k, v in before.items() if k != "updated"} == json.loads(json.dumps(meta))
    if not unchanged:
        write_json(cfg_file, {**meta, "updated": _now()})
    return _read_records(out / "episodes.jsonl")


def _add_machine(cfg_file: Path, part: bool = False) -> None:
    """List this machine in ``config.json``'s ``machines`` (once) before it runs episodes there: a row resumed on
    another CPU or torch holds episodes of both (their floating point may differ; :func:`~dynagrasp_data.devices.machine`).
    ``part``: a rank's own file beside its part (merged into ``config.json`` at the end)."""
    from dynagrasp_data.devices import machine

    config = json.loads(cfg_file.read_text()) if not part or cfg_file.is_file() else {}
    here = machine()
    if here not in config.setdefault("machines", []):
        config["machines"].append(here)
        write_json(cfg_file, config)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _summary(plan: EvalPlan, records: list[dict], config: dict) -> dict:
    from dynagrasp_data.eval.report import macro, summarize, task_stats, up_tie_down

    arms = {}
    for arm in ("base", "dynawm"):
        rs = [r for r in records if r["arm"] == arm]
        if not rs:
            continue
        s = summarize(rs)
        wall = sum(r["wall_s"] for r in rs)
        # DynaWM's seconds: its mean per regenerated chunk times those chunks (records before the field: every chunk)
        dyn = [r["dynawm_ms"] * r.get("dynawm_chunks", r["chunks"]) / 1e3 for r in rs if r.get("dynawm_ms") is not None]
        base = [r["base_ms"] * r["chunks"] / 1e3 for r in rs]
        s["timing"] = {
            "base_ms_per_chunk": float(np.median([r["base_ms"] for r in rs])),
            "dynawm_ms_per_chunk": float(np.median([r["dynawm_ms"] for r in rs if r.get("dynawm_ms") is not None]))
            if dyn else None,
            "base_share": sum(base) / wall if wall else None,
            "dynawm_share": sum(dyn) / wall if dyn and wall else None,
            "steps_per_s": sum(r["steps"] for r in rs) / wall if wall else None,
            "episode_s": wall / len(rs),
        }
        arms[arm] = s
    summary = {"config": config, "arms": arms}
    if len(arms) == 2:
        b = task_stats(r for r in records if r["arm"] == "base")
        n = task_stats(r for r in records if r["arm"] == "dynawm")
        tasks = [t for t in b if t in n]
        up, tie, down = up_tie_down(b, n, tasks)
        gain = macro(n, tasks) - macro(b, tasks)
        summary["comparison"] = {"tasks": len(tasks), "gain": float(gain * 100), "up": up, "tie": tie, "down": down}
    return summary


PARTS = "parts"  # out/parts/rank-<r>.jsonl: the episodes of rank r of a sharded run, merged at its end
#: the record fields that must agree with the setting for a part's episode to be merged (the rest vary per episode)
PART_KEYS = ("split", "vla", "ckpt", "policy_hash", "latency_steps", "n_action_steps", "max_steps")


def unit_of(job: Job) -> tuple[str, int]:
    """The unit a sharded run hands out: one (task, seed), both arms together."""
    return job.task, job.seed


def _part_records(cfg: EvalConfig, plan: EvalPlan) -> list[dict]:
    """The episodes in the parts of a sharded run not yet merged; a part's episode of another setting is refused."""
    want = {"split": plan.split, "vla": plan.base.vla, "ckpt": plan.base.ckpt, "policy_hash": plan.base.hash,
            "latency_steps": plan.loop.latency_steps, "n_action_steps": plan.loop.n_action_steps,
            "max_steps": plan.max_steps}
    out = []
    for part in sorted((cfg.out / PARTS).glob("rank-*.jsonl")):
        for r in _read_records(part):
            diff = setting_diff({k: r.get(k) for k in PART_KEYS}, want)
            if r.get("arm") == "dynawm" and plan.dynawm is not None and r.get("dynawm_hash") != plan.dynawm.hash:
                diff.append(f"dynawm_hash: there {r.get('dynawm_hash')!r}, now {plan.dynawm.hash!r}")
            if diff:
                raise ResultsMismatchError(f"{part} holds episodes of another setting ({', '.join(diff)}); remove "
                                           f"{cfg.out / PARTS} or pass --overwrite")
            out.append(r)
    return out


def run_eval(cfg: EvalConfig, plan: EvalPlan | None = None, on_event: OnEvent | None = None) -> EvalOutcome:
    """Run (or resume) the evaluation ``cfg`` describes; ``plan`` from :func:`prepare_eval` (made if None).

    Under a launcher (``torchrun``: :mod:`dynagrasp_data.distributed`) each rank runs the (task, seed) units with
    ``unit % world == rank`` and writes them to ``parts/rank-<rank>.jsonl``; every rank checks the setting before any
    writes, rank 0 opens the results directory, and once all are done rank 0 merges the parts into
    ``episodes.jsonl`` and ``summary.json``, which then equal a one-process run's (timings aside). A killed rank's
    part is kept: the same command resumes it (with any world size).

    ``on_event`` gets the job's progress (:mod:`dynagrasp_data.progress`; units are episodes of all arms; rank 0's
    share under a launcher): ``start`` also carries ``tasks``, ``arms``, ``episodes`` (per task and arm), ``vla``,
    ``ckpt``, ``latency_steps``, ``n_action_steps`` and ``records`` (the episodes a resumed run found); each finished
    episode is an ``{"event": "episode", "record": {...}}`` (the line written) before its ``advance``."""
    from dynagrasp_data.distributed import ranks

    t0 = time.perf_counter()
    plan = plan or prepare_eval(cfg)
    rank = ranks()[0]
    out = Path(cfg.out).resolve()
    lock = out.parent / (f".{out.name}.eval.lock" if rank == 0 else f".{out.name}.eval.rank-{rank}.lock")
    with writer_lock(lock, f"another dynagrasp eval is writing to {cfg.out}; wait for it or stop it"):
        return _run_eval(cfg, plan, on_event, t0)


def _run_eval(cfg: EvalConfig, plan: EvalPlan, on_event: OnEvent | None, t0: float) -> EvalOutcome:
    from dynagrasp_data.distributed import ranks

    all_jobs = jobs_for(cfg)
    units = list(dict.fromkeys(unit_of(j) for j in all_jobs))
    rank, world, barrier = ranks()
    entry = None
    if plan.split == "test":  # before anything is written: a refused run leaves no trace
        from dynagrasp_data.eval.ledger import check_test_run, record_test_run

        entry = check_test_run(_identity(plan.setting()), cfg.out, cfg.retest)
    if world > 1:
        _check_results(cfg, plan)  # every rank, before any writes: a refusal stops them all alike
    if rank == 0:
        _open_results(cfg, plan)
        if entry is not None:
            record_test_run(entry, cfg.out)
    barrier()
    results_file = cfg.out / "episodes.jsonl"
    done = _read_records(results_file)
    seen = {(r["arm"], r["task"], r["seed"]) for r in done}
    done += [r for r in _part_records(cfg, plan) if (r["arm"], r["task"], r["seed"]) not in seen]  # a killed shard's
    have = {(r["arm"], r["task"], r["seed"]) for r in done}
    mine = {u for i, u in enumerate(units) if i % world == rank}
    jobs = [j for j in all_jobs if (j.arm, j.task, j.seed) not in have and unit_of(j) in mine]
    if jobs and world == 1:
        _add_machine(cfg.out / "config.json")
    out_file = results_file
    if world > 1:
        (cfg.out / PARTS).mkdir(exist_ok=True)
        out_file = cfg.out / PARTS / f"rank-{rank}.jsonl"
        if jobs:
            _add_machine(cfg.out / PARTS / f"rank-{rank}.json", part=True)
    records = list(done)
    stopped = False
    n_all = len(all_jobs)
    report = Reporter("eval", on_event if rank == 0 else None, n_all, n_all - len(jobs), tasks=list(cfg.tasks),
                      arms=list(cfg.arms), episodes=cfg.episodes, vla=cfg.vla, ckpt=cfg.ckpt,
                      latency_steps=cfg.latency_steps, n_action_steps=cfg.n_action_steps, records=list(done))
    with out_file.open("a") as fh, report:

        def consume(res: dict) -> None:
            fh.write(json.dumps(res["record"]) + "\n")
            fh.flush()
            records.append(res["record"])
            report.emit("episode", record=res["record"])
            report.advance(by=1)

        try:
            if cfg.workers == 1 or len(jobs) <= 1:
                _run_serial(plan, jobs, cfg.envs_per_worker, consume)
            else:
                _run_parallel(plan, jobs, min(cfg.workers, len(jobs)), cfg.envs_per_worker, consume)
        except KeyboardInterrupt:
            stopped = True
    barrier()
    if world > 1:
        if rank == 0:
            records = _merge_parts(cfg, plan)
        barrier()
        records = _read_records(results_file)
        done_n = len(records)
        return EvalOutcome(cfg.out, records, json.loads((cfg.out / "summary.json").read_text()),
                           done_n - len(done), time.perf_counter() - t0, stopped)
    outcome = _finish(cfg, plan, records, len(done), t0, stopped)
    shutil.rmtree(cfg.out / PARTS, ignore_errors=True)  # a sharded run's parts, now in episodes.jsonl
    return outcome


def _finish(cfg: EvalConfig, plan: EvalPlan, records: list[dict], before: int, t0: float, stopped: bool) -> EvalOutcome:
    """Write ``episodes.jsonl`` in job order and ``summary.json`` over ``records``."""
    results_file = cfg.out / "episodes.jsonl"
    order = {(j.arm, j.task, j.seed): j.index for j in jobs_for(cfg)}
    records.sort(key=lambda r: (order.get((r["arm"], r["task"], r["seed"]), len(order)), r["task"], r["seed"], r["arm"]))
    tmp = results_file.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    tmp.replace(results_file)
    config = json.loads((cfg.out / "config.json").read_text())
    if len(records) > before:  # the results changed: stamp when
        config["updated"] = _now()
        write_json(cfg.out / "config.json", config)
    summary = _summary(plan, records, config)
    write_json(cfg.out / "summary.json", summary)
    return EvalOutcome(cfg.out, records, summary, len(records) - before, time.perf_counter() - t0, stopped)


def _merge_parts(cfg: EvalConfig, plan: EvalPlan) -> list[dict]:
    """Rank 0, once every rank is done: the parts' episodes and machines into the results directory, the parts
    removed (records written first, so a kill in between loses nothing: the parts are read again)."""
    done = _read_records(cfg.out / "episodes.jsonl")
    seen = {(r["arm"], r["task"], r["seed"]) for r in done}
    records = list(done)
    for r in _part_records(cfg, plan):
        if (r["arm"], r["task"], r["seed"]) not in seen:
            seen.add((r["arm"], r["task"], r["seed"]))
            records.append(r)
    config_file = cfg.out / "config.json"
    config = json.loads(config_file.read_text())
    for part in sorted((cfg.out / PARTS).glob("rank-*.json")):
        for m in json.loads(part.read_text()).get("machines", []):
            if m not in config.setdefault("machines", []):
                config["machines"].append(m)
    write_json(config_file, config)
    _finish(cfg, plan, records, len(done), time.perf_counter(), False)
    shutil.rmtree(cfg.out / PARTS, ignore_errors=True)
    return records


def _run_serial(plan: EvalPlan, jobs: list[Job], slots: int, consume: Callable[[dict], None]) -> None:
    if not jobs:
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(plan.torch_threads)
    runner = EpisodeRunner(plan, slots)
    pending = list(jobs)
    try:
        runner.run_many(lambda idle: pending.pop(0) if pending else None, lambda job, result: consume(result))
    finally:
        runner.close()
        torch.set_num_threads(threads)


def _run_parallel(plan: EvalPlan, jobs: list[Job], workers: int, slots: int, consume: Callable[[dict], None]) -> None:
    """``workers`` spawned processes (the collection's pool: a worker that dies is replaced and its episodes rerun)
    take the jobs in order, ``slots`` at a time each; results are consumed as they come."""
    from dynagrasp_data.collect.workers import WorkerPool

    pending, remaining = list(jobs), len(jobs)
    pool = WorkerPool(workers, eval_worker, (plan, slots), per_worker=slots, name="eval")
    try:
        while remaining:
            while pending and pool.free_slots > 0:
                pool.submit(pending.pop(0))
            msg = pool.get(timeout=1.0)
            if msg is None:
                continue
            if msg[0] == "error":
                _, job, tb = msg
                where = f"{job.arm} {job.task} seed {job.seed}" if job is not None else "start-up"
                raise RuntimeError(f"an evaluation worker failed ({where}):\n{tb}")
            consume(msg[2])
            remaining -= 1
    finally:
        pool.close()


def closed_loop_validation(checkpoint: Path, *, vla: str, ckpt: str, tasks: list[str], episodes: int,
                           policy_path: str | None, latency_steps: int, workers: int, out: Path) -> tuple[list[dict], float]:
    """``train``'s closed-loop validation (:data:`dynagrasp_data.model.train.ClosedLoop`): both arms of the DynaWM
    ``checkpoint`` on ``episodes`` validation seeds per task, into the results directory ``out`` (replaced). It is one
    process's run (with its own workers) under any launcher: ``train`` calls it on its main rank alone. The latency is
    the one asked for (``--closed-loop-latency`` may differ from the one trained for)."""
    from dynagrasp_data.distributed import single_rank

    with single_rank():
        outcome = run_eval(EvalConfig(vla=vla, ckpt=ckpt, tasks=tasks, episodes=episodes, policy_path=policy_path,
                                      dynawm=checkpoint, also_base=True, latency_steps=latency_steps, workers=workers,
                                      split="val", out=out, overwrite=True, allow_loop_mismatch=True))
    return outcome.records, outcome.seconds


def comparable(record: dict) -> dict:
    """A record without its timings: what must be equal between two runs of the same seeds."""
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}


__all__ = ["EvalConfig", "EvalOutcome", "EvalPlan", "Job", "RECORD_FIELDS", "ResultsMismatchError",
           "closed_loop_validation", "comparable", "prepare_eval", "run_eval"]
