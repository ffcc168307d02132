"""The paper-size DynaWM at its true size on this machine: one training step and one closed-loop chunk.

Builds ``--size paper`` (Mamba-3 action encoder, V-JEPA 2 ViT-L video encoder, 8 x 512 DiT) with the video encoder's
architecture and random weights (``--video-weights random``: nothing is downloaded), and for each variant that changes
the paper size's structure (``--variants``), runs

* one optimizer step (AdamW, the training loop's loss) on a batch of ``--batch-size`` samples at the paper's input
  size: 3 views x 5 frames of 256 x 256 uint8, the 9-D state, the 10 x 7 base chunk and its target;
* one closed-loop chunk (``generate``, the default 10 Euler steps) at batch 1,

checking output shapes and finiteness, and prints the parameter count, seconds per step and per chunk and the peak
resident memory of the process (the figures a GPU user's first run can be compared with). ``--bf16`` runs both under
CPU bf16 autocast, as ``train`` runs them on CUDA.

    .venv/bin/python bench/bench_paper_size.py
"""

from __future__ import annotations

import argparse
import resource
import time


def peak_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # kB on Linux


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="direct-start,no-vision,no-base-chunk")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--bf16", action="store_true")
    args = ap.parse_args()

    import contextlib

    import torch

    from dynagrasp_data.model import DynaWM, make_config

    for variant in args.variants.split(","):
        torch.manual_seed(0)
        t0 = time.perf_counter()
        model = DynaWM(make_config("paper", variant, video_weights="random"))
        build_s = time.perf_counter() - t0
        params = sum(p.numel() for p in model.parameters())
        b = args.batch_size
        g = torch.Generator().manual_seed(0)
        chunks = torch.randn(64, 10, 7, generator=g) * 0.01
        model.fit_normalizers(chunks, chunks, torch.randn(64, 9, generator=g) * 0.3)
        cfg = model.config
        video = torch.randint(0, 256, (b, cfg.video.num_views, cfg.video.num_frames, 3, 256, 256), dtype=torch.uint8,
                              generator=g) if model.variant.vision else None
        base, state = torch.randn(b, 10, 7, generator=g) * 0.01, torch.randn(b, 9, generator=g) * 0.3
        target = base + 0.002 * torch.randn(b, 10, 7, generator=g)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        cast = torch.autocast("cpu", dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()
        model.train()
        t0 = time.perf_counter()
        with cast:
            loss = model.loss(base, video, state, target, generator=g)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        step_s = time.perf_counter() - t0
        assert torch.isfinite(loss), f"{variant}: loss {loss}"
        model.eval()
        t0 = time.perf_counter()
        with torch.inference_mode(), cast:
            out = model.generate(base[:1], video[:1] if video is not None else None, state[:1], generator=g)
        chunk_s = time.perf_counter() - t0
        assert out.shape == (1, 10, 7) and torch.isfinite(out).all(), f"{variant}: chunk {out.shape}"
        print(f"paper {variant}: {params / 1e6:.1f} M parameters (built in {build_s:.1f} s), one training step at batch "
              f"{b} {step_s:.1f} s (loss {loss.item():.4f}), one chunk at batch 1 {chunk_s:.2f} s, "
              f"{'bf16 autocast' if args.bf16 else 'fp32'}; peak resident memory so far {peak_gib():.2f} GiB")
        del model, opt


if __name__ == "__main__":
    main()
