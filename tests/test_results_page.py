"""A record behind every reported number: each headline row of README.md and docs/results.md is recomputed from its
results directories in docs/records/ by ``dynagrasp report`` and must be what both pages print."""

import json
from pathlib import Path

import pytest

from dynagrasp_data.eval.report import build_report

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "docs" / "records"
ROWS = json.loads((RECORDS / "rows.json").read_text())["rows"]


@pytest.mark.parametrize("row", ROWS, ids=[r["row"] for r in ROWS])
def test_each_headline_row_is_its_records_and_both_pages_print_it(row):
    rep = build_report([RECORDS / d for d in row["records"]], plots=False, allow_cross_run=not row["one_run"])
    [got] = [r for r in rep.data["table1"] if r.get("vla") != "mean"]
    assert (got["split"], got["latency_steps"], got["one_run"]) == (row["split"], row["latency_steps"], row["one_run"])
    assert f"{got['base_sr']:.2f}" == f"{row['base_sr']:.2f}" and f"{got['dynawm_sr']:.2f}" == f"{row['dynawm_sr']:.2f}"
    assert f"{got['up']}/{got['tie']}/{got['down']}" == row["utd"]
    for page in ("README.md", "docs/results.md"):
        lines = (ROOT / page).read_text().splitlines()
        assert any(f"{row['base_sr']:.2f}" in line and f"{row['dynawm_sr']:.2f}" in line and row["utd"] in line
                   for line in lines), f"{page} does not print row {row['row']}"
