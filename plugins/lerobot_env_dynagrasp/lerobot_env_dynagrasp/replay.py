"""Make a ``dynagrasp_replay`` checkpoint from a DynaGrasp-1600 task dataset (``python -m
lerobot_env_dynagrasp.replay <dataset dir> <out dir>``), then ``lerobot-eval --policy.path=<out dir> ...``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch


def make_replay_checkpoint(dataset: str | Path, out: str | Path, thumbnail: int = 16, n_action_steps: int = 5) -> Path:
    """Write a replay policy holding every frame of the LeRobot dataset at ``dataset`` (its states, actions and
    front-view thumbnails) to ``out`` (config.json, model.safetensors, processors), loadable by lerobot's factory."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from dynagrasp_data.datasets import repo_id
    from dynagrasp_data.features import ACTION, OBS_IMAGES, OBS_STATE
    from lerobot_env_dynagrasp.configuration_dynagrasp_replay import DynagraspReplayConfig
    from lerobot_env_dynagrasp.modeling_dynagrasp_replay import DynagraspReplayPolicy, thumbnails

    dataset, out = Path(dataset), Path(out)
    if not (dataset / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{dataset} is not a LeRobot dataset (no meta/info.json)")
    ds = LeRobotDataset(repo_id(dataset.name), root=dataset)
    table = ds.hf_dataset.with_format("numpy", columns=[ACTION, OBS_STATE, "episode_index"])[:]
    states, actions = (np.stack(table[k]).astype(np.float32) for k in (OBS_STATE, ACTION))
    episodes = np.asarray(table["episode_index"], np.int64)
    ends = np.asarray(ds.meta.episodes["dataset_to_index"], np.int64)[episodes]  # (N,) past each frame's episode
    views = torch.cat([thumbnails(ds[i][OBS_IMAGES["front"]][None], thumbnail) for i in range(len(ds))])
    features = dataset_to_policy_features(ds.meta.features)
    cfg = DynagraspReplayConfig(
        input_features={k: f for k, f in features.items() if k != ACTION},
        output_features={ACTION: features[ACTION]}, num_frames=len(states), thumbnail=thumbnail,
        n_action_steps=n_action_steps, device="cpu")
    policy = DynagraspReplayPolicy(cfg)
    policy.states.copy_(torch.from_numpy(states))
    policy.actions.copy_(torch.from_numpy(actions))
    policy.views.copy_(views)
    policy.episode_end.copy_(torch.from_numpy(ends))
    pre, post = make_pre_post_processors(cfg)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return out


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) != 3:
        sys.exit("usage: python -m lerobot_env_dynagrasp.replay <dataset dir> <out dir>")
    print(make_replay_checkpoint(sys.argv[1], sys.argv[2]))
