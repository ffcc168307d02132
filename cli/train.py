"""``dynagrasp train``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from cli.progress import RichBar
from cli.sim import bad_input, check_out
from dynagrasp_data.model.config import DEFAULT_VARIANT
from dynagrasp_data.policies import policy_help
from dynagrasp_data.registry import UnknownNameError

console = Console()


def train(
    vla: str = typer.Option(..., "--vla", help="the base policy whose cached chunks DynaWM conditions on; "
                            + policy_help(cacheable=True)),
    ckpt: str = typer.Option("coarse", "--ckpt", help="fine or coarse"),
    root: Path = typer.Option(Path("data/dynagrasp"), "--root", help="collection root (one dataset per task)"),
    task: str = typer.Option("all", "--task", help="all (every dataset under --root), a family, a task, or a list"),
    cache: Path = typer.Option(None, "--cache", help="chunk store (default caches/<vla>-<ckpt>.zarr)"),
    size: str = typer.Option(None, "--size", help="DynaWM size: paper, small, cpu (the CPU recipe), debug (default: paper "
                             "with CUDA, cpu without)"),
    variant: str = typer.Option(DEFAULT_VARIANT, "--variant",
                                help="direct-start (default: flow from the base chunk, no action encoder; measured "
                                     "best here), residual (flow from the base chunk, Mamba-3 action encoder), full "
                                     "(the paper's noise start), no-vision, no-base-chunk"),
    frame_stride: int = typer.Option(None, "--frame-stride",
                                     help="control steps between history frames (default: the size's recipe, cpu 3; "
                                     "1 = the paper)"),
    motion: str = typer.Option(None, "--motion", help="video input per frame: none (RGB, the paper) or diff (RGB and "
                               "the difference from the oldest history frame; from-scratch encoders; default: the size's)"),
    video_weights: str = typer.Option(None, "--video-weights", help="the video encoder's starting weights: the "
                                      "size's (default; paper: the pretrained V-JEPA 2 ViT-L hub id), random (the "
                                      "architecture, random weights, no download), or a local V-JEPA 2 directory"),
    frames: Path = typer.Option(None, "--frames", help="frame cache (default frames-<S>px.zarr beside --cache, if "
                                                       "there; else frames are decoded from the videos)"),
    latency_steps: int = typer.Option(0, "--latency-steps", help="K of the closed loop to train for: targets start K "
                                      "steps after the observation and catch up the held steps' motion"),
    frame_cache: bool = typer.Option(True, "--frame-cache/--no-frame-cache",
                                     help="--no-frame-cache: decode the videos even where a frame cache is there"),
    steps: int = typer.Option(None, "--steps", help="optimizer steps (default: the size's recipe, cpu: 1,500 of a 4,500-step "
                              "schedule; others 30,000)"),
    schedule_steps: int = typer.Option(None, "--schedule-steps", help="length of the LR schedule the steps follow "
                                       "(default: the size's recipe, else --steps)"),
    batch_size: int = typer.Option(32, "--batch-size", help="samples per step and process"),
    lr: float = typer.Option(None, "--lr", help="peak learning rate (AdamW; default: the size's recipe, cpu 3e-4, "
                             "others 1e-4)"),
    weight_decay: float = typer.Option(0.01, "--weight-decay"),
    takeover_skip: int = typer.Option(0, "--takeover-skip", help="recovery episodes: the first K expert frames after "
                                      "the takeover are history only, not targets"),
    aux_target: float = typer.Option(0.0, "--aux-target", help="weight of an auxiliary loss asking the video tokens "
                                     "for the target's x, y, vx, vy (privileged labels of `dynagrasp cache-targets`, "
                                     "training only; beyond the paper; 0: none)"),
    targets: Path = typer.Option(None, "--targets", help="target-state store (default target-state.zarr beside --cache)"),
    precision: str = typer.Option(None, "--precision", help="bf16 (autocast, as on CUDA) or no (fp32); default bf16 "
                                  "where CUDA supports it, fp32 elsewhere"),
    torch_threads: int = typer.Option(None, "--torch-threads", help="torch threads (default: one per core; 1 when "
                                      "other jobs share the cores, where a full thread pool runs several times slower)"),
    ema: float = typer.Option(0.0, "--ema", help="decay of a moving average of the weights that checkpoints and "
                              "validations use (e.g. 0.999; 0: none)"),
    warmup_steps: int = typer.Option(None, "--warmup-steps", help="linear warm-up (default min(1000, steps / 20))"),
    grad_clip: float = typer.Option(1.0, "--grad-clip", help="global gradient L2-norm limit"),
    out: Path = typer.Option(None, "--out", help="run directory (default runs/<vla>-<ckpt>-<variant>)"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from its last checkpoint"),
    init_from: str = typer.Option(None, "--init-from", help="fine-tune: start from this DynaWM checkpoint or run "
                                  "(weights and normalisers; fresh optimizer and schedule)"),
    seed: int = typer.Option(0, "--seed", help="model initialisation, data order and flow noise"),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="episodes held out per dataset (0: none)"),
    val_every: int = typer.Option(1000, "--val-every", help="steps between validations"),
    val_samples: int = typer.Option(256, "--val-samples", help="validation samples (fixed, evenly spaced)"),
    save_every: int = typer.Option(1000, "--save-every", help="steps between checkpoints"),
    keep_checkpoints: int = typer.Option(2, "--keep-checkpoints", help="checkpoints kept (the newest); more let a "
                                                                     "closed-loop validation choose among them"),
    log_every: int = typer.Option(10, "--log-every", help="steps between metrics records"),
    num_workers: int = typer.Option(2, "--num-workers", help="DataLoader processes decoding video (0: in-process)"),
    norm_eps: float = typer.Option(1e-3, "--norm-eps", help="floor of the normalisers' std (action and state units)"),
    stop_after: int = typer.Option(None, "--stop-after", help="end this invocation after this step (resume later)"),
    closed_loop_every: int = typer.Option(0, "--closed-loop-every", help="steps between closed-loop validations on "
                                          "the validation seeds (0: none); checkpoints/best is the best of them"),
    closed_loop_episodes: int = typer.Option(2, "--closed-loop-episodes", help="closed-loop validation episodes per task"),
    closed_loop_latency: int = typer.Option(None, "--closed-loop-latency",
                                            help="K of the closed-loop validation (default: --latency-steps)"),
    closed_loop_workers: int = typer.Option(2, "--closed-loop-workers", help="episode processes of the validation"),
) -> None:
    """Train DynaWM on one base policy's cached chunks and the demonstrations (resumable; multi-process with
    `torchrun --nproc-per-node N -m cli.main train ...`)."""
    from dynagrasp_data.model.train import TrainConfig, TrainJob, resolve_tasks
    from dynagrasp_data.stores.chunks import StoreMismatchError, StoreSchemaError

    if out is not None:
        check_out(out)
    try:
        cfg = TrainConfig(vla=vla, ckpt=ckpt, root=root, tasks=resolve_tasks(root, task), cache=cache, size=size,
                          variant=variant, frame_stride=frame_stride, motion=motion, video_weights=video_weights,
                          frames=frames,
                          frame_cache=frame_cache, latency_steps=latency_steps, steps=steps, schedule_steps=schedule_steps,
                          batch_size=batch_size,
                          lr=lr, weight_decay=weight_decay, ema=ema, takeover_skip=takeover_skip,
                          aux_target=aux_target, targets=targets,
                          warmup_steps=warmup_steps, grad_clip=grad_clip, out=out, resume=resume, init_from=init_from, seed=seed,
                          val_fraction=val_fraction, val_every=val_every, val_samples=val_samples, save_every=save_every,
                          keep_checkpoints=keep_checkpoints,
                          log_every=log_every, num_workers=num_workers, torch_threads=torch_threads, precision=precision,
                          norm_eps=norm_eps,
                          stop_after=stop_after,
                          closed_loop_every=closed_loop_every, closed_loop_episodes=closed_loop_episodes,
                          closed_loop_latency=closed_loop_latency, closed_loop_workers=closed_loop_workers)
        from dynagrasp_data.eval.job import closed_loop_validation

        job = TrainJob(cfg, closed_loop_validation if cfg.closed_loop_every else None)
    except (UnknownNameError, StoreMismatchError, StoreSchemaError, ValueError, FileNotFoundError, FileExistsError) as e:
        raise bad_input(str(e)) from None
    if not job.is_main:
        job.run()
        return
    console.print(f"video: {'frame cache ' + str(job.frames) if job.frames else 'decoded from the videos'}"
                  if job.vision else "video: none (variant without vision)")
    notes = {"train": "loss -", "val": ""}  # the bar's text: the last train and val records
    with RichBar(console, f"train {cfg.out.name}", "steps", note=True) as bar:

        def on_event(rec: dict) -> None:
            bar(rec)
            kind = rec["event"]
            if kind == "start":
                bar.console.print(f"{rec['train_samples']} training / {rec['val_samples']} held-out samples, "
                                  f"steps {rec['done']} -> {rec['end']} of {rec['total']}, run {cfg.out}")
            elif kind == "train":
                notes["train"] = f"loss {rec['loss']:.4f}  lr {rec['lr']:.2e}"
                bar.note("  ".join(notes.values()))
            elif kind == "closed_loop":
                bar.console.print(f"step {rec['step']}: closed loop on the validation seeds (K = {rec['latency_steps']}, "
                                  f"{rec['episodes']} episodes): base + DynaWM {100 * rec['success_dynawm']:.1f} % vs "
                                  f"base {100 * rec['success_base']:.1f} % ({rec['seconds']:.0f} s)")
            elif kind == "val":
                notes["val"] = f"val {rec['val_loss']:.4f}  err {rec['err_dynawm']:.4f} (base {rec['err_base']:.4f})"
                bar.note("  ".join(notes.values()))
                sw = rec["grip_switch_acc_dynawm"]
                bar.console.print(f"step {rec['step']}: validation ({rec['on']} episodes, {rec['samples']} samples) "
                                  f"loss {rec['val_loss']:.4f}; DynaWM vs base chunk: position "
                                  f"{rec['pos_mm_dynawm']:.2f} vs {rec['pos_mm_base']:.2f} mm, rotation "
                                  f"{rec['rot_mrad_dynawm']:.2f} vs {rec['rot_mrad_base']:.2f} mrad, gripper decision "
                                  f"{100 * rec['grip_acc_dynawm']:.1f} vs {100 * rec['grip_acc_base']:.1f} %"
                                  + (f" ({100 * sw:.1f} vs {100 * rec['grip_switch_acc_base']:.1f} % where it "
                                     "switches)" if sw is not None else "")
                                  + (f"; motion in the history moves the chunk {rec['motion_mm']:.3f} mm per step"
                                     if rec.get("motion_mm") is not None else "")
                                  + ("; target head R^2 " + ", ".join(f"{k} {v:.2f}" for k, v in rec["aux_r2"].items())
                                     if rec.get("aux_r2") else ""))

        result = job.run(on_event)
    if result.status == "up-to-date":
        console.print(f"{result.run_dir} is already trained to step {result.step}; nothing to do")
    else:
        console.print(f"{result.status} to step {result.step}; checkpoint {result.checkpoint}")


def probe(
    dynawm: Path = typer.Option(..., "--dynawm", help="DynaWM checkpoint dir or `dynagrasp train` run dir"),
    root: Path = typer.Option(Path("data/dynagrasp"), "--root", help="collection root"),
    task: str = typer.Option("all", "--task", help="all (every dataset under --root), a family, a task, or a list"),
    frames: Path = typer.Option(Path("caches/frames-128px.zarr"), "--frames", help="frame cache at the model's size"),
    every: int = typer.Option(4, "--every", help="probe every N-th frame"),
    max_episodes: int = typer.Option(None, "--max-episodes", help="per task (default: all)"),
    out: Path = typer.Option(None, "--out", help="write the result as JSON here"),
) -> None:
    """Linear probe: do DynaWM's visual tokens carry the target's position and velocity (vs the state alone)?"""
    import json

    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.model.dynawm import MissingDynaWMError, find_dynawm_dir
    from dynagrasp_data.model.probe import FEATURES, TARGETS, collect, run_probe
    from dynagrasp_data.model.train import resolve_tasks
    from dynagrasp_data.stores.chunks import StoreMismatchError, StoreSchemaError

    if every < 1:
        raise bad_input(f"--every must be >= 1, got {every}")
    if out is not None:
        check_out(out, is_dir=False)
    try:
        ckpt = find_dynawm_dir(dynawm)
        data = collect(ckpt, dataset_refs(root, resolve_tasks(root, task)), frames, every, max_episodes)
    except (UnknownNameError, MissingDynaWMError, StoreMismatchError, StoreSchemaError, FileNotFoundError,
            ValueError) as e:
        raise bad_input(str(e)) from None
    result = {"checkpoint": str(ckpt), **run_probe(data)}
    console.print(f"probe of {ckpt}: {result['frames']} frames of {result['episodes']} episodes "
                  f"({result['test_episodes']} held out); R^2 on the held-out episodes:")
    console.print("features      " + "  ".join(f"{t:>6}" for t in TARGETS))
    for f in FEATURES:
        console.print(f"{f:<13} " + "  ".join(f"{result['r2'][f][t]:6.3f}" for t in TARGETS))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))


def curves(
    run: Path = typer.Argument(..., help="a `dynagrasp train` run directory (its metrics.jsonl)"),
    out: Path = typer.Option(None, "--out", help="the PNG to write (default: <run>/curves.png)"),
) -> None:
    """Plot a DynaWM run's training curves: loss, open-loop validation per channel, closed-loop success."""
    from dynagrasp_data.model.train.curves import plot_training_curves

    out = out if out is not None else run / "curves.png"
    check_out(out, "--out", is_dir=False)
    if out.suffix.lower() != ".png":
        raise bad_input(f"--out {out}: the curves are a .png")
    try:
        path = plot_training_curves(run, out)
    except (FileNotFoundError, ValueError) as e:
        raise bad_input(str(e)) from None
    console.print(f"curves of {run}: {path}")

