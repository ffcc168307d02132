"""A ``lerobot-train`` run directory as ``finetune-base`` keeps it: the setting it was started with, its spans of
training time, its checkpoints (thinned as it runs, the last one found for a resume) and the environment the
subprocess runs in (offline, its thread count)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import threading
import time
from pathlib import Path

from dynagrasp_data.files import write_json

#: lerobot-train flags a resumed run may change: the step budget (a longer run continues a shorter one), the
#: checkpoint and log intervals, the device, the data-loading workers.
RESUME_FLAGS = ("--steps=", "--save_freq=", "--log_freq=", "--policy.device=", "--num_workers=")
#: Written beside the run directory before lerobot-train starts: the datasets (with fingerprints) and the flags a
#: resumed run must share.
SETTING_FILE = "run_setting.json"


#: Beside the run directory: one span per ``lerobot-train`` invocation of the run (unix ``started``/``ended``,
#: ``from_step``/``to_step``), so that a checkpoint trained over several sessions reports its whole wall time.
SPANS_FILE = "training_spans.json"
clock = time.time  # the wall clock of the spans (a test sets it)


def training_spans(dest: Path, resume: tuple[int, Path] | None, t0: float) -> list[dict]:
    """The run's spans so far plus this invocation's (open), written to ``SPANS_FILE``. A fresh run starts a new
    list. An earlier invocation left open (killed) is closed at the checkpoint this one resumes from: the time
    after it produced nothing the final model descends from (a span that saved no checkpoint counts zero)."""
    path = dest / SPANS_FILE
    spans = json.loads(path.read_text()) if resume is not None and path.is_file() else []
    for s in spans:
        if s.get("ended") is None:
            saved = (resume[1] / "training_state" / "training_step.json").stat().st_mtime
            produced = s["started"] <= saved and resume[0] > s["from_step"]
            s.update(ended=saved if produced else s["started"], to_step=resume[0] if produced else s["from_step"])
    spans.append({"started": t0, "from_step": 0 if resume is None else resume[0], "ended": None, "to_step": None})
    write_json(path, spans)
    return spans


THIN_EVERY_S = 30.0  # how often a running fine-tune thins its older checkpoints (``--keep-checkpoints``)


def saved_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, directory) of every lerobot-train checkpoint in ``run_dir`` that is whole and saved, oldest first.
    lerobot writes ``training_state/training_step.json`` first and re-points ``checkpoints/last`` (unlink +
    symlink) only after the whole checkpoint is written, so a checkpoint newer than ``last`` is still being
    written (or was cut short by a kill) and is left out; with ``last`` missing (a kill between unlink and symlink)
    the newest one is whole. Thinned checkpoints (no training state) are left out."""
    found = []
    for d in (run_dir / "checkpoints").glob("[0-9]*"):
        state = d / "training_state" / "training_step.json"
        try:
            if d.is_dir() and (d / "pretrained_model" / "train_config.json").is_file():
                found.append((int(json.loads(state.read_text())["step"]), d.resolve()))
        except (OSError, ValueError, KeyError):  # no training state (thinned), or one still being written
            continue
    last = run_dir / "checkpoints" / "last"
    try:
        newest = int(json.loads((last / "training_state" / "training_step.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        newest = None
    return sorted(f for f in found if newest is None or f[0] <= newest)


def thin_checkpoints(run_dir: Path, keep: int) -> list[Path]:
    """Drops the optimiser state (``training_state/``) of every saved lerobot checkpoint in ``run_dir`` but the
    newest ``keep``; their weights (``pretrained_model/``) stay. A checkpoint still being written is never
    counted among the newest (:func:`saved_checkpoints`). Returns the thinned checkpoint directories."""
    thinned = []
    for _step, d in saved_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(d / "training_state")
        thinned.append(d)
    return thinned


@contextlib.contextmanager
def thinning(run_dir: Path, keep: int | None):
    """While the block runs (lerobot-train), thin ``run_dir``'s checkpoints every :data:`THIN_EVERY_S` seconds in a
    background thread, and once more at the end, so that a long run never holds more than ``keep`` optimiser
    states (plus the one being written). ``keep`` None: nothing is thinned."""
    if keep is None:
        yield
        return
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(THIN_EVERY_S):
            thin_checkpoints(run_dir, keep)

    thread = threading.Thread(target=watch, name="thin-checkpoints", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        thin_checkpoints(run_dir, keep)


def last_checkpoint(run_dir: Path) -> tuple[int, Path] | None:
    """(step, directory) of the newest saved ``lerobot-train`` checkpoint in ``run_dir`` (:func:`saved_checkpoints`),
    None when there is none."""
    saved = saved_checkpoints(run_dir)
    return saved[-1] if saved else None


def resume_checkpoint(run_dir: Path, setting_file: Path, cmd: list[str], setting: dict,
                       steps: int) -> tuple[int, Path] | None:
    """(step, checkpoint directory) of an interrupted ``lerobot-train`` run in ``run_dir`` that this fine-tune
    can continue, None when there is no checkpoint. A run of another setting (other datasets or their content,
    batch size, policy, flags) or one already past ``steps`` is refused, never resumed into or deleted."""
    last = last_checkpoint(run_dir)
    if last is None:
        return None
    step, ckpt = last
    if setting_file.is_file():
        theirs = json.loads(setting_file.read_text())
        differ = ["datasets"] if theirs.get("datasets") != setting["datasets"] else []
        differ += ["init-from"] if theirs.get("init_from") != setting.get("init_from") else []
        their_cmd = {a for a in theirs.get("command", []) if not a.startswith(RESUME_FLAGS)}
        differ += sorted({a.split("=", 1)[0].lstrip("-") for a in their_cmd ^ set(setting["command"])})
    else:  # a run started before the setting was recorded: compare what lerobot saved
        saved = json.loads((ckpt / "pretrained_model" / "train_config.json").read_text())
        wanted = dict(a[2:].split("=", 1) for a in cmd if a.startswith("--") and "=" in a)
        have = {"dataset.repo_id": saved.get("dataset", {}).get("repo_id"), "batch_size": str(saved.get("batch_size")),
                "policy.type": (saved.get("policy") or {}).get("type")}
        differ = [k for k, v in have.items() if k in wanted and wanted[k] != v]
        if setting.get("init_from") and (saved.get("policy") or {}).get("pretrained_path") is None:
            differ.append("init-from")  # a run from scratch, asked to go on from a checkpoint
    if differ:
        raise FileExistsError(f"{run_dir} holds an interrupted fine-tune of another setting ({', '.join(differ)}); "
                              "pass --overwrite to start over")
    if step > steps:
        raise FileExistsError(f"{run_dir} holds a fine-tune already at step {step}, past the {steps} asked for; "
                              "pass --overwrite to start over, or ask for at least that many steps")
    return step, ckpt


def offline_env(torch_threads: int | None = None) -> dict[str, str]:
    """lerobot-train's environment: ours, W&B off, and ``torch_threads`` as its OpenMP/MKL thread count."""

    env = dict(os.environ)
    env.setdefault("WANDB_MODE", "disabled")
    if torch_threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(torch_threads)
    return env

