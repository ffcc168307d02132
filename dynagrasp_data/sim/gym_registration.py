"""Register the ``dynagrasp/<task>`` gymnasium ids.

Importing ``dynagrasp_data.sim`` calls :func:`register_envs` (gymnasium 1.x has no plugin entry points);
``gymnasium.make("dynagrasp_data.sim:dynagrasp/base-1")`` does the import for you."""

from __future__ import annotations

import gymnasium as gym


def register_envs() -> None:
    from dynagrasp_data.sim.tasks import get_task, task_names

    for name in task_names():
        env_id = f"dynagrasp/{name}"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="dynagrasp_data.sim.env:DynaGraspEnv", kwargs={"task": name},
                         max_episode_steps=get_task(name).max_steps, disable_env_checker=True)
