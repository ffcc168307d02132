"""``dynagrasp eval`` and ``dynagrasp report``."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from cli.sim import bad_input, check_out
from dynagrasp_data.policies import policy_help
from dynagrasp_data.registry import UnknownNameError

console = Console()


class LiveTable:
    """The display of ``run_eval``'s progress events: a rich live table of success per task (and arm)."""

    def __init__(self, console: Console):
        self.console = console
        self.live: Live | None = None

    def __call__(self, event: dict) -> None:
        kind = event["event"]
        if kind == "start":
            self._start(event)
        elif kind == "episode":
            r = event["record"]
            c = self.count.setdefault((r["task"], r["arm"]), [0, 0])
            c[0], c[1] = c[0] + bool(r["success"]), c[1] + 1
            self.live.update(self._table())
        elif kind == "stop" and self.live is not None:
            self.live.update(self._table())
            self.live.stop()
            self.console.print()

    def _start(self, event: dict) -> None:
        from dynagrasp_data.sim.tasks import get_task

        self.cfg, self.arms = SimpleNamespace(**event), event["arms"]
        self.family = {t: get_task(t).family for t in event["tasks"]}
        self.count = {(t, a): [0, 0] for t in event["tasks"] for a in self.arms}  # successes, episodes
        for r in event["records"]:
            if (r["task"], r["arm"]) in self.count:
                c = self.count[(r["task"], r["arm"])]
                c[0], c[1] = c[0] + bool(r["success"]), c[1] + 1
        self.resumed = sum(c[1] for c in self.count.values())
        self.total = event["total"]
        self.t0 = time.monotonic()
        self.live = Live(self._table(), console=self.console, refresh_per_second=4, vertical_overflow="visible")
        self.live.start()

    def _table(self) -> Table:
        done = sum(c[1] for c in self.count.values())
        new = done - self.resumed
        dt = time.monotonic() - self.t0
        rate = new / dt if dt > 0 else 0.0
        eta = f", ETA {(self.total - done) / rate / 60:.1f} min" if rate > 0 and done < self.total else ""
        cfg = self.cfg
        t = Table(title=f"eval {cfg.vla}-{cfg.ckpt} K={cfg.latency_steps} M={cfg.n_action_steps}: {done}/{self.total} "
                        f"episodes, {rate:.2f} episodes/s{eta}")
        t.add_column("task")
        t.add_column("family")
        for a in self.arms:
            t.add_column(f"{a} done", justify="right")
            t.add_column(f"{a} SR %", justify="right")
        if len(self.arms) == 2:
            t.add_column("gain", justify="right")
        rates = {a: [] for a in self.arms}
        for task in cfg.tasks:
            row = [task, self.family[task]]
            sr = {}
            for a in self.arms:
                s, n = self.count[(task, a)]
                sr[a] = 100 * s / n if n else None
                if n:
                    rates[a].append(sr[a])
                row += [f"{n}/{cfg.episodes}", "-" if sr[a] is None else f"{sr[a]:.1f}"]
            if len(self.arms) == 2:
                row.append("-" if None in sr.values() else f"{sr['dynawm'] - sr['base']:+.1f}")
            t.add_row(*row)
        row = ["[bold]all (macro)", ""]
        for a in self.arms:
            n = sum(self.count[(task, a)][1] for task in cfg.tasks)
            row += [str(n), f"{sum(rates[a]) / len(rates[a]):.1f}" if rates[a] else "-"]
        t.add_row(*row, end_section=True)
        return t


