"""The report's tables, as Markdown and as the data of ``report.json``."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

from dynagrasp_data.eval.outcomes import OUTCOMES
from dynagrasp_data.eval.report.stats import (
    CKPT_LABEL,
    family_rates,
    fmt,
    macro,
    pct,
    sign_test,
    up_tie_down,
    won_lost,
)
from dynagrasp_data.eval.report.systems import (
    MAIN_VARIANTS,
    Pair,
    SettingKey,
    System,
    _mean,
    base_gripper_label,
    by_base_arm,
    columns,
    condition,
    condition_label,
    gripper_name,
)
from dynagrasp_data.policies import POLICIES, short_hash
from dynagrasp_data.sim.tasks.spec import FAMILIES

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
              "Gain (%)", "Up/Tie/Down", "Won/Lost (p)", "Tasks", "Episodes/task"]
    rows, data = [], []
    for kind in _kinds(pairs):
        group = [p for p in pairs if p.base.setting.ckpt == kind]
        for i, p in enumerate(group):
            u, t, d = p.utd
            episodes = episodes_label({p.n_stats[t_].episodes for t_ in p.tasks} | {p.b_stats[t_].episodes for t_ in p.tasks})
            rows.append([CKPT_LABEL.get(kind, kind) if i == 0 else "", _base_label(p, labels),
                         *([_variant_label(p, pairs)] if show_variant else []), fmt(p.b_rate), fmt(p.n_rate),
                         fmt(p.gain, sign=True), f"{u}/{t}/{d}", f"{p.won}/{p.lost} ({p_value(p.sign_p)})",
                         str(len(p.tasks)),
                         episodes + ("" if p.same_seeds else " (seeds differ)")
                         + ("" if p.one_run else " (arms from two runs)")])
            data.append({"ckpt": kind, **_key_json(p.base.setting), "variant": p.new.variant, "dynawm_hash": p.new.dynawm_hash,
                         "dynawm_name": p.new.dynawm_name, "dynawm_gripper": p.new.gripper,
                         "dynawm_wait_history": p.new.wait_history,
                         "base_sr": pct(p.b_rate), "dynawm_sr": pct(p.n_rate), "gain": pct(p.gain), "up": u, "tie": t,
                         "down": d, "won": p.won, "lost": p.lost, "sign_p": p.sign_p,
                         "tasks": len(p.tasks), "same_seeds": p.same_seeds, "one_run": p.one_run,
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
                rows.append(["", name, *([""] if show_variant else []), fmt(b), fmt(n), fmt(n - b, sign=True), "", "", "", ""])
                data.append({"ckpt": kind, "vla": "mean", "latency_steps": c[0], "n_action_steps": c[1],
                             "max_steps": c[2], "base_sr": pct(b), "dynawm_sr": pct(n), "gain": pct(n - b)})
    return _md(header, rows, "ll" + ("l" if show_variant else "") + "rrrrrrr"), data


def _kinds(pairs: list[Pair]) -> list[str]:
    """The checkpoint kinds of ``pairs`` in the tables' order: fine, coarse, then any other."""
    return [*CKPT_LABEL, *sorted({p.base.setting.ckpt for p in pairs} - set(CKPT_LABEL))]


def _base_label(p: Pair, labels: Labels) -> str:
    """A Table 1 row's base policy: its setting, gripper execution and, for a privileged base, that it is a control."""
    return (labels.setting(p.base.setting) + base_gripper_label(p.base.gripper)
            + (" (privileged control)" if privileged(p.base.setting) else ""))


def table_rows_by_family(pairs: list[Pair], labels: Labels) -> tuple[str, list[dict]]:
    """Each Table 1 row split by family: base and + DynaWM rates, gain, Up/Tie/Down over the family's tasks and the
    family's paired episodes won and lost, then how many families went down (the row's gain is a mean that can
    hide one family's loss; Table 2 averages over base policies and so cannot show it)."""
    show_variant = len({_variant_label(p, pairs) for p in pairs}) > 1
    header = ["Checkpoint", "Base policy", *(["DynaWM"] if show_variant else []), "Family", "Base SR (%)",
              "+ DynaWM (%)", "Gain (%)", "Up/Tie/Down", "Won/Lost (p)", "Tasks"]
    rows, data = [], []
    for kind in _kinds(pairs):
        for p in (q for q in pairs if q.base.setting.ckpt == kind):
            head = [CKPT_LABEL.get(kind, kind), _base_label(p, labels), *([_variant_label(p, pairs)] if show_variant else [])]
            fams, down = {}, 0
            for fam in FAMILIES:
                tasks = [t for t in p.tasks if p.b_stats[t].family == fam]
                if not tasks:
                    continue
                b, n = macro(p.b_stats, tasks), macro(p.n_stats, tasks)
                u, t, d = up_tie_down(p.b_stats, p.n_stats, tasks)
                won, lost = won_lost(p.base.records, p.new.records, tasks)
                sign_p = sign_test(won, lost)
                down += n < b
                rows.append([*head, fam.capitalize(), fmt(b), fmt(n), fmt(n - b, sign=True), f"{u}/{t}/{d}",
                             f"{won}/{lost} ({p_value(sign_p)})", str(len(tasks))])
                head = [""] * len(head)
                fams[fam] = {"base_sr": pct(b), "dynawm_sr": pct(n), "gain": pct(n - b), "up": u, "tie": t, "down": d,
                             "won": won, "lost": lost, "sign_p": sign_p, "tasks": len(tasks)}
            rows.append([*head, "**families down**", "", "", f"{down} of {len(fams)}", "", "", ""])
            data.append({"ckpt": kind, **_key_json(p.base.setting), "variant": p.new.variant,
                         "dynawm_hash": p.new.dynawm_hash, "dynawm_wait_history": p.new.wait_history,
                         "base_gripper": p.base.gripper, "control": p.control, "families": fams,
                         "families_down": down})
    return _md(header, rows, "ll" + ("l" if show_variant else "") + "lrrrrrr"), data


