"""Family semantics: what makes each family what the paper says it is, measured in the simulator."""

import dataclasses

import numpy as np
import pytest

from dynagrasp_data.sim import make_env
from dynagrasp_data.sim.episode import draw_episode
from dynagrasp_data.sim.tasks import get_task, select_tasks
from dynagrasp_data.sim.tasks.spec import SceneSpec
from tests.helpers import HOLD


@pytest.mark.parametrize("name", select_tasks("speed"))
def test_speed_varies_across_seeds_by_at_least_2x(name):
    spec = get_task(name)
    speeds = [draw_episode(spec, s).objects[0].speed for s in range(40)]
    assert max(speeds) / min(speeds) >= 2.0


def _path_changes(env, seed, steps=150, angle_deg=30.0):
    _, info = env.reset(seed=seed)
    t = env.spec_task.targets[0]
    v0 = info["objects"][t]["linvel"][:2].copy()
    for _ in range(steps):
        _, *_, info = env.step(HOLD)
        v = info["objects"][t]["linvel"][:2]
        if np.linalg.norm(v) > 1e-3:
            cos = v @ v0 / (np.linalg.norm(v) * np.linalg.norm(v0))
            if cos < np.cos(np.deg2rad(angle_deg)):
                return True
    return False


@pytest.mark.parametrize("name", select_tasks("obstacle"))
def test_obstacles_change_the_targets_path_without_the_robot(name, env_cache):
    env = env_cache(name, render_images=False)
    changed = [_path_changes(env, seed) for seed in range(8)]
    assert sum(changed) >= 6, changed


def test_base_targets_keep_their_path(env_cache):
    env = env_cache("base-1", render_images=False)
    assert not any(_path_changes(env, seed, steps=90) for seed in range(4))


@pytest.mark.parametrize("name", select_tasks("environment"))
def test_environment_tasks_render_visibly_differently_from_the_plain_scene(name):
    spec = get_task(name)
    plain = dataclasses.replace(spec, scene=SceneSpec())
    diffs = []
    for seed in range(3):
        a = make_env(spec)
        b = make_env(plain)
        fa, _ = a.reset(seed=seed)
        fb, _ = b.reset(seed=seed)
        d = np.abs(fa["pixels"]["front"].astype(int) - fb["pixels"]["front"].astype(int)).max(axis=-1)
        diffs.append(float((d > 25).mean()))
        a.close()
        b.close()
    assert np.median(diffs) > 0.005, diffs


def test_targets_stay_within_reach_for_a_while(env_cache):
    # A good policy can intercept: in its first 6 seconds every single-target task keeps its target on the table
    # and inside the arm's reach (< 0.8 m from the base) for at least 3 seconds, with the robot holding still.
    for name in select_tasks("base,objects,speed"):
        env = env_cache(name, render_images=False)
        _, info = env.reset(seed=0)
        inside = 0
        for _ in range(180):
            _, *_, info = env.step(HOLD)
            p = info["objects"][0]["pos"]
            inside += bool(p[2] > 0 and np.linalg.norm(p[:2]) < 0.8)
        assert inside >= 90, name
