"""The report's plots (matplotlib): per-family bars, success against the target's speed."""

from __future__ import annotations

from pathlib import Path

from dynagrasp_data.eval.report.stats import family_rates, pct
from dynagrasp_data.eval.report.systems import System
from dynagrasp_data.eval.report.tables import Labels, _system_name, speed_curve
from dynagrasp_data.sim.tasks.spec import FAMILIES


def plot_families(systems: list[System], path: Path, labels: Labels) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    settings = list(dict.fromkeys(s.setting for s in systems))
    if not settings:
        return None
    cols = min(2, len(settings))
    rows = -(-len(settings) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 3.6 * rows), squeeze=False)
    for ax, k in zip(axes.flat, settings, strict=False):
        mine = [s for s in systems if s.setting == k]
        fams = [f for f in FAMILIES if any(r["family"] == f for s in mine for r in s.records)]
        x = np.arange(len(fams))
        w = 0.8 / len(mine)
        for i, s in enumerate(mine):
            fr = family_rates(s.stats)
            vals = [pct(fr.get(f)) or 0.0 for f in fams]
            bars = ax.bar(x + (i - (len(mine) - 1) / 2) * w, vals, w, label=s.label)
            ax.bar_label(bars, fmt="%.0f", fontsize=7)
        ax.set_xticks(x, [f.capitalize() for f in fams])
        ax.set_ylim(0, 100)
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"{labels.setting(k)} {k.ckpt}")
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(settings):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_speed(systems: list[System], edges: list[float], path: Path, labels: Labels) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not edges:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    settings = list(dict.fromkeys(s.setting for s in systems))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for s in systems:
        curve = speed_curve(s.records, edges)
        xs = [(c["lo"] + c["hi"]) / 2 for c in curve if c["success_rate"] is not None]
        ys = [c["success_rate"] for c in curve if c["success_rate"] is not None]
        variants = [v.variant for v in systems if v.setting == s.setting and v.arm == "dynawm"]
        marker = "o" if s.arm == "base" else "so^vD"[variants.index(s.variant) % 5]
        ax.plot(xs, ys, marker=marker, linestyle="--" if s.arm == "base" else "-",
                color=colors[settings.index(s.setting) % len(colors)], label=_system_name(s, labels))
    ax.set_xlabel("first target's drawn speed (m/s)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
