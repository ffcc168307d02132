"""The product speaks of itself: no numbered rounds of work or issue numbers in the code, tests, scripts, plugins or
the README (measured facts and their history live in docs/results.md and the project's issues)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORDS = ("sess" + "ion", "iss" + "ue", "rou" + "nd")  # spelled apart so this file does not match itself
PATTERN = re.compile(r"\b(" + "|".join(WORDS) + r")s? #?\d+", re.IGNORECASE)


def test_no_history_of_the_work_in_the_product():
    files = [ROOT / "README.md", ROOT / "Makefile"]
    for d in ("dynagrasp_data", "cli", "tests", "scripts", "plugins", "bench"):
        files += [f for f in (ROOT / d).rglob("*") if f.suffix in (".py", ".sh", ".md", ".toml") and f.is_file()]
    hits = [f"{f.relative_to(ROOT)}:{n}: {line.strip()[:100]}" for f in files
            for n, line in enumerate(f.read_text(errors="replace").splitlines(), 1) if PATTERN.search(line)]
    assert not hits, "references to numbered rounds of work or issues:\n" + "\n".join(hits)
