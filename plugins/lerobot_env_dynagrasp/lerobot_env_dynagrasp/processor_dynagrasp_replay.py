"""Pre/post-processors of the replay policy: LeRobot's defaults with no statistics (identity normalisation: the
replayed actions are in action units already)."""

from __future__ import annotations

from lerobot.processor import make_default_pre_post_processors


def make_dynagrasp_replay_pre_post_processors(config, dataset_stats=None):
    return make_default_pre_post_processors(config, None, normalizer_device=config.device)
