"""What the report compares: results read back, grouped into systems (one arm of one setting) and paired into
Table 1's rows."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

from dynagrasp_data.eval.report.stats import (
    CKPT_LABEL,
    RESULTS_FILE,
    ResultsError,
    TaskStat,
    macro,
    sign_test,
    task_stats,
    up_tie_down,
    won_lost,
)
from dynagrasp_data.policies import POLICIES
from dynagrasp_data.seeds import split_of


@dataclass(frozen=True)
class SettingKey:
    vla: str
    ckpt: str
    policy_hash: str
    latency_steps: int
    n_action_steps: int
    max_steps: int | None = None  # a step-limit override (None: every task's own)
    split: str = "dev"  # the seeds' split: "val" | "dev" | "test"


#: the order in which the report shows splits: final numbers first
SPLIT_ORDER = ("test", "dev", "val", "collect")


@dataclass
class System:
    setting: SettingKey
    arm: str  # "base" | "dynawm"
    variant: str | None
    dynawm_hash: str | None
    dynawm_name: str | None
    gripper: str = "raw"  # how the arm's gripper commands were executed: "raw" | "hysteresis" (a decision)
    wait_history: bool = False  # DynaWM regenerated only once its frame history was real (the base's chunks before)
    records: list[dict] = field(default_factory=list)

    @property
    def stats(self) -> dict[str, TaskStat]:
        return task_stats(self.records)

    @property
    def label(self) -> str:
        if self.arm == "base":
            return "frozen base" + base_gripper_label(self.gripper)
        return (f"+ DynaWM ({self.variant}" + ("" if self.gripper == "hysteresis" else ", " + gripper_name(self.gripper))
                + (", after its history" if self.wait_history else "") + ")")

    @property
    def main(self) -> bool:
        """The paper's arms: the base as its policy commands it, DynaWM with its default gripper decision, regenerating
        every chunk (one that waited for its history is an ablation)."""
        return not self.wait_history and self.gripper == ("raw" if self.arm == "base" else "hysteresis")


#: how an arm's gripper commands were executed (eval/loop.py's GRIPPER_MODES), as the tables name it
GRIPPER_NAMES = {"raw": "raw gripper", "hysteresis": "gripper decision", "release": "gripper decision + planned release"}


def gripper_name(mode: str) -> str:
    return GRIPPER_NAMES.get(mode, f"gripper {mode}")


def base_gripper_label(mode: str) -> str:
    """What a base arm's label adds: nothing for the paper's raw base, else how its gripper was executed."""
    return "" if mode == "raw" else " + " + gripper_name(mode)


def load_records(paths: Iterable[str | Path]) -> list[dict]:
    """Every episode record under ``paths``: a results directory (holding ``episodes.jsonl``), a folder of them
    (searched recursively) or an ``episodes.jsonl`` file. The same episode of the same system twice is an error."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_file():
            files.append(p)
        elif (p / RESULTS_FILE).is_file():
            files.append(p / RESULTS_FILE)
        elif p.is_dir():
            files += sorted(p.rglob(RESULTS_FILE))
        else:
            raise ResultsError(f"--results {p} does not exist")
    if not files:
        raise ResultsError(f"no {RESULTS_FILE} under {', '.join(map(str, paths))}; run `dynagrasp eval` first")
    records, seen = [], {}
    for f in dict.fromkeys(files):
        grippers = _setting_grippers(f.parent)
        try:
            text = f.read_text()
        except UnicodeDecodeError:
            raise ResultsError(f"{f} is not a results file (not text: episodes.jsonl holds one JSON line per "
                               "episode)") from None
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                raise ResultsError(f"{f}:{n} is not a JSON line") from None
            missing = {"task", "family", "seed", "success", "arm", "vla", "ckpt"} - set(r)
            if missing:
                raise ResultsError(f"{f}:{n} lacks {sorted(missing)}")
            if r.get("gripper") is None:
                r["gripper"] = grippers[r["arm"] == "dynawm"]
            try:
                split = split_of(r["seed"])
            except (ValueError, TypeError):
                raise ResultsError(f"{f}:{n} has seed {r['seed']!r}, in no seed range") from None
            if r.setdefault("split", split) != split:
                raise ResultsError(f"{f}:{n} says split {r['split']!r} but its seed {r['seed']} is of {split!r}")
            key = (*_system_key(r), r["task"], r["seed"])
            if key in seen:
                raise ResultsError(f"{r['task']} seed {r['seed']} of the same system is in both {seen[key]} and {f}")
            seen[key] = f
            records.append({**r, "source": str(f.parent)})
    if not records:
        raise ResultsError(f"no episodes in {', '.join(map(str, dict.fromkeys(files)))} (empty results); "
                           "run `dynagrasp eval` first")
    return records


