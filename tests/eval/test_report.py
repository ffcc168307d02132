"""Report arithmetic on hand-made result files: unrounded gains, Up/Tie/Down, families, ablations, speed bins."""

import json
from fractions import Fraction
from functools import partial

import pytest

from dynagrasp_data.eval.report import (
    ResultsError,
    TaskStat,
    fmt,
    macro,
    up_tie_down,
)
from dynagrasp_data.eval.report import build_report as build_one_run_report

#: the table arithmetic below pairs arms written to separate results directories; the refusal to pair two runs by
#: default is tested on its own (test_arms_of_two_runs_are_paired_only_when_asked_and_then_marked)
build_report = partial(build_one_run_report, allow_cross_run=True)


def rec(task, family, seed, success, arm="base", vla="act", ckpt="coarse", variant=None, speed=0.1, dyn_hash=None, **kw):
    r = {"task": task, "family": family, "seed": seed, "success": success, "arm": arm, "vla": vla, "ckpt": ckpt,
         "policy_hash": f"{vla}-{ckpt}-hash", "latency_steps": 0, "n_action_steps": 5, "target_speed": speed,
         "dynawm_variant": variant, "dynawm_hash": dyn_hash or (f"h-{variant}" if variant else None),
         "dynawm_name": f"run-{variant}" if variant else None, "steps": 10}
    r.update(kw)
    return r


def episodes(task, family, successes, n, **kw):
    return [rec(task, family, 1_000_000 + i, i < successes, **kw) for i in range(n)]


