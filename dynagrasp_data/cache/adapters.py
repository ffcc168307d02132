"""Frozen base policies behind one call: ``chunk(...) -> (B, H, 7)`` action chunks in action units.

* :class:`FrozenLeRobotPolicy` wraps any lerobot policy checkpoint (ACT, Diffusion, SmolVLA, pi0, pi0.5, X-VLA):
  lerobot's own pre-processor (normalisation, tokenisation of the instruction, device), ``predict_action_chunk``,
  and post-processor (un-normalisation). Input: a lerobot batch — ``observation.images.<cam>`` float (B, 3, H, W)
  in [0, 1], ``observation.state`` (B, 9), ``task`` list[str] — exactly what a ``LeRobotDataset`` frame holds.
* :class:`ReactivePolicy` is a privileged *diagnostic* baseline, clearly not a learned policy: it reads the
  simulator and plans every chunk towards where the target is **now**, ignoring its velocity — the failure mode
  the paper attributes to weak base policies. ``coarse`` adds Gaussian noise to the positions it observes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynagrasp_data.cache.policies import check_chunk, checkpoint_hash
from dynagrasp_data.cache.store import HORIZON
from dynagrasp_data.collect.experts import GRASP_OFFSET, MIN_GRASP_Z
from dynagrasp_data.sim.controller import MAX_DPOS
from dynagrasp_data.sim.episode import rest_height


class FrozenLeRobotPolicy:
    def __init__(self, path: str | Path, device: str = "cpu", horizon: int = HORIZON):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.path = str(path)
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = device
        self.config = cfg
        self.type = cfg.type
        if getattr(cfg, "n_obs_steps", 1) != 1:
            raise ValueError(f"{self.path}: a {cfg.type} checkpoint with n_obs_steps={cfg.n_obs_steps}; dynagrasp feeds "
                             "one observation per chunk (finetune-base trains with --policy.n_obs_steps=1)")
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.policy.eval()
        self.policy.requires_grad_(False)
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=self.path)
        self.hash = checkpoint_hash(self.path)
        self.horizon = horizon
        self._torch = torch

    def chunk(self, batch: dict, seed: int | None = None) -> np.ndarray:
        """(B, H, 7) float32 chunks for a lerobot batch; raises ChunkShapeError on a wrong shape or NaN.

        Flow-matching VLAs (SmolVLA, pi0, pi0.5, X-VLA) draw their initial noise from torch's global generator:
        ``seed`` seeds it first, so a chunk is a function of (checkpoint, batch, seed)."""
        if seed is not None:
            self._torch.manual_seed(seed)
        with self._torch.inference_mode():
            self.policy.reset()
            b = self.pre(dict(batch))
            if self.type == "diffusion" and b["observation.state"].ndim == 2:
                # lerobot's offline predict_action_chunk adds the observation-step axis to the images, not to the
                # state it then reads n_obs_steps from: (B, 9) -> (B, 1, 9)
                b["observation.state"] = b["observation.state"].unsqueeze(1)
            actions = self.policy.predict_action_chunk(b)
            actions = self.post(actions)
        return check_chunk(actions, self.horizon, f"{self.type} policy at {self.path}")


class ReactivePolicy:
    """Plans H steps towards the target's *current* position (then basket), from privileged simulator state.

    Stateless: the phase is read off the state (which goals are placed, whether the current object is held), so
    every frame's chunk can be computed independently — from a live env in evaluation, or by replaying a
    recorded episode from its seed when caching.
    """

    SPEED = 0.45  # m/s, commanded target speed
    HOVER_Z = 0.13
    CARRY_Z = 0.20

    def __init__(self, obs_noise: float = 0.0, seed: int = 0, horizon: int = HORIZON):
        self.obs_noise = obs_noise
        self.rng = np.random.default_rng(seed)
        self.horizon = horizon
        self.hash = f"reactive-noise{obs_noise:g}"
        self.type = "reactive"

    def _current_goal(self, env, info) -> tuple[int, int | None]:
        rule = env.spec_task.success
        if rule.kind == "lift":
            return env.spec_task.targets[0], None
        placed = info.get("placed") or [False] * len(rule.goals)
        for k, g in enumerate(rule.goals):
            if not placed[k]:
                return g.obj, g.basket
        g = rule.goals[-1]
        return g.obj, g.basket

    def chunk_from_env(self, env, info: dict) -> np.ndarray:
        """(1, H, 7) chunk for the env's current state."""
        obj, basket = self._current_goal(env, info)
        ids = env.ids
        p = env.data.xpos[ids.object_bodies[obj]].copy()
        if self.obs_noise:
            p[:2] += self.rng.normal(0.0, self.obs_noise, 2)
        size = env.episode.objects[obj].size
        half = rest_height(env.spec_task.objects[obj], size)
        cmd = env.controller.target_pos.copy()
        fingers = env.data.qpos[list(ids.finger_qpos)]
        closed = float(np.mean(fingers)) < 0.03
        # Held: the fingers stopped on the object (not fully shut) and it is between them.
        held = closed and float(np.mean(fingers)) > 0.004 and np.linalg.norm(p[:2] - cmd[:2]) < 0.03 and \
            abs(p[2] + GRASP_OFFSET - cmd[2]) < 0.03
        grasp_z = max(half + GRASP_OFFSET, MIN_GRASP_Z)
        step = min(self.SPEED / 30.0, MAX_DPOS)
        out = np.zeros((self.horizon, 7), np.float32)
        for k in range(self.horizon):
            if held and basket is None:  # lift
                goal, grip = np.array([cmd[0], cmd[1], 0.30]), 1.0
            elif held:  # carry, lower over the basket, release
                c = env.data.xpos[ids.basket_bodies[basket]]
                over = np.linalg.norm(cmd[:2] - c[:2]) < 0.015
                low_z = 0.008 + 0.025 + half + GRASP_OFFSET
                goal = np.array([c[0], c[1], low_z if over else self.CARRY_Z])
                grip = 0.0 if over and cmd[2] < low_z + 0.01 else 1.0
            else:  # chase the object where it is now
                d = np.linalg.norm(p[:2] - cmd[:2])
                z = grasp_z + float(np.clip((d - 0.006) / 0.05, 0.0, 1.0)) * (self.HOVER_Z - grasp_z)
                goal = np.array([p[0], p[1], z])
                grip = 1.0 if (closed or (d < 0.01 and cmd[2] - grasp_z < 0.01)) else 0.0
            delta = goal - cmd
            n = np.linalg.norm(delta)
            if n > step:
                delta *= step / n
            cmd = cmd + delta
            out[k, :3] = delta
            out[k, 6] = grip
        return out[None]
