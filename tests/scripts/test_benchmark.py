"""``scripts/benchmark.sh``, the protocol's recipe, end to end at a tiny scale: every stage runs, the report holds
every row, a second run of the same command finds every stage done and writes the same report, and a new machine
given only the stages' products goes on from them without collecting or caching anything."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.helpers import run_script

TINY = {"TASKS": "base-2,speed-1", "DEMOS": "2", "PRETRAIN_DEMOS": "1", "EPISODES": "1", "K3_EPISODES": "1",
        "VAL_EPISODES": "1", "BASE_STEPS": "4", "DYNAWM_STEPS": "4", "MAX_STEPS": "40", "REACTIVE": "coarse",
        "WORKERS": "1", "NICE": "0"}


def _run(work: Path) -> str:
    return run_script("benchmark.sh", TINY, work)


@pytest.mark.slow
def test_the_recipe_runs_every_stage_and_a_rerun_resumes_to_the_same_report(tmp_path):
    work = tmp_path / "bm"
    _run(work)
    res = work / "results"
    rows = {p.name for p in res.iterdir() if p.is_dir()}
    assert rows == {f"{s}-perceived-{ck}-K{k}" for ck in ("coarse", "fine") for s, k in (("val", 0), ("test", 0),
                                                                                             ("test", 3))
                    if not (s == "val" and k == 3)} | {"val-reactive-coarse-K0", "test-reactive-coarse-K0", "test-expert"}
    for row in rows:  # both arms on the row's split, one episode per task (the expert, the ceiling, has no DynaWM)
        setting = json.loads((res / row / "config.json").read_text())["setting"]
        summary = json.loads((res / row / "summary.json").read_text())
        arms = {"base"} if row == "test-expert" else {"base", "dynawm"}
        assert setting["split"] == row.split("-")[0] and set(summary["arms"]) == arms, row
    ledger = [json.loads(line) for line in (res / "test-ledger.jsonl").read_text().splitlines()]
    assert len(ledger) == 6 and not any(e.get("retest") for e in ledger)  # the test split once per final setting
    coarse, fine = (json.loads((res / f"test-perceived-{ck}-K0" / "config.json").read_text())["setting"]
                    for ck in ("coarse", "fine"))
    assert coarse["policy_hash"] != fine["policy_hash"]  # two checkpoints, each with its own DynaWM
    assert coarse["dynawm"]["trained_on"]["hash"] == coarse["policy_hash"] != fine["dynawm"]["trained_on"]["hash"]
    report = (work / "report" / "report.md").read_text()
    assert "Table 1, test split" in report and "Table 1, val split" in report and "**Ceiling:** expert" in report
    before = (work / "report" / "report.json").read_bytes()
    weights = sorted(work.glob("runs/*/checkpoints/step-*/model.safetensors"))
    stamps = [p.stat().st_mtime_ns for p in weights]

    again = _run(work)
    assert (work / "report" / "report.json").read_bytes() == before
    assert [p.stat().st_mtime_ns for p in weights] == stamps and len(weights) == 3  # nothing retrained
    assert (res / "test-ledger.jsonl").read_text().count("\n") == 6  # no test run again
    assert "] collect " not in again and "] cache-frames " not in again  # no finished stage needs the data

    # another machine: only the products travel (checkpoints, finished DynaWM runs, results), nothing is rebuilt
    script = Path(__file__).resolve().parents[2] / "scripts" / "benchmark.sh"
    listed = subprocess.run(["bash", str(script), "products"], env={"W": str(work), "PATH": "/usr/bin:/bin"},
                            capture_output=True, text=True, check=True).stdout.split()
    assert {"pretrain/perceived/fine/pretrained_model", "checkpoints/perceived/coarse/training_record.json",
            "results/"} <= set(listed)
    kept = tmp_path / "kept"
    for rel in listed:
        (kept / rel).parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if (work / rel).is_dir() else shutil.copyfile)(work / rel, kept / rel)
    fresh = tmp_path / "fresh"
    out = run_script("benchmark.sh", {**TINY, "RESTORE": str(kept)}, fresh)
    assert "] collect " not in out and not (fresh / "data").exists() and not (fresh / "caches").exists()
    same = (fresh / "report" / "report.md").read_text().replace(str(fresh), str(work))
    assert same == (work / "report" / "report.md").read_text()


def test_products_keep_the_resume_points_of_what_is_still_training(tmp_path):
    """A machine that stops mid-way hands on, beside its finished stages, a base's setting and resume points (not
    its label and frame stores, rebuilt from the data; a finished state policy by its checkpoint and record), the
    chunk store of a DynaWM still to train (not the frame cache) and an unfinished DynaWM run whole
    (``train --resume``); a finished run hands on ``done`` and the checkpoint the arms use (at ``DYNAWM_AT``, else its
    last)."""
    w = tmp_path / "w"
    files = ["pretrain/perceived/fine/training_record.json", "pretrain/perceived/fine/pretrained_model/model.safetensors",
             "checkpoints/perceived/coarse/training_record.json",
             "checkpoints/perceived/coarse/pretrained_model/model.safetensors",
             "checkpoints/perceived/coarse/run/state/train_state.pt",  # finished: its run directory stays behind
             "checkpoints/perceived/fine/run/setting.json", "checkpoints/perceived/fine/run/state/train_state.pt",
             "checkpoints/perceived/fine/run/perception/train_state.pt",
             "checkpoints/perceived/mid/run/setting.json", "checkpoints/perceived/mid/run/state/train_state.pt",
             "checkpoints/perceived/mid/run/state/record.json",
             "checkpoints/perceived/mid/run/state/pretrained_model/model.safetensors",
             "checkpoints/perceived/fine/run/targets/target-state.zarr/zarr.json",
             "checkpoints/perceived/fine/run/frames/frames-96px.zarr/zarr.json",
             "runs/dperceived-coarse/done", "runs/dperceived-coarse/run.json",
             "runs/dperceived-coarse/checkpoints/step-0001500/model.safetensors",
             "runs/dperceived-coarse/checkpoints/step-0003000/model.safetensors",
             "runs/dreactive-fine/done", "runs/dreactive-fine/checkpoints/step-0000004/model.safetensors",
             "runs/dperceived-fine/run.json", "runs/dperceived-fine/checkpoints/step-000500/training_state.pt",
             "runs/dreactive-coarse/metrics.jsonl",  # killed before it wrote its run: nothing to resume
             "results/val-perceived-coarse-K0/episodes.jsonl",
             "caches/frames-128px.zarr/zarr.json", "caches/perceived-coarse.zarr/zarr.json",
             "caches/perceived-fine.zarr/zarr.json"]
    for f in files:
        (w / f).parent.mkdir(parents=True, exist_ok=True)
        (w / f).write_text("x")
    script = Path(__file__).resolve().parents[2] / "scripts" / "benchmark.sh"
    listed = subprocess.run(["bash", str(script), "products"], env={"W": str(w), "PATH": "/usr/bin:/bin"},
                            capture_output=True, text=True, check=True).stdout.split()
    assert sorted(p.rstrip("/") for p in listed) == sorted([
        "pretrain/perceived/fine/pretrained_model", "pretrain/perceived/fine/training_record.json",
        "checkpoints/perceived/coarse/pretrained_model", "checkpoints/perceived/coarse/training_record.json",
        "checkpoints/perceived/fine/run/setting.json", "checkpoints/perceived/fine/run/state",
        "checkpoints/perceived/fine/run/perception", "checkpoints/perceived/mid/run/setting.json",
        "checkpoints/perceived/mid/run/state/record.json", "checkpoints/perceived/mid/run/state/pretrained_model",
        "caches/perceived-fine.zarr", "runs/dperceived-coarse/done",
        "runs/dperceived-coarse/checkpoints/step-0003000", "runs/dreactive-fine/done",
        "runs/dreactive-fine/checkpoints/step-0000004", "runs/dperceived-fine", "results"])
