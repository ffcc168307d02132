"""The gymnasium environment of one DynaGrasp-32 task.

Observation (lerobot's gym convention, so ``lerobot.envs.utils.preprocess_observation`` maps it to
``observation.images.<cam>`` and ``observation.state``)::

    {"pixels": {"front": (256, 256, 3) uint8, "side": ..., "wrist": ...}, "agent_pos": (9,) float32}

Action: (7,) float, see :mod:`dynagrasp_data.sim.controller` for units and limits.
Reward: 1.0 on the step the task succeeds, else 0.0. ``terminated`` on success, ``truncated`` at ``max_steps``.
Observation bounds are the real ones: images 0..255, the state within the arm's and fingers' joint ranges
(+- ``LIMIT_MARGIN``).
``task_description`` is the episode's instruction (what ``lerobot-eval`` hands a policy as ``task``, and each
dataset frame's ``task``); ``task`` the task's name.
``info``: ``success`` and ``is_success`` (the same; the key ``lerobot-eval`` reads), ``instruction``, ``task``,
``family``, ``step``, ``seed``, the privileged ``objects`` states
(position, quaternion, linear and angular velocity, shape, colour, size, target flag), ``baskets``
(position, colour), ``ee_pos``, the episode draw and the success rule's own fields.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from dynagrasp_data.features import CAMERAS, FPS, IMAGE_SIZE, STATE_DIM
from dynagrasp_data.sim.controller import ACTION_HIGH, ACTION_LOW, DeltaEEController, validate_action
from dynagrasp_data.sim.episode import EpisodeDraw, apply_episode, draw_episode
from dynagrasp_data.sim.scene import build_scene
from dynagrasp_data.sim.success import SuccessTracker
from dynagrasp_data.sim.tasks import TaskSpec, get_task

SUBSTEPS = 17  # physics steps per control step (timestep = 1/510 s)
#: The state's bounds are the joint ranges widened by this (rad or m): joint limits are soft constraints, and the
#: fingers pass theirs by up to ~1e-5 m while gripping (measured on speed-2 expert episodes).
LIMIT_MARGIN = 1e-3


class DynaGraspEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str | TaskSpec,
        quality: bool = False,
        render_images: bool = True,
        max_steps: int | None = None,
        render_mode: str | None = "rgb_array",
    ):
        self.spec_task: TaskSpec = get_task(task) if isinstance(task, str) else task
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.quality = quality
        self.render_images = render_images
        self.max_steps = int(max_steps or self.spec_task.max_steps)
        self.model, self.ids = build_scene(self.spec_task, quality=quality)
        self.data = mujoco.MjData(self.model)
        self._key_dir = self.model.light_dir[list(self.ids.key_lights)][0].copy()
        self._key_diffuse = self.model.light_diffuse[list(self.ids.key_lights)][0].copy()
        self.controller = DeltaEEController()
        self.tracker = SuccessTracker(self.spec_task)
        self._renderer: mujoco.Renderer | None = None
        self.episode: EpisodeDraw | None = None
        self.instruction = self.spec_task.instruction
        self.steps = 0
        img = gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
        joints = [int(np.flatnonzero(self.model.jnt_qposadr == q)[0]) for q in (*self.ids.arm_qpos, *self.ids.finger_qpos)]
        # (9, 2): the state's joint ranges (rad, m), widened by the few microns MuJoCo's soft limits let a joint pass
        limits = self.model.jnt_range[joints] + np.array([-LIMIT_MARGIN, LIMIT_MARGIN])
        assert limits.shape == (STATE_DIM, 2) and bool(self.model.jnt_limited[joints].all())
        limits = limits.astype(np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({cam: img for cam in CAMERAS}),
                "agent_pos": gym.spaces.Box(limits[:, 0], limits[:, 1], (STATE_DIM,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31))
        self.episode = draw_episode(self.spec_task, seed)
        apply_episode(self.model, self.data, self.ids, self.spec_task, self.episode, self._key_dir, self._key_diffuse)
        self.instruction = self.spec_task.instruction_for([o.color for o in self.episode.objects])
        self.controller.reset(self._robot_q())
        self.tracker.reset()
        self.steps = 0
        status = self.tracker.update(self.model, self.data, self.ids, self.episode, 0)
        return self._obs(), self._info(status)

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        a = validate_action(action)
        arm, finger = self.controller.step(a, self.data.site_xpos[self.ids.ee_site].copy())
        self.data.ctrl[list(self.ids.arm_actuators)] = arm
        self.data.ctrl[list(self.ids.finger_actuators)] = finger
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.steps += 1
        status = self.tracker.update(self.model, self.data, self.ids, self.episode, self.steps)
        obs = self._obs()
        if not np.all(np.isfinite(obs["agent_pos"])):
            raise FloatingPointError(f"{self.spec_task.name}: simulation diverged at step {self.steps}")
        terminated = bool(status["success"])
        truncated = (not terminated) and self.steps >= self.max_steps
        return obs, float(terminated), terminated, truncated, self._info(status)

    def render(self) -> np.ndarray:
        """The three views side by side, (256, 768, 3) uint8."""
        return np.concatenate([self.render_camera(c) for c in CAMERAS], axis=1)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    @property
    def task_description(self) -> str:
        """The episode's instruction (lerobot's name for the language a policy is given)."""
        return self.instruction

    @property
    def task(self) -> str:
        return self.spec_task.name

    # ------------------------------------------------------------------ helpers
    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
            self._scene_option = mujoco.MjvOption()
        return self._renderer

    def render_camera(self, cam: str) -> np.ndarray:
        r = self.renderer
        r.update_scene(self.data, camera=cam, scene_option=self._scene_option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.quality
        return r.render()

    def _robot_q(self) -> np.ndarray:
        return self.data.qpos[list(self.ids.arm_qpos) + list(self.ids.finger_qpos)].copy()

    def _obs(self) -> dict[str, Any]:
        state = self._robot_q().astype(np.float32)
        if self.render_images:
            pixels = {cam: self.render_camera(cam) for cam in CAMERAS}
        else:
            pixels = {cam: np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8) for cam in CAMERAS}
        return {"pixels": pixels, "agent_pos": state}

    def object_states(self) -> list[dict[str, Any]]:
        out = []
        for i, (ob, draw) in enumerate(zip(self.spec_task.objects, self.episode.objects, strict=True)):
            b = self.ids.object_bodies[i]
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, b, vel, 0)
            out.append(
                {
                    "shape": ob.shape,
                    "color": draw.color,
                    "size": draw.size,
                    "is_target": ob.is_target,
                    "pos": self.data.xpos[b].copy(),
                    "quat": self.data.xquat[b].copy(),
                    "linvel": vel[3:].copy(),
                    "angvel": vel[:3].copy(),
                }
            )
        return out

    def _info(self, status: dict) -> dict[str, Any]:
        return {
            **status,
            "is_success": bool(status["success"]),
            "task": self.spec_task.name,
            "family": self.spec_task.family,
            "instruction": self.instruction,
            "step": self.steps,
            "seed": self.episode.seed,
            "objects": self.object_states(),
            "baskets": [
                {"color": b.color, "pos": self.data.xpos[self.ids.basket_bodies[i]].copy()}
                for i, b in enumerate(self.spec_task.baskets)
            ],
            "ee_pos": self.data.site_xpos[self.ids.ee_site].copy(),
            "episode": self.episode,
        }


def make_env(task: str, **kwargs) -> DynaGraspEnv:
    """``make_env("obstacle-2")``: the environment of one registered task (``UnknownNameError`` if unknown)."""
    return DynaGraspEnv(task, **kwargs)
