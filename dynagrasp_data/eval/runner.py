"""The episodes of an evaluation: its jobs (arm, task, seed) in order, and the runner that plays them in one process,
several in lockstep, in the main process or in each worker of a pool."""

from __future__ import annotations

import contextlib
import os
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from dynagrasp_data.eval.loop import Episode, Regenerator, run_lockstep
from dynagrasp_data.eval.setting import EvalConfig, EvalPlan, partial_gripper_share
from dynagrasp_data.sim.media import RolloutVideo


@dataclass(frozen=True)
class Job:
    index: int  # position in job order
    arm: str
    task: str
    seed: int
    episode: int
    video: bool

def jobs_for(cfg: EvalConfig) -> list[Job]:
    jobs = []
    for task in cfg.tasks:
        for i in range(cfg.episodes):
            for arm in cfg.arms:
                jobs.append(Job(len(jobs), arm, task, cfg.seed_start + i, i, i < cfg.videos))
    return jobs

def unit_of(job: Job) -> tuple[str, int]:
    """The unit a sharded run hands out: one (task, seed), both arms together."""
    return job.task, job.seed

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
            "episode": job.episode, "success": r.success, "outcome": r.outcome, "goals_placed": r.goals_placed,
            "steps": r.steps, "target_speed": r.target_speed,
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
