"""Helpers the tests share (the conftest files hold only fixtures): tiny checkpoints, dataset readers, env tricks."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dynagrasp_data.datasets import repo_id  # noqa: E402
from dynagrasp_data.datasets import sidecar as read_sidecar  # noqa: E402
from dynagrasp_data.sim.env import DynaGraspEnv  # noqa: E402

DELTA_CAM = [-k / 30 for k in range(4, -1, -1)]  # a 5-frame history ending now
DELTA_ACT = [k / 30 for k in range(10)]  # a 10-step action chunk starting now
HOLD = np.zeros(7)


def teleport(env: DynaGraspEnv, obj: int, xyz, vel=(0.0, 0.0, 0.0)) -> None:
    """Put object ``obj`` at ``xyz`` (upright, at rest unless ``vel``) and recompute derived quantities."""
    q, dof = env.ids.object_qpos[obj], env.ids.object_dof[obj]
    env.data.qpos[q : q + 7] = (*xyz, 1.0, 0.0, 0.0, 0.0)
    env.data.qvel[dof : dof + 6] = (*vel, 0.0, 0.0, 0.0)
    mujoco.mj_forward(env.model, env.data)


def sidecar(ds_dir: Path) -> dict:
    """A dataset's sidecar record (``meta/dynagrasp.json``)."""
    return read_sidecar(ds_dir)


