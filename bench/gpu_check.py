"""One prepared GPU check: what a GPU user's first runs of the paper-size DynaWM cost, in one script (< 10 minutes).

On ``--device`` (default ``cuda``), with the paper size built from the V-JEPA 2 ViT-L configuration and random
weights (``--video-weights random``: nothing is downloaded), it measures

1. training: samples/s of the training step (the loss ``train`` optimises, backward, AdamW) at batch 8, 16 and 32 in
   bf16 autocast, as ``train`` runs on CUDA (and fp32 at the middle batch, for the ratio), with the peak GPU memory;
2. closed-loop chunks: ``generate`` latency at batch 1 and 16 (median of ``--repeats``), bf16 autocast, and the
   per-sample ratio (what lockstep evaluation buys on this device);
3. a VLA's chunk: ``--smolvla PATH`` (a local lerobot SmolVLA checkpoint: the Hub is not reachable from the device
   machines) timed at batch 1; without it, the step says so and is skipped;
4. the closed loop: ``dynagrasp eval`` of the privileged ``reactive`` base + the paper-size DynaWM (random weights:
   its cost, not its skill) on ``--episodes`` episodes of two tasks, ``--envs-per-worker 8``, episodes/s.

It prints the device, absolute times and the ratios. ``--size`` swaps in another DynaWM size and ``--device cpu``
runs it here (the suite's smoke run: ``--size debug --device cpu``).

    .venv/bin/python bench/gpu_check.py                       # on a GPU machine
    .venv/bin/python bench/gpu_check.py --smolvla /path/to/smolvla/pretrained_model
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_gib(device) -> str:
    import torch

    if device.type != "cuda":
        return "n/a (not CUDA)"
    return f"{torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"


def build(size: str, device):
    import torch

    from dynagrasp_data.model import DynaWM, make_config

    torch.manual_seed(0)
    kw = {"video_weights": "random"} if size == "paper" else {}
    model = DynaWM(make_config(size, "direct-start", **kw))
    g = torch.Generator().manual_seed(0)
    chunks = torch.randn(64, 10, 7, generator=g) * 0.01
    model.fit_normalizers(chunks, chunks, torch.randn(64, 9, generator=g) * 0.3)
    return model.to(device)


def inputs(model, b: int, device):
    import torch

    g = torch.Generator().manual_seed(b)
    v = model.config.video
    px = v.crop_size
    video = torch.randint(0, 256, (b, v.num_views, v.num_frames, 3, px, px), dtype=torch.uint8, generator=g)
    base, state = torch.randn(b, 10, 7, generator=g) * 0.01, torch.randn(b, 9, generator=g) * 0.3
    target = base + 0.002 * torch.randn(b, 10, 7, generator=g)
    return [t.to(device) for t in (base, video, state, target)]


def training(model, device, batches: list[int], steps: int) -> dict:
    import torch

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator(device=device).manual_seed(0)
    model.train()
    out = {}
    for b, bf16 in [(b, True) for b in batches] + [(batches[len(batches) // 2], False)]:
        base, video, state, target = inputs(model, b, device)
        cast = torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        times = []
        for i in range(steps + 1):  # the first step warms the kernels up
            _sync(device)
            t0 = time.perf_counter()
            with cast:
                loss = model.loss(base, video, state, target, generator=gen)
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            _sync(device)
            if i:
                times.append(time.perf_counter() - t0)
            if not torch.isfinite(loss):
                raise SystemExit(f"training step at batch {b}: loss {loss.item()}")
        s = statistics.median(times)
        out[b, bf16] = s
        print(f"  train batch {b:3d} {'bf16' if bf16 else 'fp32'}: {s * 1e3:8.1f} ms/step, {b / s:8.1f} samples/s "
              f"(peak memory {_peak_gib(device)})")
    mid = batches[len(batches) // 2]
    print(f"  bf16 / fp32 step time at batch {mid}: {out[mid, True] / out[mid, False]:.2f}")
    return out


def chunks(model, device, repeats: int) -> dict:
    import torch

    model.eval()
    gen = torch.Generator(device=device).manual_seed(0)
    out = {}
    for b in (1, 16):
        base, video, state, _ = inputs(model, b, device)
        times = []
        for i in range(repeats + 1):
            _sync(device)
            t0 = time.perf_counter()
            with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16):
                y = model.generate(base, video, state, generator=gen)
            _sync(device)
            if i:
                times.append(time.perf_counter() - t0)
        if y.shape != (b, 10, 7) or not torch.isfinite(y).all():
            raise SystemExit(f"chunk at batch {b}: shape {tuple(y.shape)}, finite {bool(torch.isfinite(y).all())}")
        out[b] = statistics.median(times)
        print(f"  chunk batch {b:2d}: {out[b] * 1e3:8.1f} ms ({out[b] / b * 1e3:.1f} ms per episode)")
    print(f"  per-episode cost at batch 16 / batch 1: {out[16] / 16 / out[1]:.3f}")
    return out


def smolvla(path: str | None, device, repeats: int) -> None:
    if not path:
        print("  skipped: SmolVLA at its published size needs its checkpoint (configuration, weights, tokenizer), which "
              "the device machines cannot download; pass --smolvla PATH (a local lerobot SmolVLA checkpoint)")
        return
    import numpy as np
    import torch

    from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE
    from dynagrasp_data.policies.lerobot import LeRobotPolicy

    policy = LeRobotPolicy(path, device=str(device))
    batch = {**{OBS_IMAGES[c]: torch.rand(1, 3, 256, 256) for c in CAMERAS}, OBS_STATE: torch.zeros(1, 9),
             "task": ["pick up the moving red ball and lift it"]}
    times = []
    for i in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        c = policy.chunk_batch(batch, seed=i)
        _sync(device)
        if i:
            times.append(time.perf_counter() - t0)
    assert c.shape == (1, 10, 7) and np.isfinite(c).all()
    print(f"  SmolVLA chunk at batch 1: {statistics.median(times) * 1e3:.1f} ms")


def closed_loop(model, device, episodes: int, work: Path) -> None:
    from dynagrasp_data.eval.job import EvalConfig, run_eval

    ckpt = model.to("cpu").save_pretrained(work / "dynawm")
    model.to(device)
    cfg = EvalConfig(vla="reactive", tasks=["base-2", "speed-1"], episodes=episodes, dynawm=ckpt, allow_base_mismatch=True,
                     device=str(device), envs_per_worker=8, workers=1, out=work / "eval", overwrite=True)
    t0 = time.perf_counter()
    run_eval(cfg)
    wall = time.perf_counter() - t0
    n = 2 * episodes
    print(f"  reactive + DynaWM, {n} episodes at --envs-per-worker 8: {wall:.1f} s, {n / wall:.3f} episodes/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--size", default="paper", help="DynaWM size (paper: the V-JEPA 2 ViT-L at random weights)")
    ap.add_argument("--batches", default="8,16,32")
    ap.add_argument("--steps", type=int, default=5, help="timed training steps per batch size")
    ap.add_argument("--repeats", type=int, default=10, help="timed chunks per batch size")
    ap.add_argument("--episodes", type=int, default=8, help="closed-loop episodes per task")
    ap.add_argument("--smolvla", default=None, help="a local lerobot SmolVLA checkpoint directory")
    args = ap.parse_args()

    import torch

    from dynagrasp_data.devices import check_device

    try:
        device = torch.device(check_device(args.device))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device: {device} ({name}); torch {torch.__version__}; DynaWM size {args.size}")
    t0 = time.perf_counter()
    model = build(args.size, device)
    params = sum(p.numel() for p in model.parameters())
    print(f"built {args.size} direct-start: {params / 1e6:.1f} M parameters in {time.perf_counter() - t0:.1f} s")
    print("1. training step")
    training(model, device, [int(b) for b in args.batches.split(",")], args.steps)
    print("2. closed-loop chunk (bf16 autocast)")
    chunks(model, device, args.repeats)
    print("3. SmolVLA chunk")
    smolvla(args.smolvla, device, args.repeats)
    print("4. closed loop")
    with tempfile.TemporaryDirectory() as tmp:
        closed_loop(model, device, args.episodes, Path(tmp))
    print(f"done in {time.perf_counter() - t0:.0f} s on {name}")


if __name__ == "__main__":
    main()
