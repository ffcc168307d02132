"""``dynagrasp``: the command-line entry point. Each command maps flags onto a library call.

Exit codes: 0 success; 1 a runtime failure; 2 bad input (unknown task, bad path or value).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import typer  # noqa: E402

from cli import cache as cache_cmds  # noqa: E402
from cli import collect as collect_cmds  # noqa: E402
from cli import eval as eval_cmds  # noqa: E402
from cli import sim as sim_cmds  # noqa: E402
from cli import train as train_cmds  # noqa: E402
from cli import verify as verify_cmds  # noqa: E402
from cli.sim import guarded  # noqa: E402

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="DynaGrasp-32 / DynaGrasp-1600 / DynaWM toolkit.",
)
app.command("tasks")(guarded(sim_cmds.tasks))
app.command("render")(guarded(sim_cmds.render))
app.command("collect")(guarded(collect_cmds.collect))
app.command("info")(guarded(collect_cmds.info))
app.command("split-tasks")(guarded(collect_cmds.split_tasks))
app.command("verify")(guarded(verify_cmds.verify))
app.command("finetune-base")(guarded(cache_cmds.finetune_base))
app.command("cache-chunks")(guarded(cache_cmds.cache_chunks))
app.command("cache-frames")(guarded(cache_cmds.cache_frames))
app.command("cache-targets")(guarded(cache_cmds.cache_targets))
app.command("eval")(guarded(eval_cmds.eval_cmd))
app.command("report")(guarded(eval_cmds.report))
app.command("train")(guarded(train_cmds.train))
app.command("probe")(guarded(train_cmds.probe))
app.command("curves")(guarded(train_cmds.curves))


if __name__ == "__main__":  # pragma: no cover
    app()
