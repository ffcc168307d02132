"""The test ledger: every evaluation on the test split, so that the split is run once per final setting.

Choices (DynaWM checkpoint, variant, gripper execution, waiting for the history, the base arm's gripper) are made on
the validation split; the test split gives the final number of the setting chosen. ``eval --split test`` appends its
setting, the checkpoints' hashes and the time to ``test-ledger.jsonl`` in the results root (the folder holding the
results directory) and refuses to run a second, *different* choice for the same base checkpoint under the same loop
condition (latency K, executed actions M, step limit) unless told why (``--retest REASON``, written in the ledger).
Resuming or repeating the same setting is not a second choice, nor is adding or leaving out the base arm (a base-only
run chooses nothing about DynaWM). A K = 0 and a K = 3 run are two conditions of the protocol, not two choices.

``dynagrasp report`` reads the ledgers beside the results it reports and prints how many test runs each base
checkpoint had.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from dynagrasp_data.policies import short_hash
from dynagrasp_data.settings import setting_diff

LEDGER_FILE = "test-ledger.jsonl"
#: what a test run chooses besides its base checkpoint and loop condition (the setting's other fields)
CHOICE_FIELDS = ("base_gripper", "dynawm", "horizon", "history")


class LedgerRefusal(ValueError):
    """A second choice evaluated on the test split without ``--retest``; the message names the first."""


@dataclass(frozen=True)
class LedgerEntry:
    time: str
    out: str  # the results directory, relative to the results root
    vla: str
    ckpt: str
    policy_hash: str
    condition: dict  # latency_steps, n_action_steps, max_steps
    choice: dict  # CHOICE_FIELDS of the setting
    reason: str | None  # --retest's reason

    @classmethod
    def of(cls, setting: dict, out: Path, reason: str | None) -> LedgerEntry:
        return cls(datetime.now(UTC).isoformat(timespec="seconds"), out.name, setting["vla"], setting["ckpt"],
                   setting["policy_hash"], condition_of(setting), choice_of(setting), reason)

    def same_run(self, other: LedgerEntry) -> bool:
        return (self.out, self.policy_hash, self.condition, self.choice) == \
            (other.out, other.policy_hash, other.condition, other.choice)


def condition_of(setting: dict) -> dict:
    return {k: setting.get(k) for k in ("latency_steps", "n_action_steps", "max_steps")}


def choice_of(setting: dict) -> dict:
    return {k: setting.get(k) for k in CHOICE_FIELDS}


def conflicts(a: dict, b: dict) -> list[str]:
    """What differs between two choices; a run without DynaWM conflicts with none on DynaWM's fields."""
    if a.get("dynawm") is None or b.get("dynawm") is None:
        a, b = {**a, "dynawm": None}, {**b, "dynawm": None}
    diff = setting_diff({k: v for k, v in a.items() if k != "dynawm"}, {k: v for k, v in b.items() if k != "dynawm"},
                        have_name="then", want_name="now")
    return diff + setting_diff(a.get("dynawm") or {}, b.get("dynawm") or {}, have_name="then", want_name="now",
                               prefix="dynawm.")


def ledger_path(out: Path) -> Path:
    return Path(out).resolve().parent / LEDGER_FILE


def read_ledger(path: Path) -> list[LedgerEntry]:
    """The entries of a ledger file ([] where there is none); a damaged line is an error naming it."""
    if not path.is_file():
        return []
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(LedgerEntry(**json.loads(line)))
        except (json.JSONDecodeError, TypeError) as e:
            raise ValueError(f"{path}:{n} is not a test-ledger entry ({e}); restore the line from its backup or "
                             "remove it by hand, saying so in the next --retest reason") from None
    return out


def check_test_run(setting: dict, out: Path, retest: str | None) -> LedgerEntry:
    """The ledger entry of a test run of ``setting`` into ``out``; :class:`LedgerRefusal` where its choice differs
    from an earlier test run of the same base checkpoint and condition and ``retest`` gives no reason."""
    entry = LedgerEntry.of(setting, Path(out).resolve(), retest)
    earlier = [e for e in read_ledger(ledger_path(out)) if e.policy_hash == entry.policy_hash
               and e.condition == entry.condition]
    clash = next(((e, d) for e in earlier if (d := conflicts(e.choice, entry.choice))), None)
    if any(e.same_run(entry) for e in earlier):
        clash = None  # this very run, resumed (its reason is in the ledger already)
    if clash is not None and not retest:
        e, diff = clash
        raise LedgerRefusal(
            f"{entry.vla} {entry.ckpt} ({short_hash(entry.policy_hash)}) already had a test run at "
            f"K={entry.condition['latency_steps']}, M={entry.condition['n_action_steps']} with another setting "
            f"({'; '.join(diff)}; {e.out}, {e.time}): the test split gives one number per final setting; choose on "
            f"--split val, or pass --retest REASON to run it again (the reason goes into {ledger_path(out)})")
    return entry


def record_test_run(entry: LedgerEntry, out: Path) -> None:
    """Append ``entry`` to the ledger beside ``out`` (once per results directory and choice: a resumed run adds
    nothing), flushed to disk before the first episode runs."""
    path = ledger_path(out)
    if any(e.same_run(entry) for e in read_ledger(path)):
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (json.dumps(entry.__dict__) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def runs_per_checkpoint(entries: list[LedgerEntry]) -> dict[tuple[str, str, str], list[LedgerEntry]]:
    """(vla, ckpt, policy hash) -> its test runs, one per distinct (condition, choice), in ledger order."""
    out: dict[tuple[str, str, str], list[LedgerEntry]] = {}
    for e in entries:
        runs = out.setdefault((e.vla, e.ckpt, e.policy_hash), [])
        if not any((r.condition, r.choice) == (e.condition, e.choice) for r in runs):
            runs.append(e)
    return out


def ledger_counts(results_dirs: list[Path]) -> dict[tuple[str, str, str], list[LedgerEntry]]:
    """:func:`runs_per_checkpoint` over the ledgers beside ``results_dirs`` (each read once)."""
    entries: list[LedgerEntry] = []
    for path in dict.fromkeys(ledger_path(d) for d in results_dirs):
        entries += read_ledger(path)
    return runs_per_checkpoint(entries)


__all__ = ["LEDGER_FILE", "LedgerEntry", "LedgerRefusal", "ledger_counts", "check_test_run", "ledger_path", "read_ledger",
           "record_test_run", "runs_per_checkpoint"]
