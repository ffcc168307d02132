"""``dynagrasp report``: the paper's tables (Markdown + JSON) and plots from one or more eval results directories.

Rates are kept exact (``fractions.Fraction`` of successes over episodes) until they are printed, so the way the
paper computes them is reproduced literally:

* a task's success rate is successes / episodes; a *system's* rate over a set of tasks is the macro average of its
  task rates (the paper's "each value averages 32 tasks"; with the same episodes per task it equals the pooled
  rate); a family's rate is the macro average over the family's tasks;
* Gain = rate(+DynaWM) - rate(base) from the unrounded rates, *then* rounded, so it may differ in the last digit
  from the difference of the two rounded numbers printed beside it;
* Up/Tie/Down counts the tasks whose unrounded rate went up, stayed exactly equal, or went down;
* Won/Lost counts the episodes, paired by (task, seed), that only the DynaWM arm / only the base arm succeeds on,
  with the two-sided exact sign test on them (its p).

A *system* is what one arm of an evaluation ran: the split (``val``, ``dev`` or ``test``, from its seeds), base
policy, checkpoint kind and hash, latency K, executed actions M, step-limit override, and for the DynaWM arm the DynaWM
variant and checkpoint hash. Systems with the same split, base policy, checkpoint, K, M and step limit form a
*setting*; within a setting the base arm is compared with each DynaWM arm over the tasks both evaluated, and only
where both arms come from one run (one results directory, ``eval --also-base``): arms of two runs may differ in
machine and code, so pairing them is refused unless ``allow_cross_run`` asks for it, and then the row says so. Splits
are never pooled: every table is of one split and names it. Tables, per split:

* Table 1 (main results): per checkpoint kind and base policy, base SR, +DynaWM SR, gain, Up/Tie/Down, Won/Lost, for the
  ``full`` DynaWM variant (every DynaWM variant if no ``full`` one was evaluated), with the equal-weight mean over
  the base policies of each checkpoint kind and loop condition (K, M, step limit: a K = 0 and a K = 3 row are never
  averaged; a base arm paired with two DynaWM checkpoints counts once, their rates averaged);
* Table 2 (families): per family, averaged within the family and then over the learned base policies of Table 1
  (a privileged base, ``reactive``, is a labelled control row, averaged only where it is alone), fine vs
  coarse side by side where both exist, one column group per condition where a kind was run under several, and
  the ceiling (``--vla expert`` run on the same split: the scripted expert that collected the demonstrations) as
  the last column, stated under Table 1 too;
* Table 1 per family (after Table 2): each Table 1 row split by family (rates, gain, Up/Tie/Down over the family's tasks, the
  family's Won/Lost) and the number of families that went down;
* ablations: per setting, the frozen base and every DynaWM variant evaluated on it, All + per family;
* per task; how each arm's episodes ended, per family (the outcome every record carries); and success against the
  first target's drawn speed (binned).
Plots (matplotlib): per-family bars base vs +DynaWM per setting, success rate against target speed.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from dynagrasp_data.eval.outcomes import REACH_M
from dynagrasp_data.eval.report.plots import (  # noqa: F401
    plot_families,
    plot_speed,
)
from dynagrasp_data.eval.report.stats import (  # noqa: F401
    CKPT_LABEL,
    RESULTS_FILE,
    ResultsError,
    TaskStat,
    family_rates,
    fmt,
    macro,
    pct,
    sign_test,
    summarize,
    task_stats,
    up_tie_down,
    won_lost,
)
from dynagrasp_data.eval.report.systems import (  # noqa: F401
    GRIPPER_NAMES,
    MAIN_VARIANTS,
    SPLIT_ORDER,
    Pair,
    SettingKey,
    System,
    _mean,
    _pairs,
    _setting,
    _setting_grippers,
    _system_key,
    _vla_order,
    base_gripper_label,
    by_base_arm,
    columns,
    condition,
    condition_label,
    gripper_name,
    group_systems,
    load_records,
    make_pairs,
)
from dynagrasp_data.eval.report.tables import (  # noqa: F401
    PARTIAL_GRIPPER_NOTE,
    Labels,
    _key_json,
    _md,
    _system_name,
    _variant_label,
    averaged,
    ceiling_line,
    gripper_notes,
    is_ceiling,
    privileged,
    speed_bins,
    speed_curve,
    table_ablation,
    table_families,
    table_main,
    table_outcomes,
    table_rows_by_family,
    table_tasks,
)
from dynagrasp_data.files import write_json
from dynagrasp_data.policies import short_hash
from dynagrasp_data.seeds import SPLIT_NAMES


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
                  "speed": {}, "test_runs": [], "ceiling": {}, "outcomes": [], "table1_families": {}}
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
            ceilings = [s for s in systems if is_ceiling(s) and s.setting.split == split]
            t1, rows1 = table_main(mine, labels)
            t2, data["table2"][split] = table_families(mine, ceilings)
            ceiling_md, data["ceiling"][split] = ceiling_line(ceilings, labels)
            for r in rows1:
                r.setdefault("split", split)
            data["table1"] += rows1
            t1f, data["table1_families"][split] = table_rows_by_family(mine, labels)
            md += [f"## Table 1, {name}: success rate, base policy vs + DynaWM", "", t1, "", *ceiling_md,
                   f"## Table 2, {name}: success rate per family (averaged within the family, then over base "
                   "policies)", "", t2, "",
                   f"## Table 1 per family, {name}: each row's families, with their Up/Tie/Down and paired "
                   "episodes", "", t1f, ""]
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
    outcomes = [(s, table_outcomes(s)) for s in systems]
    if any(t is not None for _, t in outcomes):
        md += ["## How the episodes ended (outcomes per family)", "",
               "The furthest stage each episode's goal reached (`dynagrasp_data/eval/outcomes.py`): knocked off = "
               f"reached, pushed off the table, never held; never reached = the end-effector never within "
               f"{100 * REACH_M:.0f} cm of it and the robot never touching it.",
               ""]
        for s, t in outcomes:
            if t is not None:
                md += [f"### {_system_name(s, labels)}", "", t[0], ""]
                data["outcomes"].append({"system": _system_name(s, labels), **_key_json(s.setting), "arm": s.arm,
                                         "families": t[1]})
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
