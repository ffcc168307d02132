"""Feature keys and their meaning, defined once for the whole toolkit (env, datasets, caches, models)."""

from __future__ import annotations

FPS = 30
HORIZON = 10  # H: actions per chunk (10 control steps at 30 Hz = 333 ms), the paper's
HISTORY = 5  # L: frames per view in DynaWM's video clip, the paper's
DEFAULT_N_ACTION_STEPS = 5  # M: chunk actions executed before the closed loop replans (why 5: eval/loop.py)
IMAGE_SIZE = 256
CAMERAS = ("front", "side", "wrist")

OBS_IMAGE_PREFIX = "observation.images"
OBS_IMAGES = {cam: f"{OBS_IMAGE_PREFIX}.{cam}" for cam in CAMERAS}
OBS_STATE = "observation.state"
#: privileged (the recordings do not hold it): the task target's world x, y (m) and vx, vy (m/s) and its basket's x, y
#: (:data:`dynagrasp_data.policies.lerobot.TASK_STATE_FIELDS`); a lerobot checkpoint trained with it
#: (the ``perceived`` base's state policy, :mod:`dynagrasp_data.cache.perceived`) is fed it from the simulator in
#: evaluation
OBS_TARGET = "observation.environment_state"
ACTION = "action"

#: 9-D state: the seven arm joint angles (rad) and the two finger slide positions (m, 0 = closed, 0.04 = open).
STATE_NAMES = tuple(f"joint{i}" for i in range(1, 8)) + ("finger_left", "finger_right")
#: 7-D action: end-effector delta position (m, world frame), delta rotation (axis-angle, rad, world frame),
#: gripper command (0 = open, 1 = closed).
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
STATE_DIM = len(STATE_NAMES)
ACTION_DIM = len(ACTION_NAMES)

#: Where an episode's demonstration comes from (``collect --source``).
SOURCES = ("scripted", "teleop", "recovery")
#: The most targets a task has (Amount: up to 3), the width of the per-target columns below.
MAX_TARGETS = 3
#: Per-frame columns that carry each episode's own facts inside the dataset, constant over the episode. LeRobot's
#: edit tools (``lerobot-edit-dataset`` delete_episodes, split, merge) copy every data column but write their own
#: metadata, so what the jobs need of an episode (its seed, which task and source it is, where the expert took
#: over, the targets' drawn speeds) is recovered from these where our sidecar is gone. Names outside
#: ``observation.*`` and ``action``: lerobot's policies do not read them.
EPISODE_SEED = "dynagrasp.seed"  # int64 (1,): the episode's seed
EPISODE_TASK = "dynagrasp.task"  # int64 (1,): the task's code (datasets.task_code: crc32 of its name)
EPISODE_SOURCE = "dynagrasp.source"  # int64 (1,): index into SOURCES
EPISODE_EXPERT_FROM = "dynagrasp.expert_from"  # int64 (1,): the first frame whose action is the expert's (0: all)
EPISODE_SPEEDS = "dynagrasp.target_speeds"  # float32 (MAX_TARGETS,): each target's drawn speed (m/s), -1: none
EPISODE_COLUMNS = {
    EPISODE_SEED: ("int64", 1),
    EPISODE_TASK: ("int64", 1),
    EPISODE_SOURCE: ("int64", 1),
    EPISODE_EXPERT_FROM: ("int64", 1),
    EPISODE_SPEEDS: ("float32", MAX_TARGETS),
}
