"""Caching and evaluation call the same policy object: the chunk cached for a frame is the chunk the evaluation
method computes at that state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynagrasp_data.cache.job import CacheConfig, run_cache
from dynagrasp_data.datasets import episode_seeds, repo_id
from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE
from dynagrasp_data.policies import resolve_policy
from dynagrasp_data.policies.reactive import row_rng
from dynagrasp_data.sim.env import make_env
from dynagrasp_data.stores.chunks import ChunkStore


def _replayed_env(tiny_root, task: str, episode: int, frame: int):
    """A live env at ``frame`` of a recorded episode, and the dataset item there."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id(task), root=tiny_root / task)
    start = int(ds.meta.episodes["dataset_from_index"][episode])
    actions = np.asarray(ds.hf_dataset.select(range(start, start + frame))["action"], np.float32)
    env = make_env(task, render_images=False)
    obs, info = env.reset(seed=episode_seeds(tiny_root / task)[episode])
    for a in actions:
        obs, _, _, _, info = env.step(a)
    return env, obs, info, ds[start + frame]


def test_reactive_coarse_cached_chunk_is_the_evaluation_chunk(tiny_root, tmp_path):
    store = ChunkStore.open(run_cache(CacheConfig(vla="reactive", ckpt="coarse", root=tiny_root, tasks=["base-2"],
                                                  out=tmp_path)).store)
    policy = resolve_policy("reactive", "coarse").build()  # what `dynagrasp eval --vla reactive` builds
    env, obs, info, _ = _replayed_env(tiny_root, "base-2", 1, 20)
    policy.reset(env, 123)
    policy.rng = row_rng("base-2", 1, 20)  # the cached row's noise draw
    live = policy.chunk(env, obs, info)[0]
    np.testing.assert_array_equal(store.read(store.row_of(0, 1, 20)), live)
    exact = resolve_policy("reactive", "fine").build().chunk(env, obs, info)[0]
    assert not np.array_equal(exact, live)  # the coarse checkpoint's observation noise is in the cached chunk


@pytest.mark.slow
def test_lerobot_cached_chunk_is_the_evaluation_chunk(tiny_root, tmp_path):
    from dynagrasp_data.testing.checkpoints import init_act_checkpoint

    ckpt = init_act_checkpoint(tiny_root / "base-2", tmp_path / "act", dim_model=32, dim_feedforward=64, n_heads=2,
                               n_encoder_layers=1, n_decoder_layers=1, use_vae=False)
    store = ChunkStore.open(run_cache(CacheConfig(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"],
                                                  out=tmp_path, policy_path=str(ckpt), rows_per_shard=64)).store)
    policy = resolve_policy("act", "coarse", policy_path=ckpt).build()
    env, obs, info, item = _replayed_env(tiny_root, "base-2", 0, 7)
    # the evaluation sees rendered pixels; here it is handed the recorded frame itself (uint8, as rendered)
    obs = {"pixels": {c: (item[OBS_IMAGES[c]].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy() for c in CAMERAS},
           "agent_pos": item[OBS_STATE].numpy()}
    live = policy.chunk(env, obs, {**info, "instruction": item["task"]})[0]
    np.testing.assert_allclose(store.read(store.row_of(0, 0, 7)), live, atol=1e-5)


class _OneRowStore:
    """The two chunk-store methods ``cache_shards`` reads, for one shard of one row: (dataset 0, episode 0, frame)."""

    def __init__(self, frame: int):
        self.frame = frame

    def shard_rows(self, shard: int) -> tuple[int, int]:
        return 0, 1

    def index(self, rows: slice) -> np.ndarray:
        return np.array([[0, 0, self.frame]])


def test_a_history_checkpoint_caches_the_chunk_the_evaluation_computes(tiny_root, tmp_path):
    """A base with an observation history (``dynagrasp_diffusion``, frames 4 steps apart): caching stacks the
    recorded frames t - 4 and t, the evaluation the observations the loop showed it; same chunk for the same seed
    (the cache seeds a batch by its first row, row 0 here). A frame it was not shown is an error, not a silent zero
    image."""
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.testing.checkpoints import init_diffusion_checkpoint

    ckpt = init_diffusion_checkpoint(tiny_root / "base-2", tmp_path / "d", n_obs_steps=2, obs_stride=4,
                                     resize_shape=(32, 32), down_dims=(16, 32), diffusion_step_embed_dim=16,
                                     spatial_softmax_num_keypoints=8, num_inference_steps=2, noise_scheduler_type="DDIM")
    policy = resolve_policy("diffusion", "coarse", policy_path=ckpt).build()
    assert policy.frame_offsets == (-4, 0)
    [(shard, cached)] = policy.cache_shards(dataset_refs(tiny_root, ["speed-1"]), _OneRowStore(9), [0], batch_size=1,
                                            num_workers=0, on_rows=lambda n: None)

    def seen(item):  # the recorded frame as the evaluation would have rendered it (uint8)
        return {"pixels": {c: (item[OBS_IMAGES[c]].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
                           for c in CAMERAS}, "agent_pos": item[OBS_STATE].numpy()}

    env, _, info, item = _replayed_env(tiny_root, "speed-1", 0, 9)
    *_, earlier = _replayed_env(tiny_root, "speed-1", 0, 5)
    policy.reset(env, 0)
    with pytest.raises(RuntimeError, match=r"steps \[5\] were not observed"):
        policy.chunk(env, seen(item), {**info, "instruction": item["task"]})
    policy.observe(5, seen(earlier))
    torch.manual_seed(0)
    live = policy.chunk(env, seen(item), {**info, "instruction": item["task"]})
    np.testing.assert_allclose(cached, live, atol=1e-5)
    policy.reset(env, 0)
    policy.observe(5, seen(item))  # frame 9 shown as step 5's too: the chunk reads the past frame, another chunk
    assert not np.allclose(policy.chunk(env, seen(item), {**info, "instruction": item["task"]}), live, atol=1e-3)
