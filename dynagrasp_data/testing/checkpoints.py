"""Untrained lerobot checkpoints for smoke runs, benchmarks and tests that need a real policy but no training."""

from __future__ import annotations

from pathlib import Path

from dynagrasp_data.datasets import repo_id
from dynagrasp_data.features import ACTION


def init_act_checkpoint(stats: str | Path | dict, out: str | Path, seed: int = 0, **config) -> Path:
    """Save an *untrained* ACT (random weights, ResNet-18 from scratch, lerobot's layout) to ``out``: a real lerobot
    policy for smoke runs, benchmarks and tests with no training. ``stats``: a dataset directory (its normalisation
    stats are used) or a stats dict. ``config`` overrides ACTConfig fields (e.g. ``dim_model=32`` for a tiny one)."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from dynagrasp_data.features import CAMERAS, IMAGE_SIZE, OBS_IMAGES, OBS_STATE, STATE_DIM

    if not isinstance(stats, dict):
        stats = LeRobotDatasetMetadata(repo_id(Path(stats).name), root=Path(stats)).stats
    feats = {OBS_IMAGES[c]: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)) for c in CAMERAS}
    feats[OBS_STATE] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    settings = {"chunk_size": 10, "n_action_steps": 10, "pretrained_backbone_weights": None, "device": "cpu", **config}
    cfg = ACTConfig(input_features=feats, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))}, **settings)
    torch.manual_seed(seed)
    policy = ACTPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return Path(out)
