"""Recovery demonstrations: the DynaWM arm drives exactly as evaluated, the expert takes over at T, training sees
only the expert's frames."""

import json

import numpy as np
import pytest

from dynagrasp_data.eval.loop import DynaWMRef, LoopConfig, Regenerator, run_episode
from dynagrasp_data.eval.recovery import RecoverySpec, TakeoverPolicy
from dynagrasp_data.policies import resolve_policy
from tests.helpers import save_tiny_dynawm

SEED = 123


def _roll(env, policy, seed):
    """The collection loop's actions (collect.rollout.run_episode without the recording)."""
    obs, info = env.reset(seed=seed)
    policy.reset(obs, info)
    out = []
    while True:
        a = np.asarray(policy.act(obs, info), np.float32)
        out.append(a)
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return np.stack(out), info


@pytest.fixture(scope="module")
def tiny_full(tmp_path_factory):
    """A noise-start DynaWM whose every layer is random (the zero-initialised output layers too), so its chunks depend
    on the frame history, the state and the base chunk: its arm is not the base's, and a wrong input shows."""
    return save_tiny_dynawm(tmp_path_factory.mktemp("rec") / "full", variant="full", seed=3, random_head=True)


@pytest.fixture(scope="module")
def tiny_residual(tmp_path_factory):
    """Untrained residual DynaWM: its arm is the base's (do-no-harm), a reasonable driver for the expert to take over."""
    return save_tiny_dynawm(tmp_path_factory.mktemp("rec") / "residual", variant="residual", seed=3)


@pytest.mark.parametrize("latency", [0, 2])
def test_before_the_takeover_the_arm_is_the_evaluated_dynawm_arm(env_cache, tiny_full, latency):
    """With the takeover beyond the episode, a recovery episode is the evaluation loop's DynaWM arm, action for action
    (same base noise, same flow noise, same gripper decision, same holds)."""
    env = env_cache("speed-1", render_images=True, max_steps=40)
    spec = RecoverySpec.resolve("reactive", "coarse", tiny_full, (1000, 1000), latency_steps=latency)
    from dynagrasp_data.collect.experts import make_expert

    policy = TakeoverPolicy(env, spec, spec.base.build(), Regenerator(spec.dynawm), make_expert(env))
    actions, _ = _roll(env, policy, SEED)
    want = run_episode(env, spec.base.build(), SEED, LoopConfig(latency_steps=latency), Regenerator(spec.dynawm))
    np.testing.assert_array_equal(actions, want.actions)
    assert policy.episode_meta()["expert_from"] == 1000


def test_after_the_takeover_the_expert_acts_and_t_is_a_function_of_the_seed(env_cache, tiny_residual):
    from dynagrasp_data.collect.experts import make_expert

    env = env_cache("base-2", render_images=True)
    spec = RecoverySpec.resolve("reactive", "coarse", tiny_residual, (10, 40))
    assert {spec.takeover_step(s) for s in range(200)} == set(range(10, 41))
    assert spec.takeover_step(SEED) == spec.takeover_step(SEED)
    policy = TakeoverPolicy(env, spec, spec.base.build(), Regenerator(spec.dynawm), make_expert(env))
    seed = SEED + 1  # (from seed 123's state at its T the ball is out of reach: the expert fails, not kept)
    actions, info = _roll(env, policy, seed)
    T = policy.episode_meta()["expert_from"]
    assert T == spec.takeover_step(seed)
    # the reactive coarse arm drives until T (it alone fails this episode); from T the expert re-plans and succeeds
    assert info["success"] and len(actions) > T
    alone = run_episode(env, spec.base.build(), seed, LoopConfig(), Regenerator(spec.dynawm))
    assert not alone.success
    early = alone.actions
    np.testing.assert_array_equal(actions[:T], early[:T])
    assert not np.array_equal(actions[T : T + 5], early[T : T + 5])


def test_recovery_collection_records_the_takeover_and_training_skips_the_arms_frames(tmp_path, tiny_residual):
    from dynagrasp_data.collect.runner import CollectConfig, collect
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.model.data import expert_from, open_sources
    from dynagrasp_data.stores.chunks import ChunkStore

    root = tmp_path / "ds"
    collect(CollectConfig(tasks=["base-2"], episodes=1, root=root))
    spec = RecoverySpec.resolve("reactive", "coarse", tiny_residual, (20, 30))
    report = collect(CollectConfig(tasks=["base-2"], episodes=3, root=root, source="recovery", recovery=spec, workers=2))
    assert report.tasks[0].saved == 3
    side = json.loads((root / "base-2" / "meta" / "dynagrasp.json").read_text())
    eps = side["episodes"]
    assert [e["source"] for e in eps] == ["scripted", "recovery", "recovery"]
    assert [e.get("expert_from") for e in eps[1:]] == [spec.takeover_step(e["seed"]) for e in eps[1:]]
    assert eps[1]["recovery"]["dynawm_hash"] == spec.dynawm.hash and "expert_from" not in eps[0]

    refs = dataset_refs(root, ["base-2"])
    firsts = expert_from(refs[0])
    assert firsts.tolist() == [0] + [e["expert_from"] for e in eps[1:]]
    # a chunk store over the three episodes: the training rows of the recovery episodes start at their T
    from dynagrasp_data.cache.job import CacheConfig, run_cache

    run_cache(CacheConfig(vla="reactive", ckpt="coarse", root=root, tasks=["base-2"], out=tmp_path / "c.zarr"))
    src = open_sources(refs, tmp_path / "c.zarr", "reactive", "coarse", val_fraction=0.0)
    lengths = [e["length"] for e in eps]
    assert len(src.train) == sum(n - f for n, f in zip(lengths, firsts, strict=True))
    assert src.not_expert == int(firsts.sum()) and src.describe()["not_expert_rows_dropped"] == src.not_expert
    for e in (1, 2):
        assert src.train[src.train[:, 2] == e][:, 3].min() == firsts[e]
    assert len(ChunkStore.open(tmp_path / "c.zarr").index()) == sum(lengths)  # cached for every frame
    skip = open_sources(refs, tmp_path / "c.zarr", "reactive", "coarse", val_fraction=0.0, takeover_skip=5)
    assert len(skip.train) == len(src.train) - 10 and skip.not_expert == src.not_expert + 10
    assert [skip.train[skip.train[:, 2] == e][:, 3].min() for e in (0, 1, 2)] == [0, firsts[1] + 5, firsts[2] + 5]


def test_recovery_needs_a_dynawm_and_a_sane_takeover(tiny_full):
    from dynagrasp_data.collect.runner import CollectConfig

    with pytest.raises(ValueError, match="--source recovery needs --dynawm"):
        CollectConfig(tasks=["base-2"], source="recovery")
    with pytest.raises(ValueError, match="--takeover"):
        RecoverySpec.resolve("reactive", "coarse", tiny_full, (30, 10))
    assert resolve_policy("reactive", "coarse").hash == RecoverySpec.resolve("reactive", "coarse", tiny_full, (5, 9)).base.hash
    assert DynaWMRef.resolve(tiny_full).hash == RecoverySpec.resolve("reactive", "coarse", tiny_full, (5, 9)).dynawm.hash
