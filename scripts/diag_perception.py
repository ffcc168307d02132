"""Can a small CNN give the state policy its task state? A learned, vision-only base in two parts (issue 18).

``scripts/diag_state_base.py`` showed the learned base's policy succeeds on Speed when it is handed the task state
(the target's x, y, vx, vy and its basket's x, y): perception is the wall. This trains the missing part, a
perception net that reads only what a deployed policy reads (the three views and the robot state) and regresses the
positions (target x, y and basket x, y; supervised by ``cache-targets``' labels and the episodes' basket slots, in
training only), and runs the two together closed loop: the perception net at the frames t - 20, t - 10 and t, the
velocities as finite differences over 10 steps, fed to the frozen state policy. At inference nothing privileged is
read.

    train: PYTHONPATH=. .venv/bin/python -u scripts/diag_perception.py train --root DATA --frames STORE --out OUT
    eval:  PYTHONPATH=. .venv/bin/python -u scripts/diag_perception.py eval --out OUT --policy STATE_CKPT

The net: one trunk shared by the views (4 convolutions of 16-32 channels, GroupNorm, 32 spatial-softmax keypoints a view), the 3 x
32 x 2 keypoint coordinates and the state through an MLP to 4 standardised outputs. Held out: the last 5 episodes of
every dataset (collection seeds, not validation or evaluation ones), on which the error in mm is reported.
Resumable at every epoch (weights, optimiser, generator).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from diag_state_base import load  # noqa: E402

from dynagrasp_data.features import CAMERAS, STATE_DIM  # noqa: E402

HELD_OUT = 5  # episodes per dataset
POS = [0, 1, 4, 5]  # of TASK_STATE_FIELDS: x, y, basket_x, basket_y
LAG = 10  # control steps of the finite difference (and of the state policy's history)


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) -> (B, K, 2) expected x, y in [-1, 1] of each channel's softmax."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, k, h, w = x.shape
        p = torch.softmax(x.flatten(2), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=-1)


class PerceptionNet(nn.Module):
    """(B, 3 views, 3, S, S) uint8 + (B, 9) state -> (B, 4) standardised positions."""

    def __init__(self, keypoints: int = 32, width: int = 32):
        super().__init__()

        def block(i, o, k, s):
            return [nn.Conv2d(i, o, k, s, k // 2), nn.GroupNorm(8, o), nn.ReLU()]

        # 96 px: 5x5/2 -> 48 px, 3x3 -> 48, 3x3/2 -> 24, 3x3 -> 24, then one keypoint map a channel
        self.trunk = nn.Sequential(*block(3, 16, 5, 2), *block(16, width, 3, 1), *block(width, width, 3, 2),
                                   *block(width, width, 3, 1), nn.Conv2d(width, keypoints, 1), SpatialSoftmax())
        self.view = len(CAMERAS)
        self.head = nn.Sequential(nn.Linear(self.view * keypoints * 2 + STATE_DIM, 256), nn.ReLU(),
                                  nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, len(POS)))

    def forward(self, views: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        b = views.shape[0]
        x = views.flatten(0, 1).float() / 255.0  # (B * 3, 3, S, S)
        kp = self.trunk(x).view(b, -1)  # (B, 3 * K * 2)
        return self.head(torch.cat([kp, state], dim=-1))


def train(args) -> None:
    import zarr

    torch.set_num_threads(args.threads)
    from dynagrasp_data.sim.tasks import select_tasks

    data = load(args.root, select_tasks(args.tasks), args.out / "cache", 1)
    group = zarr.open_group(str(args.frames), mode="r")
    frames = np.concatenate([np.asarray(group[r.name]["frames"]) for r in data["refs"]])  # (N, 3, 3, S, S)
    y = data["target"][:, POS]
    ep_start = np.unique(data["start"])
    held = np.zeros(len(y), bool)
    n = 0
    for r in data["refs"]:
        for e, length in enumerate(r.episode_lengths):
            held[n:n + length] = e >= len(r.episode_lengths) - HELD_OUT
            n += length
    train_idx, val_idx = np.flatnonzero(~held), np.flatnonzero(held)
    mean, std = y[train_idx].mean(0), y[train_idx].std(0)
    s_mean, s_std = data["state"].mean(0), data["state"].std(0) + 1e-6
    print(f"{len(y)} frames ({len(ep_start)} episodes), {len(train_idx)} train / {len(val_idx)} held out; frames "
          f"{frames.shape} uint8 ({frames.nbytes / 2**30:.1f} GiB)", flush=True)
    torch.manual_seed(0)
    net = PerceptionNet()
    steps_per_epoch = len(train_idx) // args.batch_size
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, args.lr, total_steps=args.epochs * steps_per_epoch)
    ckpt, epoch = args.out / "perception_state.pt", 0
    if ckpt.is_file():
        saved = torch.load(ckpt, weights_only=False)
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        torch.set_rng_state(saved["rng"])
        epoch = saved["epoch"]
        print(f"resuming after epoch {epoch}")

    def batch(idx):
        return (torch.from_numpy(frames[idx]), torch.from_numpy((data["state"][idx] - s_mean) / s_std),
                torch.from_numpy((y[idx] - mean) / std))

    def held_out_error() -> np.ndarray:
        net.eval()
        with torch.no_grad():
            pred = np.concatenate([net(*batch(val_idx[a:a + 256])[:2]).numpy() for a in range(0, len(val_idx), 256)])
        net.train()
        err = np.abs(pred * std + mean - y[val_idx])  # (M, 4) m
        return np.array([np.median(np.hypot(err[:, 0], err[:, 1])), np.percentile(np.hypot(err[:, 0], err[:, 1]), 90),
                         np.median(np.hypot(err[:, 2], err[:, 3]))]) * 1e3

    while epoch < args.epochs:
        t0 = time.perf_counter()
        order = np.random.default_rng([0, epoch]).permutation(train_idx)
        losses = []
        for k in range(steps_per_epoch):
            v, s, target = batch(np.sort(order[k * args.batch_size:(k + 1) * args.batch_size]))
            loss = nn.functional.mse_loss(net(v, s), target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            if k % 100 == 99:
                print(f"  step {k + 1}/{steps_per_epoch} loss {np.mean(losses[-100:]):.4f} "
                      f"({(time.perf_counter() - t0) / (k + 1):.2f} s/step)", flush=True)
        epoch += 1
        e = held_out_error()
        print(f"epoch {epoch}/{args.epochs}: loss {np.mean(losses):.4f}; held out: target {e[0]:.1f} mm median, "
              f"{e[1]:.1f} mm 90th percentile; basket {e[2]:.1f} mm median ({time.perf_counter() - t0:.0f} s)",
              flush=True)
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "rng": torch.get_rng_state(), "epoch": epoch}, tmp)
        tmp.replace(ckpt)
    torch.save({"model": net.state_dict(), "mean": mean, "std": std, "s_mean": s_mean, "s_std": s_std,
                "size": int(frames.shape[-1])}, args.out / "perception.pt")
    # the velocity the evaluation feeds: the finite difference of the perceived position over LAG steps
    net.eval()
    with torch.no_grad():
        pred = np.concatenate([net(*batch(val_idx[a:a + 256])[:2]).numpy() for a in range(0, len(val_idx), 256)])
    pred = pred * std + mean
    at = {int(f): k for k, f in enumerate(val_idx)}
    pairs = [(at[f], at[f - LAG]) for f in val_idx if f - LAG in at and data["start"][f] <= f - LAG]
    now, before = np.array(pairs).T
    fd = (pred[now, :2] - pred[before, :2]) * 30.0 / LAG
    true_v = data["target"][val_idx[now], 2:4]
    v_err = np.hypot(*(fd - true_v).T)
    speed = np.hypot(*true_v.T)
    report = {"epochs": args.epochs, "held_out_mm": held_out_error().tolist(),
              "velocity_err_mm_s": [float(np.median(v_err) * 1e3), float(np.percentile(v_err, 90) * 1e3)],
              "true_speed_mm_s": [float(np.median(speed) * 1e3), float(np.percentile(speed, 90) * 1e3)]}
    print(f"held out: finite-difference velocity error {report['velocity_err_mm_s'][0]:.0f} mm/s median, "
          f"{report['velocity_err_mm_s'][1]:.0f} 90th percentile; the target's speed {report['true_speed_mm_s'][0]:.0f} "
          f"mm/s median", flush=True)
    (args.out / "perception.json").write_text(json.dumps(report, indent=2))


class PerceivedStateBase:
    """A vision-only base: the perception net at t - 20, t - 10, t and the frozen state policy on what it perceives."""

    def __init__(self, perception: Path, policy: str):
        from dynagrasp_data.policies.lerobot import LeRobotPolicy

        saved = torch.load(perception, weights_only=False)
        self.net = PerceptionNet()
        self.net.load_state_dict(saved["model"])
        self.net.eval()
        self.saved = saved
        self.policy = LeRobotPolicy(policy)
        assert self.policy.frame_offsets == (-LAG, 0), self.policy.frame_offsets
        self.frame_offsets = (-2 * LAG, -LAG, 0)
        self.needs_images = True
        self.hash = "perceived"
        self._pos: dict[int, np.ndarray] = {}  # control step -> perceived positions (4,)
        self._state: dict[int, np.ndarray] = {}  # control step -> robot state (9,)

    def reset(self, env, seed: int) -> None:
        self.policy.reset(env, seed)
        self._pos, self._state = {}, {}

    def _perceive(self, obs: dict) -> np.ndarray:
        from dynagrasp_data.model.video import resize_uint8

        s = self.saved
        views = torch.stack([torch.from_numpy(obs["pixels"][c]).permute(2, 0, 1) for c in CAMERAS])  # (3, 3, H, W)
        views = resize_uint8(views, s["size"])[None]
        state = torch.from_numpy(((obs["agent_pos"] - s["s_mean"]) / s["s_std"]).astype(np.float32))[None]
        with torch.no_grad():
            return self.net(views, state)[0].numpy() * s["std"] + s["mean"]

    def observe(self, step: int, obs: dict) -> None:
        if step not in self._pos:
            self._pos[step] = self._perceive(obs)
            self._state[step] = np.asarray(obs["agent_pos"], np.float32)

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        t = int(env.steps)
        self.observe(t, obs)
        p = {k: self._pos[max(0, t + k)] for k in self.frame_offsets}

        def task_state(now, before):  # x, y, vx, vy, basket_x, basket_y
            v = (now[:2] - before[:2]) * 30.0 / LAG
            return np.concatenate([now[:2], v, now[2:]]).astype(np.float32)

        from dynagrasp_data.policies.lerobot import lerobot_batch

        hist = [{"agent_pos": self._state[max(0, t - LAG)], "target": task_state(p[-LAG], p[-2 * LAG])},
                {"agent_pos": self._state[t], "target": task_state(p[0], p[-LAG])}]

        return self.policy.chunk_batch(lerobot_batch(hist, info["instruction"], images=False))

    def advance(self, n: int) -> None:
        pass


def evaluate(args) -> None:
    from dynagrasp_data.eval.loop import LoopConfig, run_episode
    from dynagrasp_data.seeds import VALIDATION_SEEDS
    from dynagrasp_data.sim.env import make_env
    from dynagrasp_data.sim.tasks import select_tasks

    torch.set_num_threads(1)
    base = PerceivedStateBase(args.out / "perception.pt", args.policy)
    cfg = LoopConfig(base_gripper="hysteresis")
    shard = [t for i, t in enumerate(select_tasks(args.tasks)) if i % args.of == args.part]
    rows = []
    for task in shard:
        env = make_env(task)
        wins = 0
        for i in range(args.episodes):
            r = run_episode(env, base, VALIDATION_SEEDS.start + i, cfg)
            wins += r.success
            rows.append({"task": task, "seed": VALIDATION_SEEDS.start + i, "success": bool(r.success)})
        env.close()
        print(f"{task}: {wins}/{args.episodes}", flush=True)
    (args.out / f"eval-{args.part}.json").write_text(json.dumps(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["train", "eval"])
    ap.add_argument("--root", type=Path)
    ap.add_argument("--frames", type=Path, help="a cache-frames store (frames-<S>px.zarr)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tasks", default="base,speed")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--policy", help="eval: the state policy (diag_state_base.py's OUT/pretrained_model)")
    ap.add_argument("--episodes", type=int, default=10, help="eval: validation seeds per task")
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--of", type=int, default=1, help="eval: run every of-th task from part (parallel processes)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    train(args) if args.mode == "train" else evaluate(args)


if __name__ == "__main__":
    main()
