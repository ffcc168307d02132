"""The test ledger: one test run per final setting of a base checkpoint and loop condition, retests with a reason."""

import json

import pytest

from dynagrasp_data.eval.job import EvalConfig, run_eval
from dynagrasp_data.eval.ledger import (
    LEDGER_FILE,
    LedgerRefusal,
    check_test_run,
    read_ledger,
    record_test_run,
    runs_per_checkpoint,
)
from dynagrasp_data.seeds import TEST_SEEDS

SETTING = {"vla": "act", "ckpt": "coarse", "policy_hash": "p" * 64, "latency_steps": 0, "n_action_steps": 5,
           "max_steps": None, "base_gripper": "raw", "horizon": 10, "history": 5,
           "dynawm": {"hash": "d1", "variant": "direct-start", "gripper": "hysteresis", "wait_history": False}}


def run(setting, out, retest=None):
    entry = check_test_run(setting, out, retest)
    record_test_run(entry, out)
    return entry


def test_a_second_choice_for_one_checkpoint_and_condition_is_refused_unless_a_reason_is_given(tmp_path):
    run(SETTING, tmp_path / "a")
    run(SETTING, tmp_path / "a")  # resumed: the same run, no second entry
    run(SETTING, tmp_path / "copy")  # the same setting elsewhere: deterministic, not a second choice
    waited = {**SETTING, "dynawm": {**SETTING["dynawm"], "wait_history": True}}
    with pytest.raises(LedgerRefusal, match=r"already had a test run at K=0, M=5 .*dynawm.wait_history: then False, "
                                            r"now True.*--retest REASON"):
        run(waited, tmp_path / "b")
    assert not (tmp_path / "b").exists()
    run(waited, tmp_path / "b", retest="the first run's DynaWM was trained on the wrong store")
    entries = read_ledger(tmp_path / LEDGER_FILE)
    assert [(e.out, e.reason) for e in entries] == [("a", None), ("copy", None),
                                                    ("b", "the first run's DynaWM was trained on the wrong store")]
    assert [len(v) for v in runs_per_checkpoint(entries).values()] == [2]


def test_another_condition_a_base_only_run_and_another_checkpoint_are_not_second_choices(tmp_path):
    run({**SETTING, "dynawm": None}, tmp_path / "base-only")  # chooses nothing about DynaWM
    run(SETTING, tmp_path / "k0")
    run({**SETTING, "latency_steps": 3, "dynawm": {**SETTING["dynawm"], "hash": "d3"}}, tmp_path / "k3")
    run({**SETTING, "policy_hash": "q" * 64, "dynawm": {**SETTING["dynawm"], "hash": "d9"}}, tmp_path / "fine")
    with pytest.raises(LedgerRefusal, match="base_gripper: then 'raw', now 'hysteresis'"):
        run({**SETTING, "base_gripper": "hysteresis", "dynawm": None}, tmp_path / "control")


def test_a_damaged_ledger_line_is_an_error_naming_it(tmp_path):
    (tmp_path / LEDGER_FILE).write_text('{"time": "x"}\n')
    with pytest.raises(ValueError, match=f"{LEDGER_FILE}:1 is not a test-ledger entry"):
        run(SETTING, tmp_path / "a")


def test_eval_on_the_test_split_writes_the_ledger_and_refuses_a_second_setting(tmp_path):
    kw = dict(vla="reactive", tasks=["base-1"], episodes=1, max_steps=6, split="test")
    out = run_eval(EvalConfig(**kw, out=tmp_path / "results" / "k0"))
    assert out.records[0]["seed"] == TEST_SEEDS.start and out.records[0]["split"] == "test"
    [entry] = read_ledger(tmp_path / "results" / LEDGER_FILE)
    assert (entry.vla, entry.out, entry.condition["latency_steps"]) == ("reactive", "k0", 0)
    with pytest.raises(LedgerRefusal, match="already had a test run"):
        run_eval(EvalConfig(**kw, base_gripper="hysteresis", out=tmp_path / "results" / "grip"))
    assert not (tmp_path / "results" / "grip").exists()
    run_eval(EvalConfig(**kw, base_gripper="hysteresis", retest="the control row", out=tmp_path / "results" / "grip"))
    lines = (tmp_path / "results" / LEDGER_FILE).read_text().splitlines()
    assert [json.loads(x)["reason"] for x in lines] == [None, "the control row"]
    with pytest.raises(ValueError, match="--retest REASON is for the test split"):
        EvalConfig(**{**kw, "split": "dev"}, retest="why")


def test_a_retest_resumed_without_its_reason_is_the_same_run(tmp_path):
    run(SETTING, tmp_path / "a")
    other = {**SETTING, "dynawm": {**SETTING["dynawm"], "hash": "d2"}}
    run(other, tmp_path / "b", retest="a second DynaWM training, reported beside the first")
    run(other, tmp_path / "b")  # resumed: no reason needed, no second entry
    assert len(read_ledger(tmp_path / LEDGER_FILE)) == 2
