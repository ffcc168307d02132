"""Training curves of one ``dynagrasp train`` run, as one PNG (``dynagrasp curves``): the flow-matching loss, the
open-loop validation per channel and the closed-loop validation success against steps, DynaWM next to the raw base
chunk, and (runs that log them) ``motion_mm``, how much the chunk depends on the motion in the history, and
``aux_r2``, the target head's held-out R^2 per field (``--aux-target``)."""

from __future__ import annotations

import json
from pathlib import Path


def plot_training_curves(run: Path, out: Path) -> Path:
    """Write the curves of the run directory ``run`` (its ``metrics.jsonl``) as one PNG at ``out``; returns it.
    FileNotFoundError where the run has no metrics, ValueError where they hold no training step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run, out = Path(run), Path(out)
    metrics = run / "metrics.jsonl"
    if not metrics.is_file():
        raise FileNotFoundError(f"{metrics} does not exist: pass a `dynagrasp train` run directory")
    recs = []
    for ln in metrics.read_text().splitlines():
        try:
            recs.append(json.loads(ln))
        except json.JSONDecodeError:  # a line cut short by a kill
            continue
    train = [r for r in recs if r.get("event") == "train"]
    if not train:
        raise ValueError(f"{metrics} holds no training step yet")
    val = [r for r in recs if r.get("event") == "val"]
    loop = [r for r in recs if r.get("event") == "closed_loop"]
    motion = [r for r in val if r.get("motion_mm") is not None]
    aux = [r for r in val if r.get("aux_r2")]
    panels = 4 + bool(motion) + bool(aux)
    fig, ax = plt.subplots(1, panels, figsize=(4.2 * panels, 3.6))
    ax[0].plot([r["step"] for r in train], [r["loss"] for r in train], lw=0.8)
    ax[0].set(title="flow-matching loss (train)", xlabel="step", yscale="log")
    for a, key, title in ((ax[1], "pos_mm", "position error per step (mm)"),
                          (ax[2], "grip_switch_acc", "gripper decision where the demo switches")):
        for arm, style in (("dynawm", "-o"), ("base", "--")):
            a.plot([r["step"] for r in val], [r[f"{key}_{arm}"] for r in val], style, label=arm)
        a.set(title=f"{title} (val episodes)", xlabel="step")
        a.legend()
    for arm, style in (("dynawm", "-o"), ("base", "--")):
        ax[3].plot([r["step"] for r in loop], [100 * r[f"success_{arm}"] for r in loop], style, label=arm)
    n = loop[0]["episodes"] if loop else 0
    ax[3].set(title=f"closed loop, validation seeds ({n} episodes)", xlabel="step", ylabel="success (%)")
    ax[3].legend()
    if motion:
        ax[4].plot([r["step"] for r in motion], [r["motion_mm"] for r in motion], "-o")
        ax[4].set(title="motion_mm: chunk change, static history", xlabel="step")
    if aux:
        a = ax[-1]
        for field in aux[-1]["aux_r2"]:
            pts = [(r["step"], r["aux_r2"][field]) for r in aux if r["aux_r2"].get(field) is not None]
            a.plot([p[0] for p in pts], [p[1] for p in pts], "-o", label=field)
        a.set(title="target head R^2 (val episodes)", xlabel="step", ylim=(0, 1))
        a.legend()
    fig.suptitle(run.name)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

