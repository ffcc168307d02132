"""Training curves of one `dynagrasp train` run: open-loop validation per channel and closed-loop validation success
against steps, DynaWM next to the raw base chunk, and (runs that log them) ``motion_mm``, how much the chunk depends
on the motion in the history, and ``aux_r2``, the target head's held-out R^2 per field (``--aux-target``), as one PNG.

    .venv/bin/python scripts/plot_run.py runs/reactive-coarse-residual docs/img/measured/curves.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(run: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln]
    train = [r for r in recs if r["event"] == "train"]
    val = [r for r in recs if r["event"] == "val"]
    loop = [r for r in recs if r["event"] == "closed_loop"]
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


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
