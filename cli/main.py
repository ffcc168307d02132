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

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="DynaGrasp-32 / DynaGrasp-1600 / DynaWM toolkit.",
)
app.command("tasks")(sim_cmds.tasks)
app.command("render")(sim_cmds.render)
app.command("collect")(collect_cmds.collect)
app.command("info")(collect_cmds.info)
app.command("verify")(verify_cmds.verify)
app.command("finetune-base")(cache_cmds.finetune_base)
app.command("cache-chunks")(cache_cmds.cache_chunks)
app.command("cache-frames")(cache_cmds.cache_frames)
app.command("eval")(eval_cmds.eval_cmd)
app.command("report")(eval_cmds.report)
app.command("train")(train_cmds.train)
app.command("probe")(train_cmds.probe)


if __name__ == "__main__":  # pragma: no cover
    app()
