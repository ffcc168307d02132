"""The scripted experts: they succeed, predict correctly, repeat themselves and move smoothly."""

import numpy as np
import pytest

from dynagrasp_data.collect.experts import EXPERTS, Predictor, make_expert
from dynagrasp_data.sim.tasks import FAMILIES
from tests.helpers import HOLD


def _rollout(env, seed):
    obs, info = env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset(obs, info)
    actions = []
    while True:
        a = expert.act(obs, info)
        actions.append(a)
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return bool(terminated), np.array(actions), info


def test_one_expert_configuration_per_family():
    assert sorted(EXPERTS.names()) == sorted(FAMILIES)


@pytest.mark.parametrize("name", ["base-1", "base-2", "objects-3", "obstacle-2", "environment-6", "speed-6"])
def test_expert_succeeds(name, env_cache):
    env = env_cache(name, render_images=False)
    results = [_rollout(env, seed)[0] for seed in (100, 101, 102)]
    assert sum(results) >= 2, results


@pytest.mark.slow
@pytest.mark.parametrize("name", ["amount-2", "amount-4"])
def test_expert_sequences_amount_goals_in_order(name, env_cache):
    env = env_cache(name, render_images=False)
    ok, _, info = _rollout(env, 100)
    assert ok
    firsts = info["first_placed"]
    assert firsts == sorted(firsts)  # ordered tasks: placed in the instructed order


def test_expert_is_deterministic(env_cache):
    env = env_cache("obstacle-1", render_images=False)
    _, a1, _ = _rollout(env, 7)
    _, a2, _ = _rollout(env, 7)
    np.testing.assert_array_equal(a1, a2)


def test_expert_motion_is_smooth_and_never_idles(env_cache):
    env = env_cache("speed-2", render_images=False)
    ok, actions, _ = _rollout(env, 3)
    assert ok
    dpos = actions[:, :3]
    jerk = np.linalg.norm(np.diff(dpos, axis=0), axis=1)
    assert jerk.max() <= 1.8 / 30 / 30 + 1e-9  # acceleration-limited: <= 2 mm/step change of a per-step delta
    still = np.linalg.norm(dpos, axis=1) < 5e-4
    longest, run = 0, 0
    for s in still:
        run = run + 1 if s else 0
        longest = max(longest, run)
    assert longest <= 8  # only the gripper's own closing/opening time


def test_predictor_matches_the_simulation_through_a_rebound(env_cache):
    env = env_cache("obstacle-1", render_images=False)
    env.reset(seed=0)
    pos, vel = Predictor(env).predict(60)
    actual = []
    for _ in range(60):
        _, *_, info = env.step(HOLD)
        actual.append(info["objects"][0]["pos"])
    np.testing.assert_allclose(pos[1:, 0], np.array(actual), atol=1e-6)
    assert vel[0, 0, 1] > 0 > vel[-1, 0, 1]  # it did rebound off the wall within the window
