"""Does DynaWM's video encoder see the target move? A linear probe from its visual tokens to the target's state.

The target's planar position (x, y) and velocity (vx, vy) at every probed frame come from replaying the recorded
episode from its seed (the simulator is deterministic; the same replay ``cache-chunks`` uses for the reactive
policy). Features, for the same frames:

* ``video``: the checkpoint's visual tokens of that frame's history window (from the frame cache), mean-pooled per
  view and per token time slice (the tubelet index), so the time structure that velocity needs is kept;
* ``state``: the 9-D robot state (what DynaWM has without vision);
* ``video+state``: both.

A ridge regression (features standardised on the training episodes, closed form) is fitted on ``1 - test_fraction``
of each dataset's episodes and scored on the rest (R^2 per target quantity, split by episode). Velocity R^2 from
``video`` well above ``state``'s says the encoder carries the target's motion; near ``state``'s says it does not.

    dynagrasp probe --dynawm runs/reactive-coarse-residual --root data/dynagrasp --task base,speed
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dynagrasp_data.datasets import DatasetRef, repo_id

TARGETS = ("x", "y", "vx", "vy")
FEATURES = ("state", "video", "video+state")


@dataclass
class ProbeData:
    video: np.ndarray  # (n, F) pooled visual tokens
    state: np.ndarray  # (n, 9)
    target: np.ndarray  # (n, 4) x, y (m), vx, vy (m/s)
    episode: np.ndarray  # (n,) global episode id (dataset * 10_000 + episode), for the split


def replay_targets(ref: DatasetRef, episodes: list[int], every: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """episode -> (frames (m,), target x, y, vx, vy (m, 4)) every ``every`` frames, by replaying the recording."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.datasets import episode_seeds
    from dynagrasp_data.sim.env import make_env

    ds = LeRobotDataset(repo_id(ref.name), root=ref.root)
    seeds = episode_seeds(Path(ref.root))
    env = make_env(ref.name, render_images=False)
    target = env.spec_task.targets[0]
    starts = np.concatenate([[0], np.cumsum(ref.episode_lengths)])
    out = {}
    for ep in episodes:
        actions = np.asarray(ds.hf_dataset.select(range(int(starts[ep]), int(starts[ep + 1])))["action"], np.float32)
        _, info = env.reset(seed=seeds[ep])
        frames, rows = [], []
        for t, a in enumerate(actions):
            if t % every == 0:
                o = info["objects"][target]
                frames.append(t)
                rows.append([o["pos"][0], o["pos"][1], o["linvel"][0], o["linvel"][1]])
            _, _, _, _, info = env.step(a)
        out[ep] = (np.asarray(frames), np.asarray(rows, np.float64))
    env.close()
    return out


def pooled_tokens(model, video) -> np.ndarray:
    """(b, K, L, 3, S, S) uint8 -> (b, K * T' * D): the visual tokens mean-pooled per view and time slice."""
    import torch

    enc, cfg = model.video_encoder, model.config.video
    with torch.inference_mode():
        tokens = enc(torch.from_numpy(video))  # (b, K * T' * P, D)
    b, D = tokens.shape[0], tokens.shape[-1]
    slices = cfg.padded_frames // cfg.tubelet_size
    per = tokens.reshape(b, cfg.num_views, slices, -1, D).mean(dim=3)  # (b, K, T', D)
    return per.reshape(b, -1).numpy().astype(np.float64)


def collect(checkpoint: str | Path, refs: list[DatasetRef], frames: str | Path, every: int = 4,
            max_episodes: int | None = None) -> ProbeData:
    from dynagrasp_data.features import OBS_STATE
    from dynagrasp_data.model.data import history_offsets
    from dynagrasp_data.model.dynawm import DynaWM
    from dynagrasp_data.stores.frames import FrameStore

    model = DynaWM.from_pretrained(checkpoint).eval()
    if model.video_encoder is None:
        raise ValueError(f"{checkpoint} is a variant without vision ({model.config.variant}): nothing to probe")
    store = FrameStore.open(frames)
    store.check(refs, size=model.config.video.crop_size)
    offsets = history_offsets(model.config.video.num_frames, model.config.video.frame_stride)
    parts: dict[str, list[np.ndarray]] = {"video": [], "state": [], "target": [], "episode": []}
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for d, ref in enumerate(refs):
        eps = list(range(len(ref.episode_lengths)))[:max_episodes]
        starts = np.concatenate([[0], np.cumsum(ref.episode_lengths)])
        states = np.stack(LeRobotDataset(repo_id(ref.name), root=ref.root).hf_dataset
                          .with_format("numpy", columns=[OBS_STATE])[:][OBS_STATE]).astype(np.float64)
        for ep, (fr, tgt) in replay_targets(ref, eps, every).items():
            first = int(starts[ep])
            idx = first + fr  # (m,) global frames
            clip_idx = np.maximum(idx[:, None] + offsets[None], first)  # (m, L)
            clips = store.read(ref.name, slice(first, int(starts[ep + 1])))  # (T, K, 3, S, S)
            video = np.ascontiguousarray(clips[clip_idx - first].swapaxes(1, 2))  # (m, K, L, 3, S, S)
            for lo in range(0, len(fr), 64):
                parts["video"].append(pooled_tokens(model, video[lo:lo + 64]))
            parts["state"].append(states[idx])
            parts["target"].append(tgt)
            parts["episode"].append(np.full(len(fr), d * 10_000 + ep))
    return ProbeData(*(np.concatenate(parts[k]) for k in ("video", "state", "target", "episode")))


def ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """R^2 per column of ``y`` on the rows not in ``train``, of a ridge fit on the rows in ``train``."""
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-8
    z = (x - mu) / sd
    z = np.concatenate([z, np.ones((len(z), 1))], axis=1)
    zt, yt = z[train], y[train]
    reg = alpha * np.eye(z.shape[1])
    reg[-1, -1] = 0.0  # the bias is not penalised
    w = np.linalg.solve(zt.T @ zt + reg, zt.T @ yt)
    pred, test = z[~train] @ w, y[~train]
    return 1.0 - ((pred - test) ** 2).sum(0) / ((test - test.mean(0)) ** 2).sum(0)


def run_probe(data: ProbeData, test_fraction: float = 0.3, seed: int = 0, alpha: float = 1.0) -> dict[str, Any]:
    """R^2 of each feature set for each target quantity, on held-out episodes."""
    eps = np.unique(data.episode)
    rng = np.random.default_rng(seed)
    test_eps = rng.choice(eps, size=max(1, int(round(test_fraction * len(eps)))), replace=False)
    train = ~np.isin(data.episode, test_eps)
    feats = {"state": data.state, "video": data.video, "video+state": np.concatenate([data.video, data.state], 1)}
    r2 = {name: dict(zip(TARGETS, ridge_r2(x, data.target, train, alpha).round(4).tolist(), strict=True))
          for name, x in feats.items()}
    return {"r2": r2, "frames": int(len(data.target)), "train_frames": int(train.sum()),
            "episodes": int(len(eps)), "test_episodes": int(len(test_eps)), "video_features": int(data.video.shape[1]),
            "alpha": alpha}