def eval_cmd(
    vla: str = typer.Option(..., "--vla", help=policy_help()),
    ckpt: str = typer.Option("coarse", "--ckpt", help="fine or coarse"),
    policy_path: str = typer.Option(None, "--policy-path", help="lerobot checkpoint dir or hub id (default checkpoints/...)"),
    checkpoints: Path = typer.Option(Path("checkpoints"), "--checkpoints", help="checkpoint root"),
    dynawm: Path = typer.Option(None, "--dynawm", help="DynaWM checkpoint dir or `dynagrasp train` run dir"),
    also_base: bool = typer.Option(False, "--also-base", help="with --dynawm, run the base arm on the same seeds too"),
    task: str = typer.Option("all", "--task", "-t", help="all, a family, a task, or a comma-separated list"),
    episodes: int = typer.Option(50, "--episodes", "-n", help="episodes per task (seeds seed-start, seed-start+1, ...)"),
    workers: int = typer.Option(1, "--workers", "-w", help="episode processes (results do not depend on it)"),
    envs_per_worker: int = typer.Option(8, "--envs-per-worker", "-E", help="episodes each process steps in lockstep, "
                                        "the base and DynaWM batched over those that replan (results do not depend "
                                        "on it, up to a batched forward pass's floating point)"),
    latency_steps: int = typer.Option(0, "--latency-steps", help="K: hold steps before a chunk starts executing"),
    n_action_steps: int = typer.Option(5, "--n-action-steps", help="M: chunk actions executed before replanning (1-10)"),
    videos: int = typer.Option(0, "--videos", help="write rollout videos of the first N episodes of every task"),
    out: Path = typer.Option(None, "--out", "-o", help="results directory (default results/<vla>-<ckpt>-<arm>)"),
    split: str = typer.Option("dev", "--split", help="val (seeds 900,000..: choose checkpoints and settings on "
                              "these), dev (1,000,000..: development) or test (2,000,000..: final numbers, one run per "
                              "setting, written to the results root's test ledger)"),
    retest: str = typer.Option(None, "--retest", help="with --split test: the reason a base checkpoint's test run is "
                               "repeated with another setting (written to the ledger)"),
    seed_start: int = typer.Option(None, "--seed-start", help="first seed (default: the split's first)"),
    flow_steps: int = typer.Option(None, "--flow-steps", help="DynaWM Euler steps (default: the checkpoint's)"),
    sampling: str = typer.Option("episode", "--sampling", help="DynaWM noise-start variants: episode (one noise per "
                                                              "episode), fresh (per replan) or zero"),
    gripper: str = typer.Option("hysteresis", "--gripper", help="DynaWM's gripper: hysteresis (a decision, "
                                                                "close >= 0.6, open <= 0.4), raw, or release (the "
                                                                "decision; a release the chunk plans runs at once)"),
    wait_history: bool = typer.Option(False, "--wait-history", help="DynaWM regenerates only once its frame history "
                                      "is real (the base's chunks run before)"),
    base_gripper: str = typer.Option("raw", "--base-gripper", help="the base arm's gripper: raw (its commands, the "
                                     "paper's base), hysteresis (DynaWM's decision: a control) or release (the "
                                     "decision; a release the chunk plans runs at once)"),
    max_steps: int = typer.Option(None, "--max-steps", help="override every task's step limit"),
    torch_threads: int = typer.Option(1, "--torch-threads", help="torch threads per process"),
    device: str = typer.Option("cpu", "--device", help="torch device of the base policy and DynaWM"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace results of another setting in --out"),
    allow_base_mismatch: bool = typer.Option(False, "--allow-base-mismatch",
                                             help="evaluate a DynaWM trained on another base policy's chunks"),
    allow_loop_mismatch: bool = typer.Option(False, "--allow-loop-mismatch",
                                             help="evaluate a DynaWM under another latency K or M than it was "
                                             "trained for (recorded in the results)"),
) -> None:
    """Closed-loop evaluation of a frozen base policy, with or without DynaWM regenerating its chunks (resumable)."""
    from dynagrasp_data.eval.job import EvalConfig, ResultsMismatchError, prepare_eval, run_eval
    from dynagrasp_data.eval.ledger import LedgerRefusal
    from dynagrasp_data.files import BusyError
    from dynagrasp_data.policies import ChunkShapeError, MissingCheckpointError
    from dynagrasp_data.sim.tasks import select_tasks

    if out is not None:
        check_out(out)
    try:
        cfg = EvalConfig(vla=vla, ckpt=ckpt, tasks=select_tasks(task), episodes=episodes, policy_path=policy_path,
                         checkpoint_root=checkpoints, dynawm=dynawm, also_base=also_base, latency_steps=latency_steps,
                         n_action_steps=n_action_steps, workers=workers, envs_per_worker=envs_per_worker,
                         videos=videos, out=out, seed_start=seed_start,
                         split=split, sampling=sampling, gripper=gripper, base_gripper=base_gripper,
                         wait_history=wait_history,
                         flow_steps=flow_steps,
                         max_steps=max_steps, torch_threads=torch_threads, overwrite=overwrite,
                         allow_base_mismatch=allow_base_mismatch, allow_loop_mismatch=allow_loop_mismatch,
                         retest=retest, device=device)
        plan = prepare_eval(cfg)
    except (UnknownNameError, MissingCheckpointError, FileNotFoundError, ValueError) as e:
        raise bad_input(str(e)) from None
    try:
        outcome = run_eval(cfg, plan, on_event=LiveTable(console))
    except (ResultsMismatchError, LedgerRefusal, BusyError) as e:
        raise bad_input(str(e)) from None
    except ChunkShapeError as e:
        console.print(f"[red]error:[/red] {e}", soft_wrap=True)
        raise typer.Exit(code=1) from None
    s = outcome.summary
    for arm, a in s["arms"].items():
        o, tm = a["overall"], a["timing"]
        fams = "  ".join(f"{f} {v:.1f}" for f, v in a["families"].items())
        dyn = f", DynaWM {tm['dynawm_ms_per_chunk']:.1f} ms/chunk ({100 * tm['dynawm_share']:.0f} % of the loop)" \
            if tm["dynawm_ms_per_chunk"] is not None else ""
        console.print(f"[bold]{arm}[/bold]: SR {o['success_rate']:.2f} % over {o['tasks']} tasks "
                      f"({o['successes']}/{o['episodes']} episodes); {fams}")
        console.print(f"  base {tm['base_ms_per_chunk']:.1f} ms/chunk{dyn}; {tm['steps_per_s']:.0f} steps/s per process")
    if "comparison" in s:
        c = s["comparison"]
        console.print(f"gain {c['gain']:+.2f} %, Up/Tie/Down {c['up']}/{c['tie']}/{c['down']} over {c['tasks']} tasks")
    console.print(f"{outcome.ran} episodes run in {outcome.seconds:.0f} s; results in {outcome.out}")
    if outcome.stopped:
        console.print("[yellow]stopped early[/yellow]: run the same command to continue")
        raise typer.Exit(code=130)


def report(
    results: list[Path] = typer.Option(..., "--results", "-r", help="results dir, a folder of them, or episodes.jsonl "
                                       "(repeat for more)"),
    out: Path = typer.Option(Path("reports/eval"), "--out", "-o", help="folder for report.md, report.json, PNG plots"),
    bins: int = typer.Option(6, "--bins", help="target-speed bins"),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="write the PNG plots (matplotlib)"),
    allow_cross_run: bool = typer.Option(False, "--allow-cross-run", help="pair a base arm and a DynaWM arm of two "
                                         "runs (refused by default: a row's arms come from one eval --also-base run; "
                                         "the row is marked)"),
) -> None:
    """The paper's tables (Markdown + JSON) and plots from `dynagrasp eval` results."""
    from rich.markdown import Markdown

    from dynagrasp_data.eval.report import ResultsError, build_report

    if bins < 1:
        raise bad_input(f"--bins must be >= 1, got {bins}")
    check_out(out)
    try:
        rep = build_report(results, out, speed_bins_n=bins, plots=plots, allow_cross_run=allow_cross_run)
    except (ResultsError, ValueError) as e:
        raise bad_input(str(e)) from None
    console.print(Markdown(rep.markdown))
    console.print("wrote " + ", ".join(str(f) for f in rep.files))
