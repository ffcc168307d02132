"""``dynagrasp verify``: integrity checks of datasets, collection roots, chunk stores and frame caches."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.sim import bad_input


def verify(
    paths: list[Path] = typer.Argument(..., help="datasets, collection roots, chunk stores (.zarr) or frame caches"),
    full: bool = typer.Option(False, "--full", help="also decode each episode's last video frame and read every "
                                                    "frame of a frame cache (slow)"),
) -> None:
    """Check that each PATH is intact: files present and readable, counts consistent, stores complete and finite.

    Exit 0 when everything is intact, 1 when something is damaged (each problem listed with its repair)."""
    from dynagrasp_data.verify import check_path

    found = []
    for p in paths:
        if not p.exists():
            raise bad_input(f"{p} does not exist")
        try:
            kind, problems = check_path(p, full=full)
        except ValueError as e:
            raise bad_input(str(e)) from None
        found += problems
        typer.echo(f"{p}: {kind}, " + ("intact" if not problems else f"{len(problems)} problem(s)"))
    for pr in found:  # plain lines (no table): a path must stay whole to be copied
        typer.echo(f"damaged: {pr.path}\n  problem: {pr.what}\n  repair:  {pr.fix}")
    if found:
        raise typer.Exit(code=1)
