"""The report's arithmetic: success per task, macro averages over tasks, Up/Tie/Down, paired wins and losses with
their sign test, exact fractions."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from fractions import Fraction
from math import comb

from dynagrasp_data.sim.tasks.spec import FAMILIES

CKPT_LABEL = {"fine": "Fine-tuned", "coarse": "Coarse-tuned"}
RESULTS_FILE = "episodes.jsonl"


class ResultsError(ValueError):
    """Results that cannot be reported: none found, unreadable, or two files with the same episode."""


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


def won_lost(base: Iterable[dict], new: Iterable[dict], tasks: Iterable[str]) -> tuple[int, int]:
    """Episodes paired by (task, seed) over ``tasks`` that only the ``new`` arm succeeds on (won) and that only the
    ``base`` arm succeeds on (lost); an episode one arm did not run is no pair."""
    tasks = set(tasks)
    b = {(r["task"], r["seed"]): bool(r["success"]) for r in base if r["task"] in tasks}
    n = {(r["task"], r["seed"]): bool(r["success"]) for r in new if r["task"] in tasks}
    common = b.keys() & n.keys()
    return sum(n[k] and not b[k] for k in common), sum(b[k] and not n[k] for k in common)


def sign_test(won: int, lost: int) -> float:
    """Two-sided exact sign test of ``won`` against ``lost`` (ties dropped): the probability, were either arm as likely
    to win a discordant pair, of a split at least as uneven; 1.0 with no discordant pair."""
    n = won + lost
    k = min(won, lost)
    tail = Fraction(sum(comb(n, i) for i in range(k + 1)), 2**n)
    return float(min(Fraction(1), 2 * tail))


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