def episode_arrays(ds_dir: Path) -> dict:
    """``{"state": [per-episode (T, 9) arrays], "action": [...], "seed": [...]}`` read from the parquet data."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id(ds_dir.name), root=ds_dir)
    hf = ds.hf_dataset.with_format("numpy")
    ep_index = np.asarray(hf["episode_index"])
    out = {"state": [], "action": [], "seed": [e["seed"] for e in sidecar(ds_dir)["episodes"]]}
    for e in range(ds.num_episodes):
        rows = np.flatnonzero(ep_index == e)
        out["state"].append(np.stack(hf["observation.state"])[rows])
        out["action"].append(np.stack(hf["action"])[rows])
    return out


def save_tiny_dynawm(path, variant: str = "full", seed: int = 0, random_head: bool = False):
    """A randomly initialised ``debug``-size DynaWM with fitted normalisers, saved with ``save_pretrained``.

    At initialisation the output layers are zero, so the model ignores its inputs; ``random_head`` draws them too,
    for tests that must notice a wrong input (frames, state, base chunk)."""
    import torch

    from dynagrasp_data.model import DynaWM, make_config

    torch.manual_seed(seed)
    model = DynaWM(make_config("debug", variant))
    g = torch.Generator().manual_seed(seed)
    chunks = torch.randn(64, 10, 7, generator=g) * 0.01
    chunks[..., 6] = torch.rand(64, 10, generator=g)
    model.fit_normalizers(chunks, chunks + 0.002 * torch.randn(64, 10, 7, generator=g), torch.randn(64, 9, generator=g) * 0.3)
    if random_head:
        with torch.no_grad():
            for w in model.parameters():
                if not w.any():
                    w.copy_(0.05 * torch.randn(w.shape, generator=g))
    return model.save_pretrained(path)


def save_tiny_act(out):
    """A randomly initialised tiny ACT (ResNet-18 from scratch) with hand-made normalisation stats."""
    import numpy as np

    from dynagrasp_data.testing.checkpoints import init_act_checkpoint

    image = {"mean": np.full((3, 1, 1), 0.5, np.float32), "std": np.full((3, 1, 1), 0.25, np.float32)}
    stats = {f"observation.images.{c}": image for c in ("front", "side", "wrist")}
    stats["observation.state"] = {"mean": np.zeros(9, np.float32), "std": np.ones(9, np.float32)}
    stats["action"] = {"mean": np.zeros(7, np.float32), "std": np.full(7, 0.01, np.float32)}
    init_act_checkpoint(stats, out, dim_model=32, dim_feedforward=64, n_heads=2, n_encoder_layers=1,
                        n_decoder_layers=1, use_vae=False)
    return out


def save_tiny_history_diffusion(out, stride: int):
    """A randomly initialised tiny ``dynagrasp_diffusion`` (two observation steps ``stride`` control steps apart, 32 px,
    DDIM 2 steps) with hand-made normalisation stats."""
    import numpy as np

    from dynagrasp_data.testing.checkpoints import init_diffusion_checkpoint

    def box(n, lo, hi):
        return {"mean": np.full(n, (lo + hi) / 2, np.float32), "std": np.full(n, (hi - lo) / 4, np.float32),
                "min": np.full(n, lo, np.float32), "max": np.full(n, hi, np.float32)}

    stats = {f"observation.images.{c}": {k: v.reshape(3, 1, 1) for k, v in box(3, 0.0, 1.0).items()}
             for c in ("front", "side", "wrist")}
    stats["observation.state"], stats["action"] = box(9, -1.0, 1.0), box(7, -0.02, 0.02)
    return init_diffusion_checkpoint(stats, out, n_obs_steps=2, obs_stride=stride, resize_shape=(32, 32),
                                     down_dims=(16, 32), diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=8,
                                     num_inference_steps=2, noise_scheduler_type="DDIM")


def save_tiny_target_diffusion(out, stride: int):
    """A randomly initialised tiny ``dynagrasp_diffusion`` on the state and the target's state, no images (two
    observation steps ``stride`` apart, DDIM 2 steps), with hand-made normalisation stats."""
    import numpy as np

    from dynagrasp_data.testing.checkpoints import init_target_diffusion_checkpoint

    def box(n, lo, hi):
        return {"mean": np.full(n, (lo + hi) / 2, np.float32), "std": np.full(n, (hi - lo) / 4, np.float32),
                "min": np.full(n, lo, np.float32), "max": np.full(n, hi, np.float32)}

    stats = {"observation.state": box(9, -1.0, 1.0), "action": box(7, -0.02, 0.02)}
    return init_target_diffusion_checkpoint(stats, out, n_obs_steps=2, obs_stride=stride, down_dims=(16, 32),
                                            diffusion_step_embed_dim=16, num_inference_steps=2,
                                            noise_scheduler_type="DDIM")


def save_tiny_perceived(out, lag: int, size: int = 32):
    """An untrained ``perceived`` checkpoint: :func:`save_tiny_target_diffusion`'s state policy (observations ``lag``
    steps apart) and a randomly initialised small perception net at ``size`` px, whose flags say one goal, never
    placed (its positions random, its goal choice fixed)."""
    import torch

    from dynagrasp_data.policies.perceived import PERCEPTION_FORMAT, Perception

    path = save_tiny_target_diffusion(out, lag)
    torch.manual_seed(0)
    config = {"format": PERCEPTION_FORMAT, "size": size, "keypoints": 4, "width": 8, "lag": lag, "goals": 3,
              "vocab": ["ball", "lift", "red"], "mean": [0.5, 0.0, 0.5, 0.2], "std": [0.1] * 4,
              "state_mean": [0.0] * 9, "state_std": [1.0] * 9}
    net = Perception.make_net(config)
    with torch.no_grad():  # the last layer's flag rows: placed -10 for every slot, present +10 / -10 / -10
        last, g = net.head[-1], net.goals
        last.weight[4 * g:] = 0.0
        last.bias[4 * g:] = torch.tensor([-10.0] * g + [10.0] + [-10.0] * (g - 1))
    Perception(net, config).save(path)
    return path


def check_progress(events: list[dict], job: str) -> dict:
    """``events`` follow the progress protocol (:mod:`dynagrasp_data.progress`): one ``start`` of ``job`` first, one
    ``stop`` last, ``done`` never falling and never above ``total``; returns the start event."""
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and kinds.count("start") == 1, kinds[:3]
    assert kinds[-1] == "stop" and kinds.count("stop") == 1, kinds[-3:]
    start = events[0]
    assert start["job"] == job
    done = [e["done"] for e in events if e["event"] in ("start", "advance", "stop")]
    total = [e["total"] for e in events if e["event"] in ("start", "advance", "stop")]
    assert done == sorted(done), done
    pairs = list(zip(done, total, strict=True))
    assert all(0 <= d <= t for d, t in pairs), pairs
    return start


def run_script(script: str, env: dict, work) -> str:
    """``scripts/<script>`` run with ``env`` (and ``W=work``) added to the environment; its output, after asserting
    it exited 0."""
    import os
    import subprocess
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / script
    r = subprocess.run(["bash", str(path)], env={**os.environ, **env, "W": str(work)}, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout + r.stderr


def free_port() -> int:
    """A TCP port free on this machine now (for a launched job's rendezvous; a fixed one collides across workers)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
