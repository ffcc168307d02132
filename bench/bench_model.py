"""Latency of one DynaWM chunk on the CPU against the chunk's own duration, measured side by side in one run.

One chunk = vision encoding (3 views x 5 frames, 256 px uint8 in) + the Mamba-3 / state encoders + 10 Euler steps
of the flow DiT, batch 1, ``DynaWM.generate``. It must take less than the chunk it produces lasts:
H = 10 actions at 30 Hz = 333 ms. Prints the median (of --repeats) of:
  chunk     generate(): everything above (the number that matters)
  vision    the video encoder alone;   flow  conditioning + Euler steps without the video encoder (no-vision)
and the ratio chunk / 333 ms (target < 1), plus the parameter counts of every size (meta device). Per core
(the default is one torch thread):

    taskset -c 0 .venv/bin/python bench/bench_model.py
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from dynagrasp_data.features import ACTION_DIM, FPS, IMAGE_SIZE, STATE_DIM
from dynagrasp_data.model import SIZES, DynaWM, format_parameter_counts, make_config, size_parameter_counts


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return 1e3 * statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="small", choices=[s for s in SIZES if s != "paper"])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default); 1 gives the per-core figure")
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cfg = make_config(args.size)
    horizon = cfg.horizon
    full = DynaWM(cfg).eval()
    blind = DynaWM(make_config(args.size, "no-vision")).eval()
    base = torch.randn(1, horizon, ACTION_DIM) * 0.01
    state = torch.randn(1, STATE_DIM)
    video = torch.randint(0, 256, (1, cfg.video.num_views, cfg.video.num_frames, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8)
    for m in (full, blind):
        m.fit_normalizers(torch.randn(64, horizon, ACTION_DIM) * 0.01, torch.randn(64, horizon, ACTION_DIM) * 0.01,
                          torch.randn(64, STATE_DIM))

    with torch.inference_mode():
        chunk = median_ms(lambda: full.generate(base, video, state, steps=args.steps), args.repeats)
        vision = median_ms(lambda: full.video_encoder(video), args.repeats)
        flow = median_ms(lambda: blind.generate(base, None, state, steps=args.steps), args.repeats)
    budget = 1e3 * horizon / FPS

    print(f"DynaWM {args.size}, batch 1, {args.steps} Euler steps, {torch.get_num_threads()} thread(s), "
          f"median of {args.repeats}")
    print(f"  chunk   {chunk:8.1f} ms   (vision + encoders + {args.steps} Euler steps)")
    print(f"  vision  {vision:8.1f} ms   (V-JEPA 2 over {cfg.video.num_views} views x {cfg.video.num_frames} frames, "
          f"{cfg.video.crop_size} px, {cfg.video.num_views * cfg.video.tokens_per_view} tokens)")
    print(f"  flow    {flow:8.1f} ms   (no-vision variant: encoders + Euler steps)")
    print(f"  chunk duration {budget:.1f} ms ({horizon} steps at {FPS} Hz); ratio chunk / duration = {chunk / budget:.3f} "
          f"(target < 1)")
    print("parameters (meta device):")
    for size in SIZES:
        print(f"  {size:6s} {format_parameter_counts(size_parameter_counts(size))}")


if __name__ == "__main__":
    main()
