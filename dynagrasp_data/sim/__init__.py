"""DynaGrasp-32 in MuJoCo: the Panda scene, the task registry, the gymnasium environment."""

from dynagrasp_data.sim.env import DynaGraspEnv, make_env
from dynagrasp_data.sim.gym_registration import register_envs
from dynagrasp_data.sim.tasks import TASKS, get_task, select_tasks, task_names

register_envs()

__all__ = ["TASKS", "DynaGraspEnv", "get_task", "make_env", "register_envs", "select_tasks", "task_names"]
