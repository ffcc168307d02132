"""``dynagrasp eval`` / ``dynagrasp report``: bad input exits 2 with a useful message; a tiny run end to end."""

import json

from typer.testing import CliRunner

from cli.main import app

runner = CliRunner()


def invoke(args):
    """(exit code, output with rich's line wrapping undone)."""
    r = runner.invoke(app, args)
    return r.exit_code, " ".join(r.output.split())


def test_unknown_vla_and_task_suggest_names(tmp_path):
    code, text = invoke(["eval", "--vla", "reactiv", "--out", str(tmp_path / "o")])
    assert code == 2 and "did you mean 'reactive'" in text
    code, text = invoke(["eval", "--vla", "reactive", "--task", "obstacel-2", "--out", str(tmp_path / "o")])
    assert code == 2 and "did you mean" in text and "obstacle-2" in text
    code, text = invoke(["eval", "--vla", "reactive", "--ckpt", "corse", "--out", str(tmp_path / "o")])
    assert code == 2 and "did you mean 'coarse'" in text
    assert not (tmp_path / "o").exists()


def test_missing_dynawm_and_checkpoint(tmp_path):
    code, text = invoke(["eval", "--vla", "reactive", "--dynawm", str(tmp_path / "runs" / "nope")])
    assert code == 2 and "does not exist" in text and "nope" in text
    (tmp_path / "empty").mkdir()
    code, text = invoke(["eval", "--vla", "reactive", "--dynawm", str(tmp_path / "empty")])
    assert code == 2 and "holds no DynaWM checkpoint" in text
    code, text = invoke(["eval", "--vla", "act", "--checkpoints", str(tmp_path)])
    assert code == 2 and "finetune-base --vla act" in text
    code, text = invoke(["eval", "--vla", "reactive", "--n-action-steps", "11"])
    assert code == 2 and "n_action_steps" in text
    code, text = invoke(["eval", "--vla", "reactive", "--seed-start", "5"])
    assert code == 2 and "development range" in text


def test_eval_then_report(tmp_path):
    out = tmp_path / "res"
    code, text = invoke(["eval", "--vla", "random", "--task", "base-1", "--episodes", "2", "--max-steps", "5",
                            "--latency-steps", "1", "--out", str(out)])
    assert code == 0, text
    assert "base-1" in text and "SR 0.00 %" in text
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["latency_steps"] == 1
    code, text = invoke(["report", "--results", str(out), "--out", str(tmp_path / "rep"), "--no-plots"])
    assert code == 0, text
    assert (tmp_path / "rep" / "report.md").is_file() and "Tables 1 and 2 need both" in text
    code, text = invoke(["eval", "--vla", "random", "--task", "base-1", "--episodes", "2", "--max-steps", "5", "--out", str(out)])
    assert code == 2 and "another setting" in text and "latency_steps" in text  # K=0 now, K=1 there
    code, text = invoke(["report", "--results", str(tmp_path / "missing")])
    assert code == 2 and "does not exist" in text
