"""What an integrity check reports: a :class:`Problem` per damaged file, with the command that repairs it, and the
error a job raises on them (:class:`DamagedError`). The checks live with what they check (datasets in
:mod:`dynagrasp_data.datasets`, stores in :mod:`dynagrasp_data.verify`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Problem:
    path: str  # the damaged file (or directory)
    what: str  # what is wrong with it
    fix: str  # the command (or action) that repairs it
    shard: int | None = None  # chunk stores: the damaged shard, which cache-chunks rewrites

    def __str__(self) -> str:
        return f"{self.path}: {self.what}; {self.fix}"


class DamagedError(ValueError):
    """An input failed its integrity check; the message lists each problem with its repair."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        head = problems[0]
        more = f" (and {len(problems) - 1} more problems: `dynagrasp verify {head.path}` lists them)" \
            if len(problems) > 1 else ""
        super().__init__(f"damaged: {head}{more}")


def raise_if(problems: list[Problem]) -> None:
    if problems:
        raise DamagedError(problems)