def write(d, records):
    d.mkdir(parents=True, exist_ok=True)
    (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return d


def pair_results(tmp_path, vla="act", ckpt="coarse"):
    """base: base-1 1/3, objects-1 1/2; +DynaWM: base-1 2/3, objects-1 1/2 (same seeds)."""
    base = episodes("base-1", "base", 1, 3, vla=vla, ckpt=ckpt) + episodes("objects-1", "objects", 1, 2, vla=vla, ckpt=ckpt)
    new = episodes("base-1", "base", 2, 3, vla=vla, ckpt=ckpt, arm="dynawm", variant="full") + \
        episodes("objects-1", "objects", 1, 2, vla=vla, ckpt=ckpt, arm="dynawm", variant="full")
    return write(tmp_path / f"{vla}-{ckpt}", base + new)  # one `eval --also-base` run


def test_gain_is_computed_from_unrounded_rates(tmp_path):
    # base (1/3 + 1/2) / 2 = 41.666..%, +DynaWM (2/3 + 1/2) / 2 = 58.333..%: the gain is 16.666..% -> +16.67, while
    # the rounded rates printed beside it differ by 58.33 - 41.67 = 16.66
    rep = build_one_run_report([pair_results(tmp_path)], plots=False)
    row = rep.data["table1"][0]
    assert row["base_sr"] == pytest.approx(100 * 5 / 12) and row["dynawm_sr"] == pytest.approx(100 * 7 / 12)
    assert row["gain"] == pytest.approx(100 / 6)
    assert (row["up"], row["tie"], row["down"]) == (1, 1, 0) and row["same_seeds"]
    line = next(x for x in rep.markdown.splitlines() if x.startswith("| Coarse-tuned"))
    assert "| 41.67 | 58.33 | +16.67 | 1/1/0 |" in line
    assert round(58.33 - 41.67, 2) == 16.66  # what rounding first would have printed


def test_up_tie_down_on_unrounded_rates():
    # 2/3 = 66.67 % and 667/1000 = 66.70 %; 1/3 and 333/1000 both print as 33.3x; equality is exact
    base = {"a": TaskStat("base", 2, 3), "b": TaskStat("base", 1, 3), "c": TaskStat("base", 1, 2), "d": TaskStat("base", 3, 4)}
    new = {"a": TaskStat("base", 667, 1000), "b": TaskStat("base", 333, 1000), "c": TaskStat("base", 2, 4),
           "d": TaskStat("base", 1, 4)}
    assert up_tie_down(base, new, ["a", "b", "c", "d"]) == (1, 1, 2)
    assert macro(base) == (Fraction(2, 3) + Fraction(1, 3) + Fraction(1, 2) + Fraction(3, 4)) / 4
    assert fmt(Fraction(1, 6), sign=True) == "+16.67" and fmt(Fraction(-1, 3), sign=True) == "-33.33"


def test_families_fine_vs_coarse_and_means(tmp_path):
    pair_results(tmp_path, "act", "coarse")
    pair_results(tmp_path, "diffusion", "coarse")
    fine_base = episodes("base-1", "base", 3, 3, ckpt="fine") + episodes("objects-1", "objects", 0, 2, ckpt="fine")
    fine_new = episodes("base-1", "base", 2, 3, ckpt="fine", arm="dynawm", variant="full") + \
        episodes("objects-1", "objects", 2, 2, ckpt="fine", arm="dynawm", variant="full")
    write(tmp_path / "fine" / "b", fine_base)
    write(tmp_path / "fine" / "d", fine_new)
    rep = build_report([tmp_path], plots=False)  # a folder of results dirs
    t1 = rep.data["table1"]
    assert [(r["ckpt"], r["vla"]) for r in t1] == [("fine", "act"), ("coarse", "act"), ("coarse", "diffusion"),
                                                    ("coarse", "mean")]
    assert (t1[0]["up"], t1[0]["tie"], t1[0]["down"]) == (1, 0, 1)
    fam = rep.data["table2"]["dev"]
    assert set(fam["base"]) == {"fine", "coarse"}
    assert fam["base"]["fine"]["base_sr"] == pytest.approx(100.0) and fam["base"]["fine"]["dynawm_sr"] == pytest.approx(200 / 3)
    assert fam["base"]["coarse"]["gain"] == pytest.approx(100 / 3) and fam["base"]["coarse"]["base_policies"] == 2
    assert fam["objects"]["coarse"]["gain"] == pytest.approx(0.0)
    header = next(x for x in rep.markdown.splitlines() if x.startswith("| Family"))
    assert "Fine-tuned: Base" in header and "Coarse-tuned: Base" in header


def test_ablation_variants_and_main_table_uses_full(tmp_path):
    base_dir = pair_results(tmp_path)
    nv = episodes("base-1", "base", 0, 3, arm="dynawm", variant="no-vision") + \
        episodes("objects-1", "objects", 2, 2, arm="dynawm", variant="no-vision")
    write(tmp_path / "nv", nv)
    rep = build_report([tmp_path], plots=False)
    assert [r["variant"] for r in rep.data["table1"]] == ["full"]
    rows = rep.data["ablations"][0]["rows"]
    assert [r["system"] for r in rows] == ["frozen base", "+ DynaWM (full)", "+ DynaWM (no-vision)"]
    assert rows[2]["all"] == pytest.approx(50.0) and rows[2]["families"] == {"base": 0.0, "objects": 100.0}
    # only a non-full variant evaluated: it becomes the main comparison, labelled
    only = tmp_path / "only"
    write(only / "b", [r for x in (base_dir / "episodes.jsonl").read_text().splitlines()
                       if (r := json.loads(x))["arm"] == "base"])
    write(only / "n", nv)
    rep2 = build_report([only], plots=False)
    assert [r["variant"] for r in rep2.data["table1"]] == ["no-vision"] and "| DynaWM |" in rep2.markdown


def test_speed_bins_and_plots(tmp_path):
    rs = [rec("speed-1", "speed", 1_000_000 + i, i % 2 == 0, speed=0.04 + 0.02 * i) for i in range(10)]
    rs += [rec("speed-1", "speed", 1_000_000 + i, i < 5, arm="dynawm", variant="full", speed=0.04 + 0.02 * i) for i in range(10)]
    write(tmp_path / "r", rs)
    rep = build_report([tmp_path / "r"], out=tmp_path / "rep", speed_bins_n=2)
    edges = rep.data["speed"]["edges"]
    assert edges[0] == pytest.approx(0.04) and edges[-1] == pytest.approx(0.22, abs=1e-6)
    base, new = rep.data["speed"]["systems"]
    assert [b["episodes"] for b in base["bins"]] == [5, 5]
    assert [b["success_rate"] for b in base["bins"]] == [60.0, 40.0]  # speeds 0.04..0.12: seeds 0, 2, 4 succeed
    assert [b["success_rate"] for b in new["bins"]] == [100.0, 0.0]
    for name in ("report.md", "report.json", "family_bars.png", "success_vs_speed.png"):
        assert (tmp_path / "rep" / name).is_file()
    assert (tmp_path / "rep" / "family_bars.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["table1"][0]["gain"] == pytest.approx(0.0)


def test_bad_results(tmp_path):
    with pytest.raises(ResultsError, match="does not exist"):
        build_report([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ResultsError, match="no episodes.jsonl"):
        build_report([tmp_path / "empty"])
    a = write(tmp_path / "a", episodes("base-1", "base", 1, 2))
    b = write(tmp_path / "b", episodes("base-1", "base", 1, 2))
    with pytest.raises(ResultsError, match="same system is in both"):
        build_report([a, b])
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "episodes.jsonl").write_text('{"task": "base-1"}\n')
    with pytest.raises(ResultsError, match="lacks"):
        build_report([tmp_path / "c"])


def test_gripper_controls_are_their_own_systems_and_table_1_pairs_the_papers_arms(tmp_path):
    pair_results(tmp_path)  # base (raw) 1/3 + 1/2, DynaWM (its decision, the default) 2/3 + 1/2
    ctl = write(tmp_path / "base-decision", episodes("base-1", "base", 3, 3) + episodes("objects-1", "objects", 2, 2))
    # written before records carried the gripper: the results directory's setting says how it was executed
    (ctl / "config.json").write_text(json.dumps({"setting": {"base_gripper": "hysteresis", "dynawm": None}}))
    write(tmp_path / "dynawm-raw", episodes("base-1", "base", 0, 3, arm="dynawm", variant="full", gripper="raw") +
          episodes("objects-1", "objects", 0, 2, arm="dynawm", variant="full", gripper="raw"))
    rep = build_report([tmp_path], plots=False)
    t1, ctl_row = rep.data["table1"]  # the paper's pair, then the control: the same DynaWM against the base + decision
    assert t1["base_sr"] == pytest.approx(100 * (1 / 3 + 1 / 2) / 2) and not t1["control"]
    assert t1["dynawm_sr"] == pytest.approx(100 * (2 / 3 + 1 / 2) / 2)
    assert ctl_row["control"] and ctl_row["base_gripper"] == "hysteresis" and ctl_row["base_sr"] == 100.0
    assert ctl_row["dynawm_sr"] == t1["dynawm_sr"] and (ctl_row["up"], ctl_row["down"]) == (0, 2)
    assert "| act + gripper decision |" in rep.markdown
    assert rep.data["table2"]["dev"]["base"]["coarse"]["base_sr"] == pytest.approx(100 / 3)  # Table 2: the paper's pair only
    rows = {r["system"]: r["all"] for r in rep.data["ablations"][0]["rows"]}
    assert rows == {"frozen base": pytest.approx(100 * (1 / 3 + 1 / 2) / 2), "frozen base + gripper decision": 100.0,
                    "+ DynaWM (full)": pytest.approx(100 * (2 / 3 + 1 / 2) / 2), "+ DynaWM (full, raw gripper)": 0.0}


def test_a_planned_release_is_named_apart_from_the_plain_decision(tmp_path):
    # one base run three ways (raw, decision, decision + planned release) and its DynaWM with the release: the
    # tables must tell the two decisions apart, and Table 1's control pairs DynaWM with the base run the same way
    write(tmp_path / "raw", episodes("base-1", "base", 1, 4))
    write(tmp_path / "hyst", episodes("base-1", "base", 2, 4, gripper="hysteresis"))
    write(tmp_path / "rel", episodes("base-1", "base", 3, 4, gripper="release"))
    write(tmp_path / "dwm", episodes("base-1", "base", 4, 4, arm="dynawm", variant="full", gripper="release"))
    rep = build_report([tmp_path], plots=False)
    rows = {r["system"]: r["all"] for r in rep.data["ablations"][0]["rows"]}
    assert rows == {"frozen base": 25.0, "frozen base + gripper decision": 50.0,
                    "frozen base + gripper decision + planned release": 75.0,
                    "+ DynaWM (full, gripper decision + planned release)": 100.0}
    controls = [r for r in rep.data["table1"] if r["control"]]
    assert [(r["base_gripper"], r["base_sr"]) for r in controls] == [("release", 75.0)]
    assert "| act + gripper decision + planned release |" in rep.markdown


@pytest.mark.parametrize("share, noted", [(0.3, True), (0.0, False), (None, False)])
def test_table_1_notes_a_raw_base_with_half_closed_grippers(tmp_path, share, noted):
    kw = {} if share is None else {"gripper_partial": share}
    write(tmp_path / "b", episodes("base-1", "base", 1, 3, **kw))
    write(tmp_path / "n", episodes("base-1", "base", 2, 3, arm="dynawm", variant="full"))
    md = build_report([tmp_path], plots=False).markdown
    assert ("half-closed gripper on 30.0 %" in md and "--base-gripper hysteresis" in md) == noted


def test_a_pair_with_only_the_decision_base_is_shown_but_not_averaged_with_the_papers_pairs(tmp_path):
    pair_results(tmp_path)  # K = 0: the paper's arms
    write(tmp_path / "k3-base", episodes("base-1", "base", 3, 3, latency_steps=3, gripper="hysteresis"))
    write(tmp_path / "k3-dynawm", episodes("base-1", "base", 0, 3, arm="dynawm", variant="full", latency_steps=3))
    rep = build_report([tmp_path], plots=False)
    assert [(r["latency_steps"], r["control"]) for r in rep.data["table1"]] == [(0, False), (3, True)]
    assert not any(r.get("vla") == "mean" for r in rep.data["table1"])  # one pair of the paper's arms: no mean
    fam = rep.data["table2"]["dev"]["base"]  # each condition its own column; K = 3 has only the decision base's pair
    assert fam["coarse K=0, M=5"]["base_sr"] == pytest.approx(100 / 3) and fam["coarse K=3, M=5"]["base_sr"] == 100.0
    alone = build_report([tmp_path / "k3-base", tmp_path / "k3-dynawm"], plots=False)
    assert alone.data["table2"]["dev"]["base"]["coarse"]["base_sr"] == 100.0
    # where a setting has the paper's pair too, its decision-base control is left out of Table 2
    write(tmp_path / "k0-hyst", episodes("base-1", "base", 3, 3, gripper="hysteresis"))
    both = build_report([tmp_path / "act-coarse", tmp_path / "k0-hyst"], plots=False)
    assert [r["control"] for r in both.data["table1"]] == [False, True]
    assert both.data["table2"]["dev"]["base"]["coarse"]["base_sr"] == pytest.approx(100 / 3)


def test_a_privileged_base_is_labelled_a_control_and_never_averaged_with_the_learned_ones(tmp_path):
    """``reactive`` reads the simulator: its rows say so, the mean over base policies and Table 2 are the learned
    bases' (its own where it is alone); a learned base run only with its chosen gripper decision is averaged."""
    pair_results(tmp_path, "reactive", "coarse")
    base = episodes("base-1", "base", 0, 3, vla="perceived", gripper="release") + \
        episodes("objects-1", "objects", 1, 2, vla="perceived", gripper="release")
    new = episodes("base-1", "base", 1, 3, vla="perceived", arm="dynawm", variant="direct-start", gripper="release") + \
        episodes("objects-1", "objects", 2, 2, vla="perceived", arm="dynawm", variant="direct-start", gripper="release")
    write(tmp_path / "perceived", base + new)
    rep = build_report([tmp_path], plots=False)
    rows = {r["vla"]: r for r in rep.data["table1"]}
    assert set(rows) == {"reactive", "perceived"}  # one learned base: no mean row
    line = next(x for x in rep.markdown.splitlines() if "| reactive" in x)
    assert "(privileged control)" in line and "(privileged control)" not in next(
        x for x in rep.markdown.splitlines() if "| perceived" in x)
    fam = rep.data["table2"]["dev"]
    assert fam["base"]["coarse"]["base_sr"] == 0.0 and fam["base"]["coarse"]["base_policies"] == 1  # perceived's
    alone = build_report([tmp_path / "reactive-coarse"], plots=False)
    assert alone.data["table2"]["dev"]["base"]["coarse"]["base_sr"] == pytest.approx(100 / 3)


def test_dynawm_with_and_without_waiting_for_its_history_are_two_systems(tmp_path):
    pair_results(tmp_path)  # base 1/3 + 1/2, DynaWM (regenerating from the first chunk, an older record) 2/3 + 1/2
    write(tmp_path / "dynawm-wait", episodes("base-1", "base", 3, 3, arm="dynawm", variant="full", wait_history=True) +
          episodes("objects-1", "objects", 2, 2, arm="dynawm", variant="full", wait_history=True))
    rep = build_report([tmp_path], plots=False)
    # Table 1 pairs the paper's arm (every chunk regenerated); the waiting one is an ablation row
    [t1] = rep.data["table1"]
    assert not t1["dynawm_wait_history"] and t1["dynawm_sr"] == pytest.approx(100 * (2 / 3 + 1 / 2) / 2)
    rows = {r["system"]: r["all"] for r in rep.data["ablations"][0]["rows"]}
    assert rows["+ DynaWM (full, after its history)"] == 100.0 and "+ DynaWM (full)" in rows
    assert "`run-full`" not in rep.markdown  # one checkpoint run two ways is not named as two checkpoints
    assert sorted(s["wait_history"] for s in rep.data["systems"] if s["arm"] == "dynawm") == [False, True]
    # with only the waiting arm there, it is the pair
    only = tmp_path / "only"
    write(only / "base", episodes("base-1", "base", 1, 3))
    write(only / "wait", episodes("base-1", "base", 3, 3, arm="dynawm", variant="full", wait_history=True))
    rep = build_report([only], plots=False)
    [t1] = rep.data["table1"]
    assert t1["dynawm_wait_history"] and t1["dynawm_sr"] == 100.0
    assert "| full, after its history |" in rep.markdown  # Table 1 says its DynaWM arm waited


def test_two_checkpoints_of_one_policy_and_budget_are_told_apart_by_their_hash(tmp_path):
    # a from-scratch and a pretrained-start coarse checkpoint of one policy: without the hash both rows read "act"
    scratch, pre = "a" * 64, "b" * 64
    for name, h, wins in (("scratch", scratch, 0), ("pre", pre, 2)):
        write(tmp_path / f"{name}-b", episodes("base-1", "base", wins, 3, policy_hash=h))
        write(tmp_path / f"{name}-n", episodes("base-1", "base", wins + 1, 3, policy_hash=h, arm="dynawm", variant="full"))
    md = build_report([tmp_path], plots=False).markdown
    assert f"| act `{scratch[:12]}` | 0.00 | 33.33 | +33.33 |" in md
    assert f"| act `{pre[:12]}` | 66.67 | 100.00 | +33.33 |" in md
    assert f"### act `{scratch[:12]}`, coarse, dev split\n" in md and f"### act `{pre[:12]}`, coarse, dev split\n" in md
    # the second checkpoint has only a DynaWM arm with its raw gripper (not a main arm): its row is still there
    write(tmp_path / "pre-n", episodes("base-1", "base", 3, 3, policy_hash=pre, arm="dynawm", variant="full",
                                       gripper="raw"))
    md = build_report([tmp_path], plots=False).markdown
    assert f"| act `{scratch[:12]}` | 0.00 | 33.33 | +33.33 |" in md and f"| act `{pre[:12]}` | 66.67 | 100.00 |" in md
    write(tmp_path / "pre-n", episodes("base-1", "base", wins + 1, 3, policy_hash=pre, arm="dynawm", variant="full"))
    # one checkpoint per policy and budget: named by the policy alone
    one = build_report([tmp_path / "pre-b", tmp_path / "pre-n"], plots=False).markdown
    assert "| Coarse-tuned | act | 66.67 |" in one and pre[:12] not in one.split("## Ablations")[0]


def test_two_dynawm_checkpoints_of_one_variant_on_one_base_are_told_apart(tmp_path):
    # two trainings of one recipe evaluated against the same base arm: without their names both rows read "full"
    write(tmp_path / "b", episodes("base-1", "base", 1, 3))
    for name, h, wins in (("first", "c" * 64, 1), ("second", "d" * 64, 3)):
        write(tmp_path / name, episodes("base-1", "base", wins, 3, arm="dynawm", variant="full", dyn_hash=h,
                                        dynawm_name=name))
    md = build_report([tmp_path], plots=False).markdown
    table_1 = md.split("## Ablations")[0]
    assert "| act | full `first` `cccccccc` | 33.33 | 33.33 | +0.00 |" in table_1
    assert "| act | full `second` `dddddddd` | 33.33 | 100.00 | +66.67 |" in table_1
    # one DynaWM per base arm: the variant column is not needed
    one = build_report([tmp_path / "b", tmp_path / "second"], plots=False).markdown.split("## Ablations")[0]
    assert "| Coarse-tuned | act | 33.33 | 100.00 | +66.67 |" in one and "`second`" not in one
    # a setting with only an ablation, its arm run with the raw gripper and with the decision: both rows, told apart
    write(tmp_path / "ab", episodes("base-1", "base", 2, 3, vla="smolvla", arm="dynawm", variant="no-video"))
    write(tmp_path / "ab-raw", episodes("base-1", "base", 0, 3, vla="smolvla", arm="dynawm", variant="no-video",
                                        gripper="raw"))
    write(tmp_path / "ab-b", episodes("base-1", "base", 1, 3, vla="smolvla"))
    md = build_report([tmp_path / "ab", tmp_path / "ab-raw", tmp_path / "ab-b"], plots=False).markdown
    assert "| smolvla | no-video, gripper decision | 33.33 | 66.67 |" in md
    assert "| smolvla | no-video, raw gripper | 33.33 | 0.00 |" in md


def test_the_means_count_a_base_arm_with_twin_dynawms_once(tmp_path):
    # act: base 1/3 with two DynaWM trainings (1/3, 3/3); diffusion: base 3/3 with one DynaWM (0/3). The mean is over
    # the two base policies: base (1/3 + 1) / 2, DynaWM ((1/3 + 1) / 2 + 0) / 2; counting rows would give base 5/9
    write(tmp_path / "b", episodes("base-1", "base", 1, 3))
    for name, h, wins in (("first", "c" * 64, 1), ("second", "d" * 64, 3)):
        write(tmp_path / name, episodes("base-1", "base", wins, 3, arm="dynawm", variant="full", dyn_hash=h,
                                        dynawm_name=name))
    write(tmp_path / "rb", episodes("base-1", "base", 3, 3, vla="diffusion"))
    write(tmp_path / "rn", episodes("base-1", "base", 0, 3, vla="diffusion", arm="dynawm", variant="full"))
    rep = build_report([tmp_path], plots=False)
    mean = next(r for r in rep.data["table1"] if r["vla"] == "mean")
    assert mean["base_sr"] == pytest.approx(100 * 2 / 3) and mean["dynawm_sr"] == pytest.approx(100 * 1 / 3)
    fam = rep.data["table2"]["dev"]["base"]["coarse"]
    assert fam["base_policies"] == 2
    assert fam["base_sr"] == pytest.approx(100 * 2 / 3) and fam["dynawm_sr"] == pytest.approx(100 * 1 / 3)
    # one base arm with twin DynaWMs is one base policy: no mean row
    one = build_report([tmp_path / "b", tmp_path / "first", tmp_path / "second"], plots=False)
    assert not any(r["vla"] == "mean" for r in one.data["table1"])
    assert one.data["table2"]["dev"]["base"]["coarse"]["base_policies"] == 1


def test_means_and_families_never_average_two_latencies(tmp_path):
    # act and diffusion at K = 0, act alone at K = 3: the K = 0 mean is over the two policies, K = 3 has one policy
    # and no mean; a mean of act's K = 0 and K = 3 rows would be no condition the paper reports
    pair_results(tmp_path / "k0", "act", "coarse")
    pair_results(tmp_path / "k0", "diffusion", "coarse")
    write(tmp_path / "k3" / "b", episodes("base-1", "base", 0, 3, latency_steps=3))
    write(tmp_path / "k3" / "d", episodes("base-1", "base", 3, 3, latency_steps=3, arm="dynawm", variant="full",
                                          dyn_hash="e" * 64, dynawm_name="retrained"))
    rep = build_report([tmp_path / "k0", tmp_path / "k3"], plots=False)
    means = [r for r in rep.data["table1"] if r["vla"] == "mean"]
    assert [(m["latency_steps"], m["n_action_steps"]) for m in means] == [(0, 5)]
    assert means[0]["base_sr"] == pytest.approx(100 * 5 / 12) and means[0]["dynawm_sr"] == pytest.approx(100 * 7 / 12)
    fam = rep.data["table2"]["dev"]["base"]
    assert set(fam) == {"coarse K=0, M=5", "coarse K=3, M=5"}
    assert fam["coarse K=0, M=5"]["base_policies"] == 2
    assert (fam["coarse K=3, M=5"]["base_sr"], fam["coarse K=3, M=5"]["dynawm_sr"]) == (pytest.approx(0.0), pytest.approx(100.0))
    md = rep.markdown
    assert "Coarse-tuned (K=0, M=5): Base" in md and "Coarse-tuned (K=3, M=5): Base" in md
    assert "**mean** (K=0, M=5)" in md
    # act's two rows used two DynaWM trainings: each row names its own
    assert "`retrained` `eeeeeeee`" in md and "`run-full` `h-full`" in md


def test_arms_of_two_runs_are_paired_only_when_asked_and_then_marked(tmp_path):
    """A row's two arms come from one `eval --also-base` run: a base arm in one results directory and a DynaWM arm
    in another are refused, naming both and the flag; with it, the row is marked."""
    write(tmp_path / "b", episodes("base-1", "base", 1, 3))
    write(tmp_path / "n", episodes("base-1", "base", 2, 3, arm="dynawm", variant="full"))
    with pytest.raises(ResultsError, match=r"come from two runs .*/b, .*/n.*--allow-cross-run"):
        build_one_run_report([tmp_path], plots=False)
    rep = build_one_run_report([tmp_path], plots=False, allow_cross_run=True)
    [row] = rep.data["table1"]
    assert not row["one_run"] and "(arms from two runs)" in rep.markdown
    one = build_one_run_report([write(tmp_path / "one", episodes("base-1", "base", 1, 3) +
                                      episodes("base-1", "base", 2, 3, arm="dynawm", variant="full"))], plots=False)
    assert one.data["table1"][0]["one_run"] and "two runs" not in one.markdown


def test_splits_are_never_pooled_and_every_table_names_its_split(tmp_path):
    """Validation and development runs of one setting in one folder are two systems: two Table 1s, each naming its
    split, neither averaging the other's episodes. A record whose split disagrees with its seed is refused."""
    val = [rec("base-1", "base", 900_000 + i, i < 3, arm=a, variant="full" if a == "dynawm" else None)
           for i in range(3) for a in ("base", "dynawm")]
    write(tmp_path / "val", val)
    write(tmp_path / "dev", episodes("base-1", "base", 0, 3) + episodes("base-1", "base", 1, 3, arm="dynawm",
                                                                        variant="full"))
    rep = build_one_run_report([tmp_path], plots=False)
    assert rep.data["splits"] == ["dev", "val"]
    assert [(r["split"], r["base_sr"], r["dynawm_sr"]) for r in rep.data["table1"]] == \
        [("dev", 0.0, pytest.approx(100 / 3)), ("val", 100.0, 100.0)]
    assert "## Table 1, dev split (development seeds)" in rep.markdown
    assert "## Table 1, val split (validation seeds)" in rep.markdown
    assert set(rep.data["table2"]) == {"dev", "val"}
    write(tmp_path / "bad", [rec("base-1", "base", 900_000, True, split="test")])
    with pytest.raises(ResultsError, match="says split 'test' but its seed 900000 is of 'val'"):
        build_one_run_report([tmp_path / "bad"], plots=False)


def test_the_report_counts_each_base_checkpoints_test_runs_from_the_ledger(tmp_path):
    from dynagrasp_data.eval.ledger import check_test_run, record_test_run

    test = [rec("base-1", "base", 2_000_000 + i, i < 1, arm=a, variant="full" if a == "dynawm" else None)
            for i in range(2) for a in ("base", "dynawm")]
    out = write(tmp_path / "results" / "act-coarse-test", test)
    md = build_one_run_report([out], plots=False).markdown
    assert "| act coarse `act-coarse-hash` | - | - |" in md  # no ledger beside it: unknown
    setting = {"vla": "act", "ckpt": "coarse", "policy_hash": "act-coarse-hash", "latency_steps": 0,
               "n_action_steps": 5, "max_steps": None, "base_gripper": "raw", "dynawm": {"hash": "h-full"}}
    record_test_run(check_test_run(setting, out, None), out)
    other = {**setting, "dynawm": {"hash": "h-other"}}
    record_test_run(check_test_run(other, tmp_path / "results" / "again", "the first DynaWM was mis-trained"),
                    tmp_path / "results" / "again")
    rep = build_one_run_report([out], plots=False)
    assert "| act coarse `act-coarse-hash` | 2 | the first DynaWM was mis-trained |" in rep.markdown
    assert rep.data["test_runs"] == [{"vla": "act", "ckpt": "coarse", "policy_hash": "act-coarse-hash", "runs": 2,
                                      "retests": ["the first DynaWM was mis-trained"]}]


def test_arms_in_two_directories_on_disjoint_seeds_are_two_runs():
    """No shared episode is no proof of one run: arms on disjoint seeds in two directories are refused too."""
    import tempfile
    from pathlib import Path

    d = Path(tempfile.mkdtemp())
    write(d / "b", episodes("base-1", "base", 1, 3))
    write(d / "n", [rec("base-1", "base", 1_000_010 + i, True, arm="dynawm", variant="full") for i in range(3)])
    with pytest.raises(ResultsError, match="come from two runs"):
        build_one_run_report([d], plots=False)


def test_won_lost_pairs_episodes_by_seed_with_their_sign_test(tmp_path):
    # base-1: the base succeeds on its first seed, DynaWM on the first two: won 1, lost 0; objects-1: both arms
    # succeed on the same first seed only, no discordant pair
    rep = build_one_run_report([pair_results(tmp_path)], plots=False)
    row = rep.data["table1"][0]
    assert (row["won"], row["lost"], row["sign_p"]) == (1, 0, 1.0)
    line = next(x for x in rep.markdown.splitlines() if x.startswith("| Coarse-tuned"))
    assert "| 1/0 (p = 1) |" in line
    # 10 won, 0 lost: p = 2 / 2**10; a loss on another seed of the same task counts
    d = tmp_path / "ten"
    base = [rec("base-1", "base", s, s >= 10) for s in range(11)]
    new = [rec("base-1", "base", s, s < 10, arm="dynawm", variant="full") for s in range(11)]
    row = build_one_run_report([write(d, base + new)], plots=False).data["table1"][0]
    assert (row["won"], row["lost"]) == (10, 1) and row["sign_p"] == pytest.approx(2 * 12 / 2**11)


def test_an_episode_only_one_arm_ran_is_no_pair():
    from dynagrasp_data.eval.report import sign_test, won_lost

    base = [rec("base-1", "base", 1, False), rec("base-1", "base", 2, True)]
    new = [rec("base-1", "base", 1, True, arm="dynawm"), rec("base-1", "base", 3, False, arm="dynawm")]
    assert won_lost(base, new, ["base-1"]) == (1, 0)
    assert won_lost(base, new, ["objects-1"]) == (0, 0) and sign_test(0, 0) == 1.0
    assert sign_test(44, 1) == pytest.approx(2.6148e-12, rel=1e-4) and sign_test(62, 49) == pytest.approx(0.2546, abs=1e-4)


def test_the_scripted_expert_is_the_ceiling_beside_tables_1_and_2(tmp_path):
    pair_results(tmp_path, "act", "coarse")
    write(tmp_path / "expert", episodes("base-1", "base", 3, 3, vla="expert") +
          episodes("objects-1", "objects", 1, 2, vla="expert"))
    rep = build_report([tmp_path], plots=False)
    assert [r["vla"] for r in rep.data["table1"]] == ["act"]  # the expert is no row: it has no DynaWM arm
    (ceiling,) = rep.data["ceiling"]["dev"]
    assert ceiling["vla"] == "expert" and ceiling["success_rate"] == pytest.approx(75.0) and ceiling["tasks"] == 2
    assert ceiling["families"] == {"base": 100.0, "objects": 50.0}
    fam = rep.data["table2"]["dev"]
    assert fam["base"]["expert"] == {"ceiling_sr": 100.0} and fam["objects"]["expert"] == {"ceiling_sr": 50.0}
    lines = rep.markdown.splitlines()
    header = next(x for x in lines if x.startswith("| Family"))
    assert header.endswith("| Expert (ceiling) |")
    assert next(x for x in lines if x.startswith("| Objects")).endswith("| 50.00 |")
    assert any(x.startswith("**Ceiling:** expert") and "75.00 % over 2 tasks" in x for x in lines)
    # a ceiling run on another split is not this split's ceiling
    write(tmp_path / "expert", [rec("base-1", "base", 2_000_000 + i, True, vla="expert") for i in range(3)])
    rep = build_report([tmp_path], plots=False)
    assert rep.data["ceiling"]["dev"] == [] and "Expert (ceiling)" not in rep.markdown.split("## Ablations")[0]


def test_outcomes_per_family_count_how_each_arms_episodes_ended(tmp_path):
    base = [rec("base-1", "base", s, s == 0, outcome="success" if s == 0 else "knocked off") for s in range(3)]
    base += [rec("objects-1", "objects", s, False, outcome="never reached") for s in range(2)]
    new = [rec("base-1", "base", s, True, arm="dynawm", variant="full", outcome="success") for s in range(3)]
    new += [rec("objects-1", "objects", s, False, arm="dynawm", variant="full", outcome="dropped") for s in range(2)]
    rep = build_one_run_report([write(tmp_path / "r", base + new)], plots=False)
    b, n = rep.data["outcomes"]
    assert b["arm"] == "base" and b["families"]["base"] == {"episodes": 3, "success": 1, "knocked off": 2,
                                                             "never reached": 0}
    assert b["families"]["all"]["never reached"] == 2 and n["families"]["objects"] == {"episodes": 2, "success": 0,
                                                                                        "dropped": 2}
    section = rep.markdown.split("## How the episodes ended")[1]
    assert "| Family | Episodes | success | knocked off | never reached |" in section
    # records written before they carried an outcome: no table
    old = [{k: v for k, v in r.items() if k != "outcome"} for r in base + new]
    assert "How the episodes ended" not in build_one_run_report([write(tmp_path / "old", old)], plots=False).markdown


def test_each_table_1_row_is_split_by_family_and_counts_the_families_that_went_down(tmp_path):
    # Base: base-1 1/3 -> 2/3 (seed 1,000,001 won), base-2 2/2 -> 1/2 (seed 1,000,000 lost): 66.67 -> 58.33, down;
    # Objects: objects-1 1/2 -> 2/2, up. The row's gain is up (61.11 -> 72.22) while one family of two went down.
    base = episodes("base-1", "base", 1, 3) + episodes("base-2", "base", 2, 2) + episodes("objects-1", "objects", 1, 2)
    new = [rec("base-2", "base", 1_000_000, False, arm="dynawm", variant="full"),
           rec("base-2", "base", 1_000_001, True, arm="dynawm", variant="full")]
    new += episodes("base-1", "base", 2, 3, arm="dynawm", variant="full")
    new += episodes("objects-1", "objects", 2, 2, arm="dynawm", variant="full")
    rep = build_one_run_report([write(tmp_path / "r", base + new)], plots=False)
    assert rep.data["table1"][0]["gain"] == pytest.approx(100 / 9)
    (row,) = rep.data["table1_families"]["dev"]
    b, o = row["families"]["base"], row["families"]["objects"]
    assert b["base_sr"] == pytest.approx(200 / 3) and b["dynawm_sr"] == pytest.approx(700 / 12)
    assert (b["up"], b["tie"], b["down"], b["won"], b["lost"], b["tasks"]) == (1, 0, 1, 1, 1, 2)
    assert o["gain"] == pytest.approx(50) and (o["up"], o["won"], o["lost"], o["tasks"]) == (1, 1, 0, 1)
    assert row["families_down"] == 1
    section = rep.markdown.split("## Table 1 per family")[1].split("\n## ")[0]
    assert "| Base | 66.67 | 58.33 | -8.33 | 1/0/1 | 1/1 (p = 1) | 2 |" in section
    assert "| Objects | 50.00 | 100.00 | +50.00 | 1/0/0 | 1/0 (p = 1) | 1 |" in section
    assert "| **families down** |  |  | 1 of 2 |  |  |  |" in section
