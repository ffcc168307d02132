"""``dynagrasp finetune-base`` and ``dynagrasp cache-chunks``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from cli.progress import RichBar
from cli.sim import bad_input, check_out
from dynagrasp_data.policies import policy_help
from dynagrasp_data.registry import UnknownNameError

console = Console()


def _tasks(selector: str) -> list[str]:
    from dynagrasp_data.sim.tasks import select_tasks

    return select_tasks(selector)


def finetune_base(
    vla: str = typer.Option(..., "--vla", help=policy_help(weights=True)),
    ckpt: str = typer.Option("coarse", "--ckpt", help="fine or coarse"),
    root: Path = typer.Option(Path("data/dynagrasp"), "--root", help="collection root"),
    task: str = typer.Option("all", "--task", help="all, a family, a task, or a comma-separated list"),
    out: Path = typer.Option(Path("checkpoints"), "--out", help="checkpoint root"),
    batch_size: int = typer.Option(8, "--batch-size"),
    steps: int = typer.Option(None, "--steps", help="override the epoch budget with a step count"),
    epochs: float = typer.Option(None, "--epochs", help="override the paper's epoch budget"),
    device: str = typer.Option("cpu", "--device"),
    policy_path: str = typer.Option(None, "--policy-path", help="register this checkpoint (dir or hub id) instead"),
    imagenet: bool = typer.Option(False, "--imagenet-backbone", help="ACT/Diffusion: ImageNet ResNet (downloads)"),
    init_from: str = typer.Option(None, "--init-from", help="start the weights from this checkpoint (dir or hub id, "
                                  "e.g. one pretrained on other families; it fixes the architecture)"),
    save_every: int = typer.Option(None, "--save-every", help="checkpoint every N steps; a killed run resumes from the last"),
    keep_checkpoints: int = typer.Option(None, "--keep-checkpoints", help="keep the newest N lerobot checkpoints "
                                         "whole (resumable); older ones keep only their weights (default: all whole)"),
    num_workers: int = typer.Option(0, "--num-workers", help="lerobot-train data-loading workers (raise on a GPU machine)"),
    torch_threads: int = typer.Option(None, "--torch-threads", help="lerobot-train's torch threads (default: one per "
                                      "core; 1 when other jobs share the cores)"),
    resize: int = typer.Option(None, "--resize", help="Diffusion: input resolution in px (e.g. 96; the policy resizes "
                                                       "its 256 px views, recorded in the checkpoint); perceived: the "
                                                       "perception net's (default 96)"),
    down_dims: str = typer.Option(None, "--down-dims", help="Diffusion: U-Net widths, e.g. 128,256,512"),
    sampler: str = typer.Option(None, "--sampler", help="Diffusion: ddpm or ddim at inference (recorded in the "
                                "checkpoint; ddim with --inference-steps 10 is ~6x cheaper a chunk than ddpm's 100)"),
    inference_steps: int = typer.Option(None, "--inference-steps",
                                        help="Diffusion, perceived: denoising steps per chunk (perceived: 20 unless given)"),
    obs_steps: int = typer.Option(None, "--obs-steps", help="Diffusion: observation steps the policy sees (default 1; "
                                  "more trains it as dynagrasp_diffusion)"),
    obs_stride: int = typer.Option(None, "--obs-stride", help="Diffusion: control steps between those observations "
                                   "(default 1; e.g. 10 so that a 64 px view shows the ball move)"),
    instruction: bool = typer.Option(False, "--instruction", help="Diffusion: condition the policy on the episode's "
                                     "instruction (its words; without it a multi-task policy cannot tell which basket "
                                     "is asked for)"),
    lr: float = typer.Option(None, "--lr", help="peak learning rate (lerobot's --policy.optimizer_lr; default: the "
                             "policy's own, e.g. 1e-4 for Diffusion)"),
    eval_every: int = typer.Option(0, "--eval-every", help="lerobot-train evaluates the policy on the training tasks "
                                   "every N steps (--env.type=dynagrasp; 0: never)"),
    eval_episodes: int = typer.Option(2, "--eval-episodes", help="episodes per task of those evaluations"),
    eval_max_steps: int = typer.Option(None, "--eval-max-steps", help="their episode length (default: the task's)"),
    perception_epochs: int = typer.Option(None, "--perception-epochs", help="perceived: the perception net's epochs "
                                          "(default 8 at the fine budget, 1 at coarse)"),
    overwrite: bool = typer.Option(False, "--overwrite"),
) -> None:
    """Fine-tune a base policy with lerobot's training pipeline (paper budgets: coarse 0.5 epoch, fine 2-5)."""
    from dynagrasp_data.cache.finetune import FinetuneConfig, run_finetune

    check_out(out)
    try:
        try:
            dims = None if down_dims is None else tuple(int(d) for d in down_dims.split(","))
        except ValueError:
            raise ValueError(f"--down-dims must be comma-separated integers, e.g. 128,256,512; got {down_dims!r}") from None
        cfg = FinetuneConfig(vla=vla, ckpt=ckpt, root=root, tasks=_tasks(task), out=out, batch_size=batch_size,
                             steps=steps, epochs=epochs, device=device, policy_path=policy_path,
                             imagenet_backbone=imagenet, init_from=init_from, overwrite=overwrite, save_every=save_every,
                             keep_checkpoints=keep_checkpoints,
                             num_workers=num_workers, torch_threads=torch_threads, resize=resize, down_dims=dims,
                             sampler=sampler, inference_steps=inference_steps, obs_steps=obs_steps,
                             obs_stride=obs_stride, instruction=instruction, lr=lr, eval_every=eval_every,
                             eval_episodes=eval_episodes, eval_max_steps=eval_max_steps,
                             perception_epochs=perception_epochs)
        path = run_finetune(cfg, log=console.print)
    except (UnknownNameError, ValueError, FileNotFoundError, FileExistsError) as e:
        raise bad_input(str(e)) from None
    console.print(f"checkpoint: {path}")