def episodes_label(per_task: set[int]) -> str:
    """Episodes per task as a table prints them: one count, or the range where tasks differ."""
    lo, hi = min(per_task), max(per_task)
    return str(lo) if lo == hi else f"{lo}-{hi}"


def p_value(p: float) -> str:
    """A sign test's p as the tables print it: two significant digits, small ones in exponent form."""
    return f"p = {p:.2g}" if p >= 1e-3 else f"p = {p:.1e}"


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


def is_ceiling(s: System) -> bool:
    """A base arm of the benchmark's ceiling (a registered policy's ``ceiling``: the scripted expert)."""
    return s.arm == "base" and s.setting.vla in POLICIES and POLICIES.get(s.setting.vla).ceiling


def ceiling_line(ceilings: list[System], labels: Labels) -> tuple[list[str], list[dict]]:
    """The sentence under Table 1 for each ceiling run of the split: its rate over its tasks, with its episodes."""
    lines, data = [], []
    for s in ceilings:
        st = s.stats
        episodes = episodes_label({x.episodes for x in st.values()})
        lines += [f"**Ceiling:** {labels.setting(s.setting)}, the scripted expert that collected the demonstrations "
                  f"(privileged), succeeds on {fmt(macro(st))} % over {len(st)} tasks ({episodes} "
                  f"episode{'' if episodes == '1' else 's'} a task); "
                  "its families are Table 2's last column.", ""]
        data.append({**_key_json(s.setting), "success_rate": pct(macro(st)), "tasks": len(st),
                     "episodes": sum(x.episodes for x in st.values()),
                     "families": {f: pct(v) for f, v in family_rates(st).items()}})
    return lines, data


def table_families(pairs: list[Pair], ceilings: list[System] = ()) -> tuple[str, dict]:
    """Per family: each column group's base and + DynaWM rates and gain, then each ceiling run's rate (the
    scripted expert: what a perfect base would reach on these seeds)."""
    pairs = averaged(pairs)
    cols = columns(pairs)
    several = {k for k, _ in cols if sum(k2 == k for k2, _ in cols) > 1}  # kinds run under several conditions

    def key(k: str, c: tuple) -> str:  # report.json's key: the kind, with its condition where it has several
        return f"{k} {condition_label(c)}" if k in several else k

    header = ["Family"]
    for k, c in cols:
        header += [f"{CKPT_LABEL.get(k, k)}" + (f" ({condition_label(c)})" if k in several else "") + ": Base",
                   "+ DynaWM", "Gain"]
    ceiling_rates = [family_rates(c.stats) for c in ceilings]
    several_ceilings = len({condition(c.setting) for c in ceilings}) > 1
    header += ["Expert (ceiling)" + (f" ({condition_label(condition(c.setting))})" if several_ceilings else "")
               for c in ceilings]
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
        for c, rates in zip(ceilings, ceiling_rates, strict=True):
            row.append(fmt(rates.get(fam)))
            if fam in rates:
                name = "expert" + (f" {condition_label(condition(c.setting))}" if several_ceilings else "")
                data.setdefault(fam, {})[name] = {"ceiling_sr": pct(rates[fam])}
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


def table_outcomes(system: System) -> tuple[str, dict] | None:
    """How one arm's episodes ended, per family (:mod:`dynagrasp_data.eval.outcomes`): episodes per outcome, the
    outcomes that occurred as columns; None where its records carry no outcome (written before they did)."""
    records = [r for r in system.records if r.get("outcome")]
    if not records:
        return None
    seen = {r["outcome"] for r in records}
    cols = [o for o in OUTCOMES if o in seen] + sorted(seen - set(OUTCOMES))
    rows, data = [], {}
    for fam in [*FAMILIES, "all"]:
        mine = [r for r in records if fam == "all" or r["family"] == fam]
        if not mine:
            continue
        counts = {o: sum(r["outcome"] == o for r in mine) for o in cols}
        rows.append([fam.capitalize() if fam != "all" else "**all**", str(len(mine)), *[str(counts[o]) for o in cols]])
        data[fam] = {"episodes": len(mine), **counts}
    return _md(["Family", "Episodes", *cols], rows), data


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
