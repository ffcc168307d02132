"""Each success rule, positively and negatively, by putting objects where the rule looks."""

import numpy as np
import pytest

from dynagrasp_data.sim.episode import rest_height
from dynagrasp_data.sim.tasks import get_task, select_tasks, task_names
from tests.helpers import HOLD, teleport

PLACE_TASKS = [n for n in task_names() if get_task(n).success.kind == "place"]


def _rest_z(env, obj):
    return rest_height(env.spec_task.objects[obj], env.episode.objects[obj].size)


def _basket_xy(env, basket):
    return env.data.xpos[env.ids.basket_bodies[basket]][:2].copy()


@pytest.mark.parametrize("name", ["base-1", "base-2"])
@pytest.mark.parametrize("lift, expected", [(0.19, False), (0.21, True)])
def test_lift_rule_threshold_is_020_m(name, lift, expected, env_cache):
    env = env_cache(name, render_images=False)
    env.reset(seed=0)
    teleport(env, 0, (0.6, 0.0, _rest_z(env, 0) + lift))
    status = env.tracker.update(env.model, env.data, env.ids, env.episode, 1)
    assert status["success"] is expected
    assert status["lift_height"] == pytest.approx(lift, abs=1e-9)


def _place_all(env, order, basket_of):
    """Drop the goal objects, in ``order``, into ``basket_of[goal]``; one env step after each."""
    spec = env.spec_task
    info = None
    for k in order:
        g = spec.success.goals[k]
        # Two objects in one basket: side by side.
        same = [j for j in order[: order.index(k)] if basket_of[j] == basket_of[k]]
        dx = 0.035 * len(same) - 0.0175 * (sum(basket_of[j] == basket_of[k] for j in order) - 1)
        x, y = _basket_xy(env, basket_of[k])
        teleport(env, g.obj, (x + dx, y, 0.008 + _rest_z(env, g.obj) + 0.002))
        _, reward, terminated, _, info = env.step(HOLD)
    # Park non-goal movers far away so they do not bump anything.
    return info, terminated, reward


@pytest.mark.parametrize("name", PLACE_TASKS)
def test_place_rule_right_basket_succeeds(name, env_cache):
    env = env_cache(name, render_images=False)
    env.reset(seed=3)
    goals = env.spec_task.success.goals
    info, terminated, reward = _place_all(env, list(range(len(goals))), [g.basket for g in goals])
    assert info["success"] and terminated and reward == 1.0


@pytest.mark.parametrize("name", PLACE_TASKS)
def test_place_rule_wrong_basket_fails(name, env_cache):
    env = env_cache(name, render_images=False)
    env.reset(seed=3)
    spec = env.spec_task
    goals = spec.success.goals
    # Shift every goal to the next basket (for shared-basket tasks, put everything in a basket no goal uses
    # or, if none is free, leave one object out).
    used = {g.basket for g in goals}
    free = [b for b in range(len(spec.baskets)) if b not in used]
    wrong = [free[0] if free else (g.basket + 1) % len(spec.baskets) for g in goals]
    info, terminated, _ = _place_all(env, list(range(len(goals))), wrong)
    assert not info["success"] and not terminated


def test_place_rule_needs_release_and_rim(env_cache):
    env = env_cache("objects-2", render_images=False)
    env.reset(seed=0)
    g = env.spec_task.success.goals[0]
    x, y = _basket_xy(env, g.basket)
    teleport(env, g.obj, (x, y, 0.30))  # above the basket, not in it
    _, _, terminated, _, info = env.step(HOLD)
    assert not info["success"]
    teleport(env, g.obj, (x + 0.09, y, 0.03))  # beside the basket
    _, _, terminated, _, info = env.step(HOLD)
    assert not info["success"]


@pytest.mark.parametrize("name", [n for n in select_tasks("amount") if get_task(n).success.ordered])
def test_ordered_tasks_fail_out_of_order(name, env_cache):
    env = env_cache(name, render_images=False)
    env.reset(seed=5)
    goals = env.spec_task.success.goals
    order = list(range(len(goals)))[::-1]
    info, terminated, _ = _place_all(env, order, [g.basket for g in goals])
    assert not info["success"] and info["order_broken"] and not terminated
    env.reset(seed=5)
    info, terminated, _ = _place_all(env, list(range(len(goals))), [g.basket for g in goals])
    assert info["success"] and terminated


@pytest.mark.parametrize("name", [n for n in select_tasks("amount") if not get_task(n).success.ordered])
def test_unordered_tasks_accept_any_order(name, env_cache):
    env = env_cache(name, render_images=False)
    env.reset(seed=5)
    goals = env.spec_task.success.goals
    info, terminated, _ = _place_all(env, list(range(len(goals)))[::-1], [g.basket for g in goals])
    assert info["success"] and terminated


def test_partial_amount_is_not_success(env_cache):
    env = env_cache("amount-3", render_images=False)
    env.reset(seed=1)
    g = env.spec_task.success.goals[0]
    x, y = _basket_xy(env, g.basket)
    teleport(env, g.obj, (x, y, 0.03))
    _, _, terminated, _, info = env.step(HOLD)
    assert info["placed"][0] and not info["success"] and not terminated
    assert np.sum(info["placed"]) == 1


def test_the_goal_worked_on_is_the_first_not_placed_and_the_last_once_all_are():
    import numpy as np

    from dynagrasp_data.sim.success import current_goals

    placed = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [1, 1, 1], [1, 1, 0]], bool)
    assert current_goals(placed, 3).tolist() == [0, 1, 0, 2, 2, 2]  # a knocked-out first goal is worked on again
    assert current_goals(placed, np.array([2, 2, 2, 2, 2, 1])).tolist() == [0, 1, 0, 1, 1, 0]  # slots past a count