def cache_chunks(
    vla: str = typer.Option(..., "--vla", help=policy_help(cacheable=True)),
    ckpt: str = typer.Option("coarse", "--ckpt", help="fine or coarse"),
    policy_path: str = typer.Option(None, "--policy-path", help="checkpoint dir or hub id (default checkpoints/...)"),
    root: Path = typer.Option(Path("data/dynagrasp"), "--root"),
    task: str = typer.Option("all", "--task"),
    out: Path = typer.Option(Path("caches"), "--out", help="folder (store named <vla>-<ckpt>.zarr) or a .zarr path"),
    batch_size: int = typer.Option(16, "--batch-size"),
    num_workers: int = typer.Option(0, "--num-workers", help="frame-decoding workers (raise on a GPU machine)"),
    checkpoints: Path = typer.Option(Path("checkpoints"), "--checkpoints", help="checkpoint root"),
    overwrite: bool = typer.Option(False, "--overwrite", help="rebuild a store made from something else"),
    rows_per_shard: int = typer.Option(None, "--rows-per-shard", help="rows per shard, default 2048 (the unit of "
                                       "resume and of the split between torchrun ranks)"),
    frame_step: int = typer.Option(1, "--frame-step", help="cache every N-th frame of each episode (N times fewer "
                                   "base passes; DynaWM trains on the cached rows)"),
) -> None:
    """Run a frozen base policy once over every frame (or every --frame-step-th); cache its H=10 chunks in a Zarr
    store."""
    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.files import BusyError
    from dynagrasp_data.policies import ChunkShapeError, DamagedCheckpointError, MissingCheckpointError
    from dynagrasp_data.problems import DamagedError
    from dynagrasp_data.stores.chunks import StoreMismatchError, StoreSchemaError

    check_out(out)
    try:
        cfg = CacheConfig(vla=vla, ckpt=ckpt, root=root, tasks=_tasks(task), out=out, policy_path=policy_path,
                          checkpoint_root=checkpoints, batch_size=batch_size, num_workers=num_workers,
                          overwrite=overwrite, frame_step=frame_step,
                          **({"rows_per_shard": rows_per_shard} if rows_per_shard is not None else {}))
    except (UnknownNameError, ValueError) as e:
        raise bad_input(str(e)) from None
    with RichBar(console, f"cache {vla}-{ckpt}", "frames") as bar:
        try:
            result = run_cache(cfg, on_event=bar)
        except ChunkShapeError as e:
            console.print(f"[red]error:[/red] {e}", soft_wrap=True)
            raise typer.Exit(code=1) from None
        except (MissingCheckpointError, DamagedCheckpointError, DamagedError, StoreMismatchError, StoreSchemaError,
                FileNotFoundError, FileExistsError, BusyError, ValueError) as e:  # a bad --policy-path is a ValueError
            raise bad_input(str(e)) from None
    if result.status == "up-to-date":
        console.print(f"{result.store} is up to date ({result.rows} chunks); nothing to do")
    else:
        console.print(f"{result.store}: {result.status}, {result.rows_written} of {result.rows} chunks "
                      f"in {result.seconds:.1f} s ({result.frames_per_s:.1f} frames/s)")


