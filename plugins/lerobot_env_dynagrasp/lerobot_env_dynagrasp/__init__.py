"""DynaGrasp-32 inside LeRobot's own tools: ``--env.type=dynagrasp`` for ``lerobot-eval`` and ``lerobot-train``.

LeRobot imports this distribution by itself (``register_third_party_plugins``: every installed distribution whose
name starts with ``lerobot_env_``); importing it registers :class:`DynaGraspEnvConfig`.

    lerobot-eval --policy.path=<checkpoint> --env.type=dynagrasp --env.task=speed-2 \\
        --eval.n_episodes=50 --eval.batch_size=5 --seed=1000000

``--env.task`` takes a task, a family (``speed``), ``all``, or a comma-separated list; each task is one vector env
of ``--eval.batch_size`` copies, grouped by family (``eval_info.json``'s ``per_task`` entries read ``task_group``
= family, ``task_id`` = the task's number: ``speed`` / 2 is ``speed-2``). Episode ``k`` of a task is reset with
seed ``--seed + k``, as ``dynagrasp eval --seed-start`` seeds its episode ``k``, so the two tools run the same
episodes.

It also registers ``--policy.type=dynagrasp_replay`` (:mod:`lerobot_env_dynagrasp.configuration_dynagrasp_replay`),
the oracle that replays a dataset's recorded actions: for the seeds a dataset was collected with it succeeds, in
either tool, which checks that env, dataset and seeds agree; and ``--policy.type=dynagrasp_diffusion``
(:mod:`lerobot_env_dynagrasp.configuration_dynagrasp_diffusion`), lerobot's Diffusion Policy with its observation
steps ``obs_stride`` control steps apart, so that a base trained on 64 px views sees the ball move.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, inherited by async vector env workers

from lerobot_env_dynagrasp.config import DynaGraspEnvConfig, make_task_env  # noqa: E402
from lerobot_env_dynagrasp.configuration_dynagrasp_diffusion import DynagraspDiffusionConfig  # noqa: E402
from lerobot_env_dynagrasp.configuration_dynagrasp_replay import DynagraspReplayConfig  # noqa: E402

__all__ = ["DynaGraspEnvConfig", "DynagraspDiffusionConfig", "DynagraspReplayConfig", "make_task_env"]