def _setting_grippers(results_dir: Path) -> tuple[str, str]:
    """The (base arm, DynaWM arm) gripper execution of records written before they carried it: from the results
    directory's setting where it says, else the defaults of the time (the raw base, DynaWM's decision)."""
    try:
        setting = json.loads((results_dir / "config.json").read_text())["setting"]
    except (OSError, ValueError, KeyError, TypeError):
        setting = {}
    dyn = setting.get("dynawm") if isinstance(setting.get("dynawm"), dict) else {}
    return setting.get("base_gripper", "raw"), dyn.get("gripper", "hysteresis")


def _setting(r: dict) -> SettingKey:
    return SettingKey(r["vla"], r["ckpt"], r.get("policy_hash", ""), int(r.get("latency_steps", 0)),
                      int(r.get("n_action_steps", 0)), r.get("max_steps"), r.get("split") or split_of(r["seed"]))


def _system_key(r: dict) -> tuple:
    dyn = r["arm"] == "dynawm"
    return (_setting(r), r["arm"], r.get("dynawm_variant") if dyn else None, r.get("dynawm_hash") if dyn else None,
            r.get("gripper", "hysteresis" if dyn else "raw"), bool(r.get("wait_history")) if dyn else False)


def group_systems(records: list[dict]) -> list[System]:
    systems: dict[tuple, System] = {}
    for r in records:
        k = _system_key(r)
        if k not in systems:
            systems[k] = System(k[0], k[1], k[2], k[3], r.get("dynawm_name") if k[1] == "dynawm" else None, k[4], k[5])
        systems[k].records.append(r)
    order = {n: i for i, n in enumerate(_vla_order())}
    return sorted(systems.values(), key=lambda s: (
        SPLIT_ORDER.index(s.setting.split) if s.setting.split in SPLIT_ORDER else 9,
        list(CKPT_LABEL).index(s.setting.ckpt) if s.setting.ckpt in CKPT_LABEL else 9, order.get(s.setting.vla, 99),
        s.setting.vla, s.setting.latency_steps, s.setting.n_action_steps, s.arm != "base", s.variant not in MAIN_VARIANTS,
        not s.main, s.variant or "", s.dynawm_hash or ""))


#: Variants reported as "the" DynaWM of a setting (the rest are ablations): the default, the previous default and
#: the paper's.
MAIN_VARIANTS = ("direct-start", "residual", "full")


def _vla_order() -> list[str]:

    return POLICIES.names()


@dataclass
class Pair:
    """The base arm and one DynaWM arm of a setting, compared over the tasks both evaluated."""

    base: System
    new: System
    @property
    def control(self) -> bool:
        """The base run with DynaWM's gripper decision, not as its policy commands it: a control row of Table 1,
        left out of its means and of Table 2 wherever a pair of the paper's arms is there to average."""
        return not self.base.main

    def __post_init__(self) -> None:
        b, n = self.base.stats, self.new.stats
        self.tasks = [t for t in b if t in n]
        self.b_stats, self.n_stats = b, n
        self.b_rate, self.n_rate = macro(b, self.tasks), macro(n, self.tasks)
        self.gain = None if self.b_rate is None else self.n_rate - self.b_rate
        self.utd = up_tie_down(b, n, self.tasks)
        #: episodes paired by (task, seed) that only DynaWM's arm / only the base arm succeeds on, and their sign test
        self.won, self.lost = won_lost(self.base.records, self.new.records, self.tasks)
        self.sign_p = sign_test(self.won, self.lost)
        bs = {(r["task"], r["seed"]): r["source"] for r in self.base.records if r["task"] in self.tasks}
        ns = {(r["task"], r["seed"]): r["source"] for r in self.new.records if r["task"] in self.tasks}
        self.same_seeds = set(bs) == set(ns)
        #: both arms of every paired episode from one results directory (one ``eval --also-base`` run)
        common = bs.keys() & ns.keys()
        self.one_run = bool(common) and all(bs[k] == ns[k] for k in common)
        self.sources = sorted(set(bs.values()) | set(ns.values()))


