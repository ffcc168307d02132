"""``dynagrasp report``: the paper's tables (Markdown + JSON) and plots from one or more eval results directories.

Rates are kept exact (``fractions.Fraction`` of successes over episodes) until they are printed, so the way the
paper computes them is reproduced literally:

* a task's success rate is successes / episodes; a *system's* rate over a set of tasks is the macro average of its
  task rates (the paper's "each value averages 32 tasks"; with the same episodes per task it equals the pooled
  rate); a family's rate is the macro average over the family's tasks;
* Gain = rate(+DynaWM) - rate(base) from the unrounded rates, *then* rounded, so it may differ in the last digit
  from the difference of the two rounded numbers printed beside it;
* Up/Tie/Down counts the tasks whose unrounded rate went up, stayed exactly equal, or went down.

A *system* is what one arm of an evaluation ran: the split (``val``, ``dev`` or ``test``, from its seeds), base
policy, checkpoint kind and hash, latency K, executed actions M, step-limit override, and for the DynaWM arm the DynaWM
variant and checkpoint hash. Systems with the same split, base policy, checkpoint, K, M and step limit form a
*setting*; within a setting the base arm is compared with each DynaWM arm over the tasks both evaluated, and only
where both arms come from one run (one results directory, ``eval --also-base``): arms of two runs may differ in
machine and code, so pairing them is refused unless ``allow_cross_run`` asks for it, and then the row says so. Splits
are never pooled: every table is of one split and names it. Tables, per split:

* Table 1 (main results): per checkpoint kind and base policy, base SR, +DynaWM SR, gain, Up/Tie/Down, for the
  ``full`` DynaWM variant (every DynaWM variant if no ``full`` one was evaluated), with the equal-weight mean over
  the base policies of each checkpoint kind and loop condition (K, M, step limit: a K = 0 and a K = 3 row are never
  averaged; a base arm paired with two DynaWM checkpoints counts once, their rates averaged);
* Table 2 (families): per family, averaged within the family and then over the learned base policies of Table 1
  (a privileged base, ``reactive``, is a labelled control row, averaged only where it is alone), fine vs
  coarse side by side where both exist, one column group per condition where a kind was run under several;
* ablations: per setting, the frozen base and every DynaWM variant evaluated on it, All + per family;
* per task, and success against the first target's drawn speed (binned).
Plots (matplotlib): per-family bars base vs +DynaWM per setting, success rate against target speed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

from dynagrasp_data.files import write_json
from dynagrasp_data.policies import POLICIES, short_hash
from dynagrasp_data.seeds import SPLIT_NAMES, split_of
from dynagrasp_data.sim.tasks.spec import FAMILIES

CKPT_LABEL = {"fine": "Fine-tuned", "coarse": "Coarse-tuned"}
RESULTS_FILE = "episodes.jsonl"


class ResultsError(ValueError):
    """Results that cannot be reported: none found, unreadable, or two files with the same episode."""


# ---------------------------------------------------------------------------------------------- statistics
@dataclass
class TaskStat:
    family: str
    successes: int = 0
    episodes: int = 0

    @property
    def rate(self) -> Fraction:
        return Fraction(self.successes, self.episodes)


def task_stats(records: Iterable[dict]) -> dict[str, TaskStat]:
    out: dict[str, TaskStat] = {}
    for r in records:
        s = out.setdefault(r["task"], TaskStat(r["family"]))
        s.successes += bool(r["success"])
        s.episodes += 1
    return out


def macro(stats: dict[str, TaskStat], tasks: Iterable[str] | None = None) -> Fraction | None:
    """Mean of the task rates over ``tasks`` (default all of ``stats``); None over no task."""
    names = list(stats if tasks is None else tasks)
    return sum((stats[t].rate for t in names), Fraction(0)) / len(names) if names else None


def family_rates(stats: dict[str, TaskStat], tasks: Iterable[str] | None = None) -> dict[str, Fraction]:
    """Macro rate per family (families in the paper's order, those with no task left out)."""
    names = list(stats if tasks is None else tasks)
    out = {}
    for fam in FAMILIES:
        rate = macro(stats, [t for t in names if stats[t].family == fam])
        if rate is not None:
            out[fam] = rate
    return out


def up_tie_down(base: dict[str, TaskStat], new: dict[str, TaskStat], tasks: Iterable[str]) -> tuple[int, int, int]:
    """Tasks whose unrounded rate went up, stayed equal, went down from ``base`` to ``new``."""
    up = tie = down = 0
    for t in tasks:
        a, b = base[t].rate, new[t].rate
        up, tie, down = up + (b > a), tie + (b == a), down + (b < a)
    return up, tie, down


def pct(x: Fraction | None) -> float | None:
    return None if x is None else float(x * 100)


def fmt(x: Fraction | None, sign: bool = False) -> str:
    if x is None:
        return "-"
    return f"{float(x * 100):+.2f}" if sign else f"{float(x * 100):.2f}"


def summarize(records: list[dict]) -> dict:
    """Per task, per family and overall success of one arm's records (unrounded rates, in percent)."""
    stats = task_stats(records)
    return {
        "overall": {
            "success_rate": pct(macro(stats)),
            "pooled_success_rate": pct(Fraction(sum(s.successes for s in stats.values()), len(records))) if records else None,
            "episodes": len(records),
            "successes": sum(s.successes for s in stats.values()),
            "tasks": len(stats),
        },
        "families": {f: pct(r) for f, r in family_rates(stats).items()},
        "tasks": {t: {"family": s.family, "episodes": s.episodes, "successes": s.successes, "success_rate": pct(s.rate)}
                  for t, s in stats.items()},
    }


# ---------------------------------------------------------------------------------------------- systems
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
    from dynagrasp_data.policies import POLICIES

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


#: above this share of a raw base arm's steps with a half-closed gripper command, Table 1 says the gain may be the
#: gripper decision's (DynaWM's arm executes a decision)
PARTIAL_GRIPPER_NOTE = 0.01


def gripper_notes(pairs: list[Pair], labels: Labels) -> list[str]:
    """A note under Table 1 for every pair whose base arm executed in-between gripper commands while DynaWM's arm
    executed a decision: part of the gain can be the decision's, which ``--base-gripper hysteresis`` measures."""
    out = []
    for p in pairs:
        shares = [r["gripper_partial"] for r in p.base.records if r.get("gripper_partial") is not None]
        if p.base.gripper == "raw" and p.new.gripper != "raw" and shares:
            share = sum(shares) / len(shares)
            if share > PARTIAL_GRIPPER_NOTE:
                out += [f"**Note:** the base arm of {labels.setting(p.base.setting)} {p.base.setting.ckpt} "
                        f"commanded a half-closed gripper on {100 * share:.1f} % of its steps, executed as it is, "
                        "while DynaWM's gripper is executed as a decision: part of the gain may be the decision's. "
                        "The control: `dynagrasp eval --base-gripper hysteresis` (reported as \"frozen base + gripper "
                        "decision\").", ""]
    return out


# ---------------------------------------------------------------------------------------------- tables
def _md(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "l" + "r" * (len(header) - 1)
    sep = ["---:" if a == "r" else "---" for a in align]
    return "\n".join("| " + " | ".join(r) + " |" for r in [header, sep, *rows])


@dataclass(frozen=True)
class Labels:
    """How the report names a setting: the policy, its loop settings (K, M, step limit) where those differ between
    systems, and its checkpoint's short hash where two checkpoints of one policy and budget would read the same
    (e.g. a from-scratch and a pretrained-start Diffusion coarse checkpoint)."""

    show_km: bool = False
    hashed: frozenset = frozenset()  # of SettingKey

    @classmethod
    def of(cls, systems: list[System]) -> Labels:
        settings = {s.setting for s in systems}
        show_km = len({(k.latency_steps, k.n_action_steps, k.max_steps) for k in settings}) > 1
        hashes: dict[tuple, set[str]] = {}
        for k in settings:
            hashes.setdefault((k.vla, k.ckpt), set()).add(k.policy_hash)
        return cls(show_km, frozenset(k for k in settings if len(hashes[(k.vla, k.ckpt)]) > 1))

    def setting(self, k: SettingKey, with_hash: bool = True) -> str:
        name = k.vla + (f" `{short_hash(k.policy_hash)}`" if with_hash and k in self.hashed else "")
        if not self.show_km:
            return name
        limit = f", {k.max_steps} steps" if k.max_steps is not None else ""
        return f"{name} (K={k.latency_steps}, M={k.n_action_steps}{limit})"


def _variant_label(p: Pair, pairs: list[Pair]) -> str:
    """The DynaWM of a Table 1 row: its variant, and its run's name and hash where two DynaWM checkpoints of that
    variant are paired with the same base checkpoint, under one condition or two (two trainings of one recipe would
    otherwise print alike), its gripper execution where one checkpoint's arm was run both ways, and whether it waited
    for its frame history (``--wait-history``, always named: the paper's arm regenerates from the first chunk)."""
    twins = [q.new for q in pairs if q.base is p.base and q.new.variant == p.new.variant and q.new is not p.new]
    policy = (p.base.setting.vla, p.base.setting.ckpt, p.base.setting.policy_hash)
    kin = [q.new for q in pairs if (q.base.setting.vla, q.base.setting.ckpt, q.base.setting.policy_hash) == policy
           and q.new.variant == p.new.variant]  # also at another K or M
    label = p.new.variant or "-"
    if any(t.dynawm_hash != p.new.dynawm_hash for t in kin):
        label += f" `{p.new.dynawm_name}` `{short_hash(p.new.dynawm_hash or '', 8)}`"
    if any(t.gripper != p.new.gripper for t in twins):  # one checkpoint, its gripper executed two ways
        label += ", " + gripper_name(p.new.gripper)
    if p.new.wait_history:  # not the paper's arm (it regenerates every chunk): Table 1 says so
        label += ", after its history"
    elif any(t.wait_history for t in twins):  # one checkpoint, with and without waiting
        label += ", from the first chunk"
    return label


def table_main(pairs: list[Pair], labels: Labels) -> tuple[str, list[dict]]:
    show_variant = (len({p.new.variant for p in pairs}) > 1 or any(p.new.variant not in MAIN_VARIANTS for p in pairs)
                    or any(_variant_label(p, pairs) != (p.new.variant or "-") for p in pairs))
    header = ["Checkpoint", "Base policy", *(["DynaWM"] if show_variant else []), "Base SR (%)", "+ DynaWM (%)",
              "Gain (%)", "Up/Tie/Down", "Tasks", "Episodes/task"]
    rows, data = [], []
    for kind in [*CKPT_LABEL, *sorted({p.base.setting.ckpt for p in pairs} - set(CKPT_LABEL))]:
        group = [p for p in pairs if p.base.setting.ckpt == kind]
        for i, p in enumerate(group):
            u, t, d = p.utd
            per_task = sorted({p.n_stats[t_].episodes for t_ in p.tasks} | {p.b_stats[t_].episodes for t_ in p.tasks})
            episodes = str(per_task[0]) if len(per_task) == 1 else f"{per_task[0]}-{per_task[-1]}"
            base_label = labels.setting(p.base.setting) + base_gripper_label(p.base.gripper) \
                + (" (privileged control)" if privileged(p.base.setting) else "")
            rows.append([CKPT_LABEL.get(kind, kind) if i == 0 else "", base_label,
                         *([_variant_label(p, pairs)] if show_variant else []), fmt(p.b_rate), fmt(p.n_rate),
                         fmt(p.gain, sign=True), f"{u}/{t}/{d}", str(len(p.tasks)),
                         episodes + ("" if p.same_seeds else " (seeds differ)")
                         + ("" if p.one_run else " (arms from two runs)")])
            data.append({"ckpt": kind, **_key_json(p.base.setting), "variant": p.new.variant, "dynawm_hash": p.new.dynawm_hash,
                         "dynawm_name": p.new.dynawm_name, "dynawm_gripper": p.new.gripper,
                         "dynawm_wait_history": p.new.wait_history,
                         "base_sr": pct(p.b_rate), "dynawm_sr": pct(p.n_rate), "gain": pct(p.gain), "up": u, "tie": t,
                         "down": d, "tasks": len(p.tasks), "same_seeds": p.same_seeds, "one_run": p.one_run,
                         "split": p.base.setting.split, "base_gripper": p.base.gripper,
                         "control": p.control})
        conditions = list(dict.fromkeys(condition(p.base.setting) for p in group))
        for c in conditions:  # the paper's mean is over base policies under one condition (K, M, step limit)
            mine = [p for p in group if condition(p.base.setting) == c]
            arms = by_base_arm(averaged(mine))
            if len(arms) > 1:  # a base arm with twin DynaWMs counts once
                b = _mean([_mean([p.b_rate for p in arm]) for arm in arms])
                n = _mean([_mean([p.n_rate for p in arm]) for arm in arms])
                name = "**mean**" + (f" ({condition_label(c)})" if len(conditions) > 1 else "")
                rows.append(["", name, *([""] if show_variant else []), fmt(b), fmt(n), fmt(n - b, sign=True), "", "", ""])
                data.append({"ckpt": kind, "vla": "mean", "latency_steps": c[0], "n_action_steps": c[1],
                             "max_steps": c[2], "base_sr": pct(b), "dynawm_sr": pct(n), "gain": pct(n - b)})
    return _md(header, rows, "ll" + ("l" if show_variant else "") + "rrrrrr"), data


def privileged(setting: SettingKey) -> bool:
    """Whether the base reads the simulator's state (a registered policy's ``privileged``): a control row."""
    return setting.vla in POLICIES and POLICIES.get(setting.vla).privileged


def averaged(pairs: list[Pair]) -> list[Pair]:
    """The pairs the means and Table 2 average: the learned bases' (the privileged ones' where there are no others),
    each base setting's pair of the paper's arms, or its gripper control where it has none (a base chosen on
    validation to run with the gripper decision)."""
    pairs = [p for p in pairs if not privileged(p.base.setting)] or pairs
    mains = {p.base.setting for p in pairs if not p.control}
    return [p for p in pairs if not p.control or p.base.setting not in mains]


def table_families(pairs: list[Pair]) -> tuple[str, dict]:
    pairs = averaged(pairs)
    cols = columns(pairs)
    several = {k for k, _ in cols if sum(k2 == k for k2, _ in cols) > 1}  # kinds run under several conditions

    def key(k: str, c: tuple) -> str:  # report.json's key: the kind, with its condition where it has several
        return f"{k} {condition_label(c)}" if k in several else k

    header = ["Family"]
    for k, c in cols:
        header += [f"{CKPT_LABEL.get(k, k)}" + (f" ({condition_label(c)})" if k in several else "") + ": Base",
                   "+ DynaWM", "Gain"]
    rows, data = [], {}
    for fam in FAMILIES:
        row, any_value = [fam.capitalize()], False
        for k, c in cols:
            b, n = [], []  # per base arm (its twin DynaWMs averaged first): the mean is over base policies
            for arm in by_base_arm([p for p in pairs if p.base.setting.ckpt == k and condition(p.base.setting) == c]):
                rates = [(family_rates(p.b_stats, p.tasks), family_rates(p.n_stats, p.tasks)) for p in arm]
                rates = [(fb[fam], fn[fam]) for fb, fn in rates if fam in fb]
                if rates:
                    b.append(_mean([r[0] for r in rates]))
                    n.append(_mean([r[1] for r in rates]))
            if b:
                mb, mn = _mean(b), _mean(n)
                row += [fmt(mb), fmt(mn), fmt(mn - mb, sign=True)]
                data.setdefault(fam, {})[key(k, c)] = {"base_sr": pct(mb), "dynawm_sr": pct(mn),
                                                       "gain": pct(mn - mb), "base_policies": len(b)}
                any_value = True
            else:
                row += ["-", "-", "-"]
        if any_value:
            rows.append(row)
    return _md(header, rows), data


def table_ablation(systems: list[System], setting: SettingKey) -> tuple[str, list[dict]]:
    mine = [s for s in systems if s.setting == setting]
    fams = [f for f in FAMILIES if any(r["family"] == f for s in mine for r in s.records)]
    header = ["Configuration", "All", *[f.capitalize() for f in fams], "Tasks"]
    hashes = {v: {s.dynawm_hash for s in mine if s.arm == "dynawm" and s.variant == v} for v in {s.variant for s in mine}}
    rows, data = [], []
    for s in mine:
        st = s.stats
        fr = family_rates(st)
        label = s.label
        if s.arm == "dynawm" and len(hashes[s.variant]) > 1:  # two checkpoints of one variant: name them
            label += f" `{s.dynawm_name}` `{short_hash(s.dynawm_hash or '', 8)}`"
        rows.append([label, fmt(macro(st)), *[fmt(fr.get(f)) for f in fams], str(len(st))])
        data.append({"system": s.label, "variant": s.variant, "dynawm_hash": s.dynawm_hash, "dynawm_name": s.dynawm_name,
                     "all": pct(macro(st)), "families": {f: pct(v) for f, v in fr.items()}, "tasks": len(st)})
    return _md(header, rows), data


def table_tasks(systems: list[System], setting: SettingKey) -> tuple[str, dict]:
    mine = [s for s in systems if s.setting == setting]
    tasks: dict[str, str] = {}
    for s in mine:
        for t, st in s.stats.items():
            tasks.setdefault(t, st.family)
    from dynagrasp_data.sim.tasks import task_names

    order = {t: i for i, t in enumerate(task_names())}
    names = sorted(tasks, key=lambda t: order.get(t, 999))
    header = ["Task", "Family", *[s.label for s in mine]]
    rows, data = [], {}
    for t in names:
        cells = []
        for s in mine:
            st = s.stats.get(t)
            cells.append("-" if st is None else f"{fmt(st.rate)} ({st.successes}/{st.episodes})")
            if st is not None:
                data.setdefault(t, {})[s.label] = pct(st.rate)
        rows.append([t, tasks[t], *cells])
    return _md(header, rows, "ll" + "r" * len(mine)), data


def speed_bins(records: list[dict], n_bins: int = 6) -> list[float]:
    speeds = [float(r["target_speed"]) for r in records if r.get("target_speed") is not None]
    if not speeds:
        return []
    lo, hi = min(speeds), max(speeds)
    if hi - lo < 1e-9:
        return [lo, hi + 1e-9]
    step = (hi - lo) / n_bins
    return [lo + i * step for i in range(n_bins)] + [hi + 1e-9]


def speed_curve(records: list[dict], edges: list[float]) -> list[dict]:
    """Pooled success per speed bin [edges[i], edges[i+1])."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        rs = [r for r in records if r.get("target_speed") is not None and lo <= float(r["target_speed"]) < hi]
        out.append({"lo": lo, "hi": min(hi, edges[-1]), "episodes": len(rs),
                    "success_rate": pct(Fraction(sum(bool(r["success"]) for r in rs), len(rs))) if rs else None})
    return out


def _key_json(k: SettingKey) -> dict:
    return {"split": k.split, "vla": k.vla, "ckpt": k.ckpt, "policy_hash": k.policy_hash,
            "latency_steps": k.latency_steps, "n_action_steps": k.n_action_steps, "max_steps": k.max_steps}


def _system_name(s: System, labels: Labels) -> str:
    k = s.setting
    return f"{labels.setting(k)} {k.ckpt} {k.split} " + ("base" if s.arm == "base" else f"+DynaWM {s.variant}"
                                               + (" after its history" if s.wait_history else ""))


# ---------------------------------------------------------------------------------------------- plots
def plot_families(systems: list[System], path: Path, labels: Labels) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    settings = list(dict.fromkeys(s.setting for s in systems))
    if not settings:
        return None
    cols = min(2, len(settings))
    rows = -(-len(settings) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 3.6 * rows), squeeze=False)
    for ax, k in zip(axes.flat, settings, strict=False):
        mine = [s for s in systems if s.setting == k]
        fams = [f for f in FAMILIES if any(r["family"] == f for s in mine for r in s.records)]
        x = np.arange(len(fams))
        w = 0.8 / len(mine)
        for i, s in enumerate(mine):
            fr = family_rates(s.stats)
            vals = [pct(fr.get(f)) or 0.0 for f in fams]
            bars = ax.bar(x + (i - (len(mine) - 1) / 2) * w, vals, w, label=s.label)
            ax.bar_label(bars, fmt="%.0f", fontsize=7)
        ax.set_xticks(x, [f.capitalize() for f in fams])
        ax.set_ylim(0, 100)
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"{labels.setting(k)} {k.ckpt}")
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(settings):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_speed(systems: list[System], edges: list[float], path: Path, labels: Labels) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not edges:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    settings = list(dict.fromkeys(s.setting for s in systems))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for s in systems:
        curve = speed_curve(s.records, edges)
        xs = [(c["lo"] + c["hi"]) / 2 for c in curve if c["success_rate"] is not None]
        ys = [c["success_rate"] for c in curve if c["success_rate"] is not None]
        variants = [v.variant for v in systems if v.setting == s.setting and v.arm == "dynawm"]
        marker = "o" if s.arm == "base" else "so^vD"[variants.index(s.variant) % 5]
        ax.plot(xs, ys, marker=marker, linestyle="--" if s.arm == "base" else "-",
                color=colors[settings.index(s.setting) % len(colors)], label=_system_name(s, labels))
    ax.set_xlabel("first target's drawn speed (m/s)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------- the report
@dataclass
class Report:
    markdown: str
    data: dict
    files: list[Path]


def build_report(paths: Iterable[str | Path], out: str | Path | None = None, speed_bins_n: int = 6,
                 plots: bool = True, allow_cross_run: bool = False) -> Report:
    """Tables (and, with ``out``, ``report.md``, ``report.json`` and the PNG plots) from eval results, one set of
    tables per split; ``allow_cross_run`` pairs arms of two runs (marked) instead of refusing them."""
    from dynagrasp_data.eval.ledger import ledger_counts

    paths = list(paths)
    records = load_records(paths)
    systems = group_systems(records)
    pairs = make_pairs(systems, allow_cross_run)
    labels = Labels.of(systems)
    settings = list(dict.fromkeys(s.setting for s in systems))
    splits = list(dict.fromkeys(k.split for k in settings))
    md = ["# DynaGrasp-32 evaluation report", "",
          f"{len(records)} episodes, {len(systems)} systems, from: " + ", ".join(f"`{p}`" for p in paths), "",
          "Success rates in %, the macro average over tasks; gains from unrounded rates; Up/Tie/Down over tasks. "
          "Splits: " + ", ".join(f"{s} ({SPLIT_NAMES.get(s, s)})" for s in splits) + ".", ""]
    data: dict = {"splits": splits, "systems": [], "table1": [], "table2": {}, "ablations": [], "tasks": [],
                  "speed": {}, "test_runs": []}
    for s in systems:
        data["systems"].append({**_key_json(s.setting), "arm": s.arm, "variant": s.variant, "dynawm_hash": s.dynawm_hash,
                                "dynawm_name": s.dynawm_name, "gripper": s.gripper,
                                "wait_history": s.wait_history, **summarize(s.records),
                                "sources": sorted({r["source"] for r in s.records})})
    if "test" in splits:
        md += ["## Test runs per base checkpoint (the test ledger)", ""]
        counts = ledger_counts(sorted({Path(r["source"]) for r in records if r["split"] == "test"}))
        tested = list(dict.fromkeys((k.vla, k.ckpt, k.policy_hash) for k in settings if k.split == "test"))
        rows = []
        for vla, ckpt, h in tested:
            runs = counts.get((vla, ckpt, h))
            rows.append([f"{vla} {ckpt} `{short_hash(h)}`", "-" if runs is None else str(len(runs)),
                         "; ".join(r.reason for r in runs or [] if r.reason) or "-"])
            data["test_runs"].append({"vla": vla, "ckpt": ckpt, "policy_hash": h,
                                      "runs": None if runs is None else len(runs),
                                      "retests": [r.reason for r in runs or [] if r.reason]})
        md += [_md(["Base checkpoint", "Test runs", "Retest reasons"], rows, "lrl"), "",
               "A test run is one setting of the base checkpoint under one loop condition; '-': no ledger was found "
               "beside these results, so the count is unknown.", ""]
    for split in splits:
        name = f"{split} split ({SPLIT_NAMES.get(split, split)} seeds)"
        mine = [p for p in pairs if p.base.setting.split == split]
        if mine:
            t1, rows1 = table_main(mine, labels)
            t2, data["table2"][split] = table_families(mine)
            for r in rows1:
                r.setdefault("split", split)
            data["table1"] += rows1
            md += [f"## Table 1, {name}: success rate, base policy vs + DynaWM", "", t1, "",
                   f"## Table 2, {name}: success rate per family (averaged within the family, then over base "
                   "policies)", "", t2, ""]
            if not all(p.same_seeds for p in mine):
                md += ["**Note:** some pairs were evaluated on different seeds (marked); compare with care.", ""]
            if not all(p.one_run for p in mine):
                md += ["**Note:** some pairs' arms come from two runs (marked, `--allow-cross-run`): they may differ "
                       "in machine and code as well as in DynaWM.", ""]
            md += gripper_notes(mine, labels)
        else:
            md += [f"No setting of the {name} has both a base arm and a DynaWM arm: Tables 1 and 2 need both "
                   "(`dynagrasp eval --dynawm ... --also-base`).", ""]
    md += ["## Ablations: frozen base and DynaWM variants, per setting", ""]
    for k in settings:
        t, d = table_ablation(systems, k)
        h = short_hash(k.policy_hash)
        md += [f"### {labels.setting(k, with_hash=False)}, {k.ckpt} (`{h}`), {k.split} split", "", t, ""]
        data["ablations"].append({**_key_json(k), "rows": d})
    md += ["## Per task", ""]
    for k in settings:
        t, d = table_tasks(systems, k)
        md += [f"### {labels.setting(k)}, {k.ckpt}, {k.split} split", "", t, ""]
        data["tasks"].append({**_key_json(k), "rates": d})
    edges = speed_bins(records, speed_bins_n)
    if edges:
        header = ["System", *[f"{lo:.3f}-{hi:.3f}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)]]
        rows = []
        data["speed"] = {"edges": edges, "systems": []}
        for s in systems:
            curve = speed_curve(s.records, edges)
            rows.append([_system_name(s, labels), *[("-" if c["success_rate"] is None else
                                                      f"{c['success_rate']:.1f} ({c['episodes']})") for c in curve]])
            data["speed"]["systems"].append({"system": _system_name(s, labels), "split": s.setting.split, "bins": curve})
        md += ["## Success against the first target's drawn speed (m/s; episodes in brackets)", "", _md(header, rows), ""]
    files: list[Path] = []
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        if plots:
            for f in (plot_families(systems, out / "family_bars.png", labels),
                      plot_speed(systems, edges, out / "success_vs_speed.png", labels)):
                if f is not None:
                    files.append(f)
                    md += [f"![]({f.name})", ""]
        (out / "report.md").write_text("\n".join(md))
        write_json(out / "report.json", data)
        files[:0] = [out / "report.md", out / "report.json"]
    return Report("\n".join(md), data, files)
