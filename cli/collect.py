"""``dynagrasp collect`` and ``dynagrasp info``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from cli.sim import bad_input, check_out, err
from dynagrasp_data.registry import UnknownNameError

console = Console()


def collect(
    task: str = typer.Option(..., "--task", "-t", help="all, a family, a task name, or a comma-separated list"),
    episodes: int = typer.Option(50, "--episodes", "-n", help="successful episodes to keep per task"),
    root: Path = typer.Option(Path("data/dynagrasp"), "--root", help="one LeRobot dataset per task under it"),
    workers: int = typer.Option(1, "--workers", "-w", help="simulation processes (the writer is the main process)"),
    seed_start: int = typer.Option(0, "--seed-start", help="first collection seed (collection range 0..899,999)"),
    source: str = typer.Option("scripted", "--source",
                               help="scripted (the expert), teleop (keyboard, viewer) or recovery (--dynawm drives, "
                                    "then the expert takes over)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="delete the tasks' existing datasets and start over"),
    vcodec: str = typer.Option("h264", "--vcodec", help="h264 (fast) or av1 (smaller)"),
    commit_every: float = typer.Option(10.0, "--commit-every", help="seconds between durable commits (0: every episode)"),
    dynawm: Path = typer.Option(None, "--dynawm", help="recovery: the DynaWM checkpoint or run that drives first"),
    vla: str = typer.Option("reactive", "--vla", help="recovery: the base policy DynaWM regenerates"),
    ckpt: str = typer.Option("coarse", "--ckpt", help="recovery: the base policy's checkpoint (fine or coarse)"),
    policy_path: str = typer.Option(None, "--policy-path", help="recovery: lerobot checkpoint dir or hub id of the base"),
    checkpoints: Path = typer.Option(Path("checkpoints"), "--checkpoints", help="recovery: base checkpoint root"),
    takeover: str = typer.Option("15:60", "--takeover",
                                 help="recovery: LO:HI, the expert takes over at a step drawn per seed in [LO, HI]"),
    latency_steps: int = typer.Option(0, "--latency-steps", help="recovery: K hold steps before each chunk"),
) -> None:
    """Collect successful episodes into LeRobot datasets (resumable: run it again to continue)."""
    from cli.progress import CollectBars
    from dynagrasp_data.collect.recorder import DatasetError, check_root
    from dynagrasp_data.collect.runner import CollectConfig, collect
    from dynagrasp_data.sim.tasks import select_tasks

    check_out(root, "--root")
    try:
        names = select_tasks(task)
        check_root(root)
        if source == "teleop":
            from dynagrasp_data.collect.teleop import NoDisplayError, check_display

            try:
                check_display()
            except NoDisplayError as e:
                raise ValueError(str(e)) from None
        recovery = None
        if dynawm is not None and source != "recovery":
            raise ValueError("--dynawm drives recovery episodes; pass --source recovery with it")
        if source == "recovery" and dynawm is not None:
            recovery = _recovery_spec(vla, ckpt, dynawm, takeover, latency_steps, policy_path, checkpoints)
        cfg = CollectConfig(
            tasks=names,
            episodes=episodes,
            root=root,
            workers=workers,
            seed_start=seed_start,
            source=source,
            overwrite=overwrite,
            vcodec=vcodec,
            commit_every_s=commit_every,
            recovery=recovery,
        )
    except (UnknownNameError, DatasetError, ValueError, FileNotFoundError) as e:
        raise bad_input(str(e)) from None
    try:
        report = collect(cfg, CollectBars(console))
    except DatasetError as e:
        raise bad_input(str(e)) from None
    except RuntimeError as e:  # a busy root, a worker that kept dying, an expert that cannot solve the task
        err.print(f"[red]error:[/red] {e}", soft_wrap=True)
        raise typer.Exit(code=1) from None
    table = Table(title=f"collected into {root} in {report.seconds:.0f} s")
    for col in ("task", "episodes", "new", "attempts", "failed", "failed total", "seeds", "steps"):
        table.add_column(col, justify="left" if col in ("task", "seeds") else "right")
    for r in report.tasks:
        seeds = f"{r.seeds[0]}..{r.seeds[1]}" if r.seeds else "-"
        table.add_row(
            r.task,
            f"{r.saved}/{r.target}",
            str(r.saved - r.saved_before),
            str(r.attempts),
            str(r.failures),
            str(r.failed_total),
            seeds,
            str(r.steps),
        )
    console.print(table)
    rate = report.steps / max(report.seconds, 1e-9)
    console.print(
        f"{report.steps} control steps simulated ({rate:.0f} steps/s), {report.frames} frames "
        f"({3 * report.frames} images) written"
    )
    if report.stopped:
        console.print("[yellow]stopped early[/yellow]: what was saved is committed; run the same command to continue")
        raise typer.Exit(code=130)


def _recovery_spec(vla, ckpt, dynawm, takeover, latency_steps, policy_path, checkpoints):
    from dynagrasp_data.eval.recovery import RecoverySpec

    parts = takeover.split(":")
    try:
        lo, hi = (int(parts[0]), int(parts[-1])) if len(parts) in (1, 2) else (None, None)
    except ValueError:
        lo = hi = None
    if lo is None:
        raise ValueError(f"--takeover must be LO:HI (control steps, e.g. 15:60) or one step, got {takeover!r}")
    return RecoverySpec.resolve(vla, ckpt, dynawm, (lo, hi), latency_steps=latency_steps, policy_path=policy_path,
                                checkpoint_root=checkpoints)


def split_tasks(
    dataset: Path = typer.Argument(..., help="a LeRobot dataset with dynagrasp's columns (e.g. lerobot-edit-dataset's "
                                             "merge or split of collected datasets)"),
    root: Path = typer.Option(..., "--root", help="the collection root to write, one dataset per task under it"),
) -> None:
    """Lay out a dataset that LeRobot's edit tools wrote as a collection root: one dataset per task at <root>/<task>,
    each with the sidecar `collect` writes (seeds and sources from the dataset's own dynagrasp.* columns)."""
    from dynagrasp_data.collect.layout import split_tasks as split
    from dynagrasp_data.collect.recorder import DatasetError

    check_out(root, "--root")
    if not dataset.is_dir():
        raise bad_input(f"{dataset} is not a directory; pass a LeRobot dataset's folder")
    try:
        parts = split(dataset, root)
    except (DatasetError, ValueError) as e:
        raise bad_input(str(e)) from None
    for task, path in parts.items():
        console.print(f"{task}: {path}")


def info(
    root: Path = typer.Option(Path("data/dynagrasp"), "--root", help="a collection root (one dataset per task)"),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of tables"),
) -> None:
    """Summarize the datasets under a root: episodes, frames, images, tasks, per family, disk size."""
    import json

    from dynagrasp_data.collect.info import summarize

    if root.exists() and not root.is_dir():
        raise bad_input(f"--root {root} is a file, not a directory")
    if not root.is_dir():
        raise bad_input(f"--root {root} does not exist")
    s = summarize(root)
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    if not s["tasks"]:
        console.print(f"no datasets under {root}")
        return
    t = Table(title=f"{root}: {len(s['tasks'])} task datasets")
    for col in ("task", "family", "episodes", "frames", "images", "instructions", "failed", "size", "note"):
        t.add_column(col, justify="left" if col in ("task", "family", "note") else "right")
    for r in s["tasks"]:
        t.add_row(
            r["task"],
            r["family"],
            f"{r['episodes']:,}",
            f"{r['frames']:,}",
            f"{r['images']:,}",
            str(r["instructions"]),
            str(r["failed"]),
            _size(r["bytes"]),
            r["note"],
        )
    console.print(t)
    f = Table(title="per family")
    for col in ("family", "tasks", "episodes", "frames", "images", "size"):
        f.add_column(col, justify="left" if col == "family" else "right")
    for fam, r in s["families"].items():
        f.add_row(fam, str(r["tasks"]), f"{r['episodes']:,}", f"{r['frames']:,}", f"{r['images']:,}", _size(r["bytes"]))
    tot = s["total"]
    f.add_row("total", str(tot["tasks"]), f"{tot['episodes']:,}", f"{tot['frames']:,}", f"{tot['images']:,}", _size(tot["bytes"]))
    console.print(f)
    if "paper" in s:
        p = Table(title="DynaGrasp-1600: this root vs the paper (all 32 tasks present)")
        for col in ("", "here", "paper"):
            p.add_column(col, justify="left" if not col else "right")
        p.add_row("trajectories", f"{tot['episodes']:,}", f"{s['paper']['episodes']:,}")
        p.add_row("steps", f"{tot['frames']:,}", f"~{s['paper']['frames']:,}")
        p.add_row("images", f"{tot['images']:,}", f"~{s['paper']['images']:,}")
        console.print(p)


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GB"
