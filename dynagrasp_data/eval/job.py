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

import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from dynagrasp_data.eval.results import (
    PARTS,
    EvalOutcome,
    add_machine,
    check_results,
    finish,
    identity,
    merge_parts,
    open_results,
    part_records,
    read_records,
)
from dynagrasp_data.eval.runner import EpisodeRunner, Job, eval_worker, jobs_for, unit_of
from dynagrasp_data.eval.setting import (
    RECORD_FIELDS,
    EvalConfig,
    EvalPlan,
    ResultsMismatchError,
    comparable,
    prepare_eval,
)
from dynagrasp_data.files import writer_lock
from dynagrasp_data.progress import OnEvent, Reporter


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

        entry = check_test_run(identity(plan.setting()), cfg.out, cfg.retest)
    if world > 1:
        check_results(cfg, plan)  # every rank, before any writes: a refusal stops them all alike
    if rank == 0:
        open_results(cfg, plan)
        if entry is not None:
            record_test_run(entry, cfg.out)
    barrier()
    results_file = cfg.out / "episodes.jsonl"
    done = read_records(results_file)
    seen = {(r["arm"], r["task"], r["seed"]) for r in done}
    done += [r for r in part_records(cfg, plan) if (r["arm"], r["task"], r["seed"]) not in seen]  # a killed shard's
    have = {(r["arm"], r["task"], r["seed"]) for r in done}
    mine = {u for i, u in enumerate(units) if i % world == rank}
    jobs = [j for j in all_jobs if (j.arm, j.task, j.seed) not in have and unit_of(j) in mine]
    if jobs and world == 1:
        add_machine(cfg.out / "config.json")
    out_file = results_file
    if world > 1:
        (cfg.out / PARTS).mkdir(exist_ok=True)
        out_file = cfg.out / PARTS / f"rank-{rank}.jsonl"
        if jobs:
            add_machine(cfg.out / PARTS / f"rank-{rank}.json", part=True)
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
            records = merge_parts(cfg, plan)
        barrier()
        records = read_records(results_file)
        done_n = len(records)
        return EvalOutcome(cfg.out, records, json.loads((cfg.out / "summary.json").read_text()),
                           done_n - len(done), time.perf_counter() - t0, stopped)
    outcome = finish(cfg, plan, records, len(done), t0, stopped)
    shutil.rmtree(cfg.out / PARTS, ignore_errors=True)  # a sharded run's parts, now in episodes.jsonl
    return outcome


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


__all__ = ["EvalConfig", "EvalOutcome", "EvalPlan", "Job", "RECORD_FIELDS", "ResultsMismatchError",
           "closed_loop_validation", "comparable", "prepare_eval", "run_eval"]
