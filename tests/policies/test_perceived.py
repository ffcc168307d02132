"""The ``perceived`` base: a perception net in front of a state policy, cached and evaluated through one path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE, OBS_TARGET
from dynagrasp_data.policies import resolve_policy
from dynagrasp_data.policies.perceived import PerceivedStateBase, task_state
from tests.helpers import save_tiny_perceived, save_tiny_target_diffusion
from tests.policies.test_one_path import _OneRowStore, _replayed_env


def _seen(item):  # a recorded frame as the evaluation would have rendered it (uint8)
    return {"pixels": {c: (item[OBS_IMAGES[c]].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy() for c in CAMERAS},
            "agent_pos": item[OBS_STATE].numpy()}


def test_task_state_is_the_position_now_and_the_finite_difference_over_the_lag():
    now, before = np.array([0.50, 0.10, 0.30, -0.20]), np.array([0.47, 0.12, 0.30, -0.20])
    np.testing.assert_allclose(task_state(now, before, 10), [0.50, 0.10, 0.09, -0.06, 0.30, -0.20], atol=1e-6)


def test_the_cached_chunk_is_the_one_the_evaluation_computes_from_the_views_it_was_shown(tiny_root, tmp_path):
    """Caching reads the recorded frames t - 8, t - 4, t (lag 4); the evaluation perceives the observations the
    loop showed it: the same chunk for the same seed. What it is fed comes from the views (another view at t - 4
    changes the chunk), not from the simulator, and a frame it was not shown is an error."""
    from dynagrasp_data.datasets import dataset_refs

    policy = resolve_policy("perceived", "fine", policy_path=save_tiny_perceived(tmp_path / "p", 4)).build()
    assert isinstance(policy, PerceivedStateBase) and policy.needs_images and policy.frame_offsets == (-8, -4, 0)
    fed = []
    chunk_batch = policy.policy.chunk_batch
    policy.policy.chunk_batch = lambda b, seed=None: fed.append(b) or chunk_batch(b, seed)
    [(shard, cached)] = policy.cache_shards(dataset_refs(tiny_root, ["speed-1"]), _OneRowStore(25), [0],
                                            batch_size=1, num_workers=0, on_rows=lambda n: None)
    assert shard == 0 and cached.shape == (1, 10, 7)
    assert fed[0][OBS_STATE].shape == (1, 2, 9) and fed[0][OBS_TARGET].shape == (1, 2, 6)

    env, _, info, item = _replayed_env(tiny_root, "speed-1", 0, 25)
    frames = {t: _replayed_env(tiny_root, "speed-1", 0, t)[3] for t in (17, 21)}
    info = {**info, "instruction": item["task"]}
    policy.reset(env, 0)
    policy.observe(17, _seen(frames[17]))
    with pytest.raises(RuntimeError, match=r"steps \[21\] were not observed"):
        policy.chunk(env, _seen(item), info)
    policy.observe(21, _seen(frames[21]))
    torch.manual_seed(0)  # the cache seeds a batch by its first row (row 0)
    live = policy.chunk(env, _seen(item), info)
    np.testing.assert_allclose(cached, live, atol=1e-5)
    np.testing.assert_allclose(fed[0][OBS_TARGET], fed[-1][OBS_TARGET], atol=1e-5)
    policy.reset(env, 0)
    policy.observe(17, _seen(frames[17]))
    policy.observe(21, _seen(frames[17]))  # another view at t - 4: another perceived state, another chunk
    torch.manual_seed(0)
    assert not np.allclose(policy.chunk(env, _seen(item), info), live, atol=1e-4)


def test_a_checkpoint_without_both_parts_is_refused_naming_what_it_lacks(tmp_path):
    state_only = save_tiny_target_diffusion(tmp_path / "s", 4)
    with pytest.raises(FileNotFoundError, match="perception.json"):
        PerceivedStateBase(state_only)
    import json

    bad = save_tiny_perceived(tmp_path / "p", 4)
    cfg = json.loads((bad / "perception.json").read_text())
    (bad / "perception.json").write_text(json.dumps({**cfg, "lag": 5}))
    with pytest.raises(ValueError, match="t - 5 and t"):
        PerceivedStateBase(bad)