def cache_frames(
    size: int = typer.Option(..., "--size", help="side of the stored frames in px: the DynaWM size's video crop_size"),
    root: Path = typer.Option(Path("data/dynagrasp"), "--root"),
    task: str = typer.Option("all", "--task"),
    out: Path = typer.Option(Path("caches"), "--out", help="folder (store named frames-<S>px.zarr) or a .zarr path"),
    workers: int = typer.Option(1, "--workers", help="processes, each decoding whole datasets"),
    overwrite: bool = typer.Option(False, "--overwrite", help="rebuild a store made from something else"),
    compression: str = typer.Option("none", "--compression",
                                     help="none: raw chunks, ~10x faster to read (9 * S * S bytes a frame); "
                                          "zstd: ~5x smaller, read through Zarr"),
) -> None:
    """Decode every frame's three views once, resized to the model's input size, into a Zarr frame cache."""
    from dynagrasp_data.files import BusyError
    from dynagrasp_data.stores.chunks import StoreMismatchError, StoreSchemaError
    from dynagrasp_data.stores.frames import FramesConfig, run_cache_frames

    check_out(out)
    try:
        cfg = FramesConfig(size=size, root=root, tasks=_tasks(task), out=out, workers=workers, overwrite=overwrite,
                           compression=compression)
    except (UnknownNameError, ValueError) as e:
        raise bad_input(str(e)) from None
    with RichBar(console, f"frames {size}px", "frames") as bar:
        try:
            result = run_cache_frames(cfg, on_event=bar)
        except (StoreMismatchError, StoreSchemaError, FileNotFoundError, FileExistsError, ValueError, BusyError) as e:
            raise bad_input(str(e)) from None
    if result.status == "up-to-date":
        console.print(f"{result.store} is up to date ({result.frames} frames); nothing to do")
    else:
        console.print(f"{result.store}: {result.status}, {result.frames_written} of {result.frames} frames in "
                      f"{result.seconds:.1f} s ({result.frames_written / max(result.seconds, 1e-9):.0f} frames/s), "
                      f"{result.bytes / 1e6:.1f} MB on disk")


def cache_targets(
    root: Path = typer.Option(Path("data/dynagrasp"), "--root"),
    task: str = typer.Option("all", "--task"),
    out: Path = typer.Option(Path("caches"), "--out", help="folder (store named target-state.zarr) or a .zarr path"),
    workers: int = typer.Option(1, "--workers", help="processes, each replaying whole datasets"),
    overwrite: bool = typer.Option(False, "--overwrite", help="rebuild a store made from something else"),
) -> None:
    """Replay every episode (physics only) and store the target's x, y, vx, vy at each frame: privileged labels
    for ``train --aux-target``; never an input of a policy."""
    from dynagrasp_data.files import BusyError
    from dynagrasp_data.stores.chunks import StoreMismatchError, StoreSchemaError
    from dynagrasp_data.stores.targets import ReplayMismatchError, TargetsConfig, run_cache_targets

    check_out(out)
    try:
        cfg = TargetsConfig(root=root, tasks=_tasks(task), out=out, workers=workers, overwrite=overwrite)
    except (UnknownNameError, ValueError) as e:
        raise bad_input(str(e)) from None
    with RichBar(console, "target state", "frames") as bar:
        try:
            result = run_cache_targets(cfg, on_event=bar)
        except (StoreMismatchError, StoreSchemaError, ReplayMismatchError, FileNotFoundError, ValueError,
                BusyError) as e:
            raise bad_input(str(e)) from None
    if result.status == "up-to-date":
        console.print(f"{result.store} is up to date ({result.frames} frames); nothing to do")
    else:
        console.print(f"{result.store}: {result.status}, {result.frames_written} of {result.frames} frames in "
                      f"{result.seconds:.1f} s; replays match the recordings to {result.max_replay_err:.2g}")
