"""What a learned base costs on this CPU, per configuration: the evaluation's chunk (ms) and a training step (ms per
sample), side by side, for the knobs ``finetune-base`` exposes (the measured choice of a learned base).

Each configuration is an *untrained* checkpoint of the shape ``finetune-base`` trains (random weights cost what
trained ones do: the same layers, the same number of denoising steps), fed what ``dynagrasp eval`` feeds it: one live
observation of ``--task`` (three 256 px views, the 9-D state) through :meth:`LeRobotPolicy.chunk_batch`. A training
step is lerobot's own ``policy.forward`` (the loss ``lerobot-train`` minimises) and its backward pass on a batch of
``--batch`` copies of a dataset frame with a 16-step action target. Configurations alternate for ``--rounds`` rounds
(load from other jobs hits all alike); each figure is the median over rounds, and the ratios are to the first
configuration (the Diffusion coarse/fine setting). One torch thread, as the evaluation workers run.

    .venv/bin/python bench/bench_base_cost.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

#: name -> (lerobot type, config overrides). The first is the reference of the ratios.
CONFIGS = {
    "diffusion 96px U-Net 128/256/512 DDIM 10": ("diffusion", dict(resize_shape=(96, 96), down_dims=(128, 256, 512),
                                                                   noise_scheduler_type="DDIM", num_inference_steps=10)),
    "diffusion 96px U-Net 128/256/512 DDIM 5": ("diffusion", dict(resize_shape=(96, 96), down_dims=(128, 256, 512),
                                                                  noise_scheduler_type="DDIM", num_inference_steps=5)),
    "diffusion 96px U-Net 64/128/256 DDIM 10": ("diffusion", dict(resize_shape=(96, 96), down_dims=(64, 128, 256),
                                                                  noise_scheduler_type="DDIM", num_inference_steps=10)),
    "diffusion 96px U-Net 64/128/256 DDIM 5": ("diffusion", dict(resize_shape=(96, 96), down_dims=(64, 128, 256),
                                                                 noise_scheduler_type="DDIM", num_inference_steps=5)),
    "diffusion 64px U-Net 64/128/256 DDIM 5": ("diffusion", dict(resize_shape=(64, 64), down_dims=(64, 128, 256),
                                                                 noise_scheduler_type="DDIM", num_inference_steps=5)),
    "diffusion 64px U-Net 64/128/256 DDIM 5, 2 obs 10 apart": ("diffusion", dict(
        resize_shape=(64, 64), down_dims=(64, 128, 256), noise_scheduler_type="DDIM", num_inference_steps=5,
        n_obs_steps=2, obs_stride=10)),
    "act 256px (lerobot defaults)": ("act", {}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="base-2")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--calls", type=int, default=5, help="chunks timed per configuration and round")
    ap.add_argument("--batch", type=int, default=16, help="training batch (finetune-base's default)")
    ap.add_argument("--chunks-per-episode", type=int, default=60, help="a failed 300-step episode at M = 5")
    ap.add_argument("--only", default="", help="comma-separated substrings: keep the configurations that match")
    args = ap.parse_args()

    import torch

    from dynagrasp_data.collect.runner import CollectConfig, collect
    from dynagrasp_data.policies.lerobot import LeRobotPolicy, lerobot_batch
    from dynagrasp_data.sim import make_env
    from dynagrasp_data.testing.checkpoints import init_act_checkpoint, init_diffusion_checkpoint

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench-base-cost-"))
    collect(CollectConfig(tasks=[args.task], episodes=1, root=tmp / "data"))
    configs = {k: v for k, v in CONFIGS.items() if not args.only or any(s in k for s in args.only.split(","))}
    policies, train = {}, {}
    for i, (name, (kind, over)) in enumerate(configs.items()):
        init = init_act_checkpoint if kind == "act" else init_diffusion_checkpoint
        path = init(tmp / "data" / args.task, tmp / f"c{i}", **over)
        policies[name] = LeRobotPolicy(path)
        train[name] = _train_step(path, kind, args.batch, tmp / "data" / args.task)

    env = make_env(args.task)
    obs, info = env.reset(seed=0)
    # a base with a history reads its frames stacked (the loop hands it the rendered ones; they cost no more here)
    batches = {n: lerobot_batch(obs if p.frame_offsets == (0,) else [obs] * len(p.frame_offsets), info["instruction"])
               for n, p in policies.items()}
    chunk_ms = {n: [] for n in configs}
    step_ms = {n: [] for n in configs}
    for _ in range(args.rounds):
        for name, pol in policies.items():
            pol.chunk_batch(batches[name], seed=0)  # warm
            t = time.perf_counter()
            for _ in range(args.calls):
                pol.chunk_batch(batches[name], seed=0)
            chunk_ms[name].append((time.perf_counter() - t) / args.calls * 1e3)
            step_ms[name].append(train[name]() * 1e3 / args.batch)
    ref = next(iter(configs))
    c0, s0 = statistics.median(chunk_ms[ref]), statistics.median(step_ms[ref])
    print(f"{args.rounds} rounds x {args.calls} chunks, 1 torch thread; training batch {args.batch}; ratios to: {ref}")
    print(f"{'configuration':44s} {'params (M)':>10s} {'chunk (ms)':>10s} {'x ref':>6s} {'train (ms/sample)':>17s} "
          f"{'x ref':>6s} {'400-ep eval (core-h)':>20s}")
    for name, pol in policies.items():
        c, s = statistics.median(chunk_ms[name]), statistics.median(step_ms[name])
        n_params = sum(p.numel() for p in pol.policy.parameters()) / 1e6
        eval_h = 400 * args.chunks_per_episode * c / 1e3 / 3600
        print(f"{name:44s} {n_params:10.1f} {c:10.1f} {c / c0:6.2f} {s:17.1f} {s / s0:6.2f} {eval_h:20.2f}")


def _train_step(path: Path, kind: str, batch_size: int, dataset: Path):
    """A closure timing one optimiser step of lerobot's loss on ``batch_size`` copies of frame 0 of ``dataset``."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from dynagrasp_data.datasets import repo_id
    from dynagrasp_data.features import ACTION, CAMERAS, OBS_IMAGES, OBS_STATE

    cfg = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.train()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(path))
    item = LeRobotDataset(repo_id(dataset.name), root=dataset)[0]
    horizon = cfg.horizon if kind == "diffusion" else cfg.chunk_size
    n_obs = getattr(cfg, "n_obs_steps", 1)
    # diffusion: (B, n_obs_steps, ...), the history's frames as lerobot's dataset stacks them
    obs_axis = (lambda x: torch.stack([x] * n_obs, 1)) if kind == "diffusion" else (lambda x: x)
    raw = {OBS_IMAGES[c]: obs_axis(item[OBS_IMAGES[c]][None].repeat(batch_size, 1, 1, 1)) for c in CAMERAS}
    raw[OBS_STATE] = obs_axis(item[OBS_STATE][None].repeat(batch_size, 1))
    raw[ACTION] = item[ACTION][None, None].repeat(batch_size, horizon, 1)
    raw["action_is_pad"] = torch.zeros(batch_size, horizon, dtype=torch.bool)
    raw["task"] = [item["task"]] * batch_size
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step() -> float:
        t = time.perf_counter()
        loss, _ = policy.forward(pre(dict(raw)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t

    step()  # warm
    return step


if __name__ == "__main__":
    main()