def make_pairs(systems: list[System], allow_cross_run: bool = False) -> list[Pair]:
    """The Table 1 pairs: per setting, its base arm and its main DynaWM arms (and the gripper controls), each pair
    from one run unless ``allow_cross_run`` (:class:`ResultsError` naming the two runs otherwise)."""
    pairs = _pairs(systems)
    # a gripper control's base arm is a run of its own by nature (eval --base-gripper ...): marked, never refused
    crossed = [p for p in pairs if not p.one_run and not p.control]
    if crossed and not allow_cross_run:
        p = crossed[0]
        raise ResultsError(f"the base arm and the DynaWM arm of {p.base.setting.vla} {p.base.setting.ckpt} "
                           f"({p.base.setting.split} split, K={p.base.setting.latency_steps}) come from two runs "
                           f"({', '.join(p.sources)}): a row's arms come from one `dynagrasp eval --also-base` run; "
                           "report them from one run, or pass --allow-cross-run to pair them anyway (the row is marked)")
    return pairs


def _pairs(systems: list[System]) -> list[Pair]:
    bases: dict[SettingKey, System] = {}
    for s in sorted((s for s in systems if s.arm == "base"), key=lambda s: not s.main):
        bases.setdefault(s.setting, s)  # the base as its policy commands it where it was run, else the control
    new = [s for s in systems if s.arm == "dynawm" and s.setting in bases]
    main = []  # per setting (one checkpoint's may be all ablations, another's a main run): none left out
    for key in dict.fromkeys(s.setting for s in new):
        mine = [s for s in new if s.setting == key]
        main += ([s for s in mine if s.variant in MAIN_VARIANTS and s.main]
                 or [s for s in mine if s.variant in MAIN_VARIANTS] or mine)
    pairs = [p for p in (Pair(bases[s.setting], s) for s in main) if p.tasks]
    # the gripper control: where the base was also run with DynaWM's gripper execution, that comparison too
    controls = [Pair(b, p.new) for p in pairs for b in systems
                if b.arm == "base" and b is not p.base and b.setting == p.base.setting and b.gripper == p.new.gripper]
    return pairs + [p for p in controls if p.tasks]


def by_base_arm(pairs: list[Pair]) -> list[list[Pair]]:
    """The pairs grouped by their base arm, in order: one group per base policy run (two DynaWM checkpoints
    evaluated against one base arm are one group)."""
    groups: dict[int, list[Pair]] = {}
    for p in pairs:
        groups.setdefault(id(p.base), []).append(p)
    return list(groups.values())


def _mean(xs: list[Fraction]) -> Fraction:
    return sum(xs, Fraction(0)) / len(xs)


def condition(k: SettingKey) -> tuple[int, int, int | None]:
    """The loop a setting ran: latency K, executed actions M, step-limit override. The paper's means are over base
    policies under one condition: a K = 0 and a K = 3 row of one policy are two conditions, never averaged."""
    return k.latency_steps, k.n_action_steps, k.max_steps


def condition_label(c: tuple[int, int, int | None]) -> str:
    k, m, limit = c
    return f"K={k}, M={m}" + (f", {limit} steps" if limit is not None else "")


def columns(pairs: list[Pair]) -> list[tuple[str, tuple]]:
    """Table 2's column groups, in order: one per checkpoint kind, or one per kind and condition where a kind was
    run under several (fine at K = 0 and at K = 3 are two columns, not one mean)."""
    kinds = [k for k in [*CKPT_LABEL, *sorted({p.base.setting.ckpt for p in pairs} - set(CKPT_LABEL))]
             if any(p.base.setting.ckpt == k for p in pairs)]
    return [(k, c) for k in kinds for c in sorted({condition(p.base.setting) for p in pairs if p.base.setting.ckpt == k},
                                                  key=lambda c: (c[0], c[1], c[2] is not None, c[2] or 0))]
