"""``DynaGraspEnvConfig``: the LeRobot ``EnvConfig`` of DynaGrasp-32 (``--env.type=dynagrasp``).

The features are the datasets' own (:mod:`dynagrasp_data.features`): raw env keys ``pixels/<cam>`` (256, 256, 3)
uint8 and ``agent_pos`` (9,), mapped to ``observation.images.<cam>`` and ``observation.state`` (what
``lerobot.envs.utils.preprocess_observation`` produces from our observation dict), and ``action`` (7,): a policy
trained on DynaGrasp-1600 by ``lerobot-train`` or ``dynagrasp finetune-base`` runs here with no remapping and no
env processor. fps 30; the episode length is each task's own step limit unless ``episode_length`` is given.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import FreezeAfterEpisodeEnd

from dynagrasp_data.features import ACTION, ACTION_DIM, CAMERAS, FPS, IMAGE_SIZE, OBS_IMAGES, OBS_STATE, STATE_DIM


def _features() -> dict[str, PolicyFeature]:
    out = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
           "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))}
    for cam in CAMERAS:
        out[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(IMAGE_SIZE, IMAGE_SIZE, 3))
    return out


def _features_map() -> dict[str, str]:
    return {ACTION: ACTION, "agent_pos": OBS_STATE, **{f"pixels/{cam}": OBS_IMAGES[cam] for cam in CAMERAS}}


def make_task_env(task: str, max_steps: int | None = None) -> gym.Env:
    """One task's gymnasium env as LeRobot's vector envs hold it: ``dynagrasp/<task>`` (time limit = the episode
    length) inside LeRobot's :class:`FreezeAfterEpisodeEnd` (a sub-env whose episode ended stops simulating and
    rendering while the rest of its batch finishes). Top-level, so async vector env workers can unpickle it."""
    import dynagrasp_data.sim  # noqa: F401  (registers the dynagrasp/<task> ids)

    kwargs = {"max_steps": max_steps, "max_episode_steps": max_steps} if max_steps else {}
    return FreezeAfterEpisodeEnd(gym.make(f"dynagrasp/{task}", disable_env_checker=True, **kwargs))


def task_key(task: str) -> tuple[str, int]:
    """``speed-2`` -> ``("speed", 2)``: a task's suite (family) and task id in LeRobot's ``{suite: {id: env}}``."""
    family, _, number = task.rpartition("-")
    return family, int(number)


@EnvConfig.register_subclass("dynagrasp")
@dataclass
class DynaGraspEnvConfig(EnvConfig):
    #: a task (``speed-2``), a family (``speed``), ``all``, or a comma-separated list of those
    task: str = "base-1"
    fps: int = FPS
    #: control steps per episode; None: each task's own step limit (``dynagrasp tasks`` lists them)
    episode_length: int | None = None
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=_features)
    features_map: dict[str, str] = field(default_factory=_features_map)

    def __post_init__(self) -> None:
        from dynagrasp_data.sim.tasks import select_tasks

        if self.fps != FPS:
            raise ValueError(f"--env.fps: DynaGrasp-32 runs at {FPS} Hz (its controller and datasets), got {self.fps}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--env.episode_length must be >= 1, got {self.episode_length}")
        if self.render_mode != "rgb_array":
            raise ValueError(f"--env.render_mode must be rgb_array, got {self.render_mode!r}")
        try:
            self.tasks = select_tasks(self.task)
        except Exception as e:  # UnknownNameError with suggestions
            raise ValueError(f"--env.task: {e}") from None

    @property
    def gym_kwargs(self) -> dict:
        return {"max_steps": self.episode_length} if self.episode_length else {}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """``{family: {task number: VectorEnv of n_envs copies}}``, one vector env per task (as LIBERO's config
        builds one per task of a suite); async envs run each copy in its own process (forkserver)."""
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        from gymnasium.vector import AutoresetMode

        out: dict[str, dict[int, gym.vector.VectorEnv]] = {}
        for task in self.tasks:
            fns = [functools.partial(make_task_env, task, self.episode_length) for _ in range(n_envs)]
            if use_async_envs and n_envs > 1:
                vec = gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver")
            else:
                vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
            family, number = task_key(task)
            out.setdefault(family, {})[number] = vec
        return out
