"""``scripts/measured.sh``, one base policy's chain, end to end at a tiny scale with the privileged ``reactive`` base:
both arms on validation and test seeds, the report, and a rerun that finds every stage done."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import run_script

TINY = {"VLA": "reactive", "TASKS": "base-2", "DEMOS": "2", "EPISODES": "1", "VAL_EPISODES": "1", "LATENCIES": "0 3",
        "DYNAWM_STEPS": "4", "MAX_STEPS": "40", "WORKERS": "1"}


def _run(work: Path) -> str:
    return run_script("measured.sh", TINY, work)


@pytest.mark.slow
def test_one_bases_chain_runs_and_a_rerun_resumes_to_the_same_report(tmp_path):
    work = tmp_path / "m"
    _run(work)
    rows = sorted(p.name for p in (work / "results").iterdir() if p.is_dir())
    assert rows == ["test-reactive-coarse-K0", "test-reactive-coarse-K3", "val-reactive-coarse-K0"]
    for row in rows:
        setting = json.loads((work / "results" / row / "config.json").read_text())["setting"]
        assert setting["split"] == row.split("-")[0] and setting["arms"] == ["base", "dynawm"]
    before = (work / "report-reactive-coarse" / "report.json").read_bytes()
    again = _run(work)
    assert "up to date" in again and (work / "report-reactive-coarse" / "report.json").read_bytes() == before
