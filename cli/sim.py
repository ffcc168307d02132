"""``dynagrasp tasks`` and ``dynagrasp render``."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from dynagrasp_data.registry import UnknownNameError

console = Console()
err = Console(stderr=True)


def bad_input(message: str) -> typer.Exit:
    err.print(f"[red]error:[/red] {message}", soft_wrap=True)  # one line, whatever the width
    return typer.Exit(code=2)


def guarded(command):
    """A command with the CLI's one error path for a full disk: an ``OSError`` ENOSPC / EDQUOT anywhere becomes a
    one-line message and exit 2 (every store, dataset and checkpoint is written atomically or journaled, so what
    was written before stays whole and the same command continues)."""
    import errno
    import functools

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            where = f" writing {e.filename}" if e.filename else ""
            raise bad_input(f"no space left on the device{where}: free some space or write elsewhere (--out / --root),"
                            " then run the same command again (train: with --resume) to continue") from None

    return run


def check_out(path: Path, flag: str = "--out", is_dir: bool = True) -> None:
    """Raise bad input when ``path`` cannot be written: it (a directory output) or one of its parents is a file, or
    nothing can be created in its nearest existing folder (a read-only or system path), found by creating and
    removing a probe folder there."""
    import tempfile

    if is_dir and path.is_file():
        raise bad_input(f"{flag} {path} is a file, not a directory; pick another {flag}")
    for parent in (path, *path.parents) if is_dir else path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise bad_input(f"{flag} {path}: {parent} is a file, not a directory; pick another {flag}")
            try:
                Path(tempfile.mkdtemp(prefix=".dynagrasp-probe-", dir=parent)).rmdir()
            except OSError as e:
                raise bad_input(f"{flag} {path}: nothing can be written in {parent} ({e.strerror}); pick another "
                                f"{flag}") from None
            break


def tasks(
    family: str = typer.Option("all", "--task", "-t", help="all, a family, a task name, or a comma-separated list"),
    as_json: bool = typer.Option(False, "--json", help="print a JSON list instead of a table"),
) -> None:
    """List the DynaGrasp-32 tasks."""
    from dynagrasp_data.sim.tasks import get_task, select_tasks

    try:
        names = select_tasks(family)
    except UnknownNameError as e:
        raise bad_input(str(e)) from None
    specs = [get_task(n) for n in names]
    if as_json:
        rows = [
            {
                "name": s.name,
                "family": s.family,
                "instruction": s.instruction,
                "max_steps": s.max_steps,
                "objects": [o.noun() for o in s.objects],
                "targets": [s.objects[i].noun() for i in s.targets],
                "baskets": [b.color for b in s.baskets],
                "motion": s.motion,
                "success": s.success.kind,
                "ordered": s.success.ordered,
            }
            for s in specs
        ]
        typer.echo(json.dumps(rows, indent=2))
        return
    table = Table(title=f"DynaGrasp-32 ({len(specs)} tasks)")
    for col in ("name", "family", "instruction", "objects", "motion", "steps"):
        table.add_column(col, overflow="fold")
    for s in specs:
        objs = ", ".join(o.noun() + ("" if o.is_target else " (distractor)") for o in s.objects)
        table.add_row(s.name, s.family, s.instruction, objs, s.motion, str(s.max_steps))
    console.print(table)


def render(
    task: str = typer.Option(..., "--task", "-t", help="task name, e.g. obstacle-2"),
    seed: int = typer.Option(0, "--seed"),
    out: Path = typer.Option(Path("preview.png"), "--out", "-o", help=".png (one frame) or .mp4 (a short rollout)"),
    steps: int = typer.Option(90, "--steps", help="control steps in an .mp4"),
    quality: bool = typer.Option(False, "--quality", help="full meshes, shadows, multisampling (slower)"),
) -> None:
    """Render the three camera views of a task, tiled (front | side | wrist)."""
    from dynagrasp_data.sim.media import render_preview
    from dynagrasp_data.sim.tasks import get_task

    try:
        get_task(task)
    except UnknownNameError as e:
        raise bad_input(str(e)) from None
    if out.suffix.lower() not in (".png", ".mp4"):
        raise bad_input(f"--out must end in .png or .mp4, got {out.name!r}")
    if steps <= 0:
        raise bad_input(f"--steps must be positive, got {steps}")
    if seed < 0:
        raise bad_input(f"--seed must be >= 0, got {seed}")
    check_out(out, is_dir=False)
    path = render_preview(task, seed, out, steps=steps, quality=quality)
    console.print(f"wrote {path}")
