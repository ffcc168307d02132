"""A results directory of ``dynagrasp eval``: opened for one setting only, its records read back, the machines that
ran them listed, a sharded run's parts, and the summary over its records."""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from dynagrasp_data import __version__
from dynagrasp_data.eval.runner import jobs_for
from dynagrasp_data.eval.setting import EvalConfig, EvalPlan, ResultsMismatchError
from dynagrasp_data.files import write_json
from dynagrasp_data.seeds import SEED_RANGES, split_of
from dynagrasp_data.settings import setting_diff

PARTS = "parts"  # out/parts/rank-<r>.jsonl: the episodes of rank r of a sharded run, merged at its end

#: the record fields that must agree with the setting for a part's episode to be merged (the rest vary per episode)
PART_KEYS = ("split", "vla", "ckpt", "policy_hash", "latency_steps", "n_action_steps", "max_steps")


def read_records(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a crash: that episode runs again
            continue
    return out

def identity(setting: dict, seed_start: int | None = None) -> dict:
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

def check_results(cfg: EvalConfig, plan: EvalPlan) -> None:
    """:class:`ResultsMismatchError` where ``out`` holds another setting's results (and ``overwrite`` is off); reads
    only."""
    cfg_file = cfg.out / "config.json"
    if cfg.overwrite or not cfg_file.is_file():
        return
    old = json.loads(cfg_file.read_text())
    diff = setting_diff(identity(old["setting"], old.get("seed_start")), identity(plan.setting()))
    if diff:
        raise ResultsMismatchError(f"{cfg.out} holds results of another setting ({', '.join(diff)}); pass --overwrite "
                                   "or another --out")

def open_results(cfg: EvalConfig, plan: EvalPlan) -> list[dict]:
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
        there, now = identity(old["setting"], old.get("seed_start")), identity(plan.setting())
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
        write_json(cfg_file, {**meta, "updated": utc_now()})
    return read_records(out / "episodes.jsonl")

def add_machine(cfg_file: Path, part: bool = False) -> None:
    """List this machine in ``config.json``'s ``machines`` (once) before it runs episodes there: a row resumed on
    another CPU or torch holds episodes of both (their floating point may differ; :func:`~dynagrasp_data.devices.machine`).
    ``part``: a rank's own file beside its part (merged into ``config.json`` at the end)."""
    from dynagrasp_data.devices import machine

    config = json.loads(cfg_file.read_text()) if not part or cfg_file.is_file() else {}
    here = machine()
    if here not in config.setdefault("machines", []):
        config["machines"].append(here)
        write_json(cfg_file, config)

def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")

def summarize_results(plan: EvalPlan, records: list[dict], config: dict) -> dict:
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

def part_records(cfg: EvalConfig, plan: EvalPlan) -> list[dict]:
    """The episodes in the parts of a sharded run not yet merged; a part's episode of another setting is refused."""
    want = {"split": plan.split, "vla": plan.base.vla, "ckpt": plan.base.ckpt, "policy_hash": plan.base.hash,
            "latency_steps": plan.loop.latency_steps, "n_action_steps": plan.loop.n_action_steps,
            "max_steps": plan.max_steps}
    out = []
    for part in sorted((cfg.out / PARTS).glob("rank-*.jsonl")):
        for r in read_records(part):
            diff = setting_diff({k: r.get(k) for k in PART_KEYS}, want)
            if r.get("arm") == "dynawm" and plan.dynawm is not None and r.get("dynawm_hash") != plan.dynawm.hash:
                diff.append(f"dynawm_hash: there {r.get('dynawm_hash')!r}, now {plan.dynawm.hash!r}")
            if diff:
                raise ResultsMismatchError(f"{part} holds episodes of another setting ({', '.join(diff)}); remove "
                                           f"{cfg.out / PARTS} or pass --overwrite")
            out.append(r)
    return out


@dataclass
class EvalOutcome:
    out: Path
    records: list[dict]  # every record in the results directory, in job order
    summary: dict
    ran: int  # episodes run by this call
    seconds: float
    stopped: bool = False

def finish(cfg: EvalConfig, plan: EvalPlan, records: list[dict], before: int, t0: float, stopped: bool) -> EvalOutcome:
    """Write ``episodes.jsonl`` in job order and ``summary.json`` over ``records``."""
    results_file = cfg.out / "episodes.jsonl"
    order = {(j.arm, j.task, j.seed): j.index for j in jobs_for(cfg)}
    records.sort(key=lambda r: (order.get((r["arm"], r["task"], r["seed"]), len(order)), r["task"], r["seed"], r["arm"]))
    tmp = results_file.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    tmp.replace(results_file)
    config = json.loads((cfg.out / "config.json").read_text())
    if len(records) > before:  # the results changed: stamp when
        config["updated"] = utc_now()
        write_json(cfg.out / "config.json", config)
    summary = summarize_results(plan, records, config)
    write_json(cfg.out / "summary.json", summary)
    return EvalOutcome(cfg.out, records, summary, len(records) - before, time.perf_counter() - t0, stopped)

def merge_parts(cfg: EvalConfig, plan: EvalPlan) -> list[dict]:
    """Rank 0, once every rank is done: the parts' episodes and machines into the results directory, the parts
    removed (records written first, so a kill in between loses nothing: the parts are read again)."""
    done = read_records(cfg.out / "episodes.jsonl")
    seen = {(r["arm"], r["task"], r["seed"]) for r in done}
    records = list(done)
    for r in part_records(cfg, plan):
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
    finish(cfg, plan, records, len(done), time.perf_counter(), False)
    shutil.rmtree(cfg.out / PARTS, ignore_errors=True)
    return records
