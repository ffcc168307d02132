"""How an episode ended: the outcome tracker on scripted episodes in the simulator, and its order of stages."""

import numpy as np
import pytest

from dynagrasp_data.collect.experts import make_expert
from dynagrasp_data.eval.outcomes import OUTCOMES, GoalTrace, OutcomeTracker

SEED = 1_000_000


def play(env, act, seed=SEED):
    """Run ``act(step, expert, tracker)`` until the episode ends; the tracker after every step, as the loop runs it."""
    env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    tracker = OutcomeTracker()
    t = 0
    while True:
        _, _, terminated, truncated, info = env.step(np.asarray(act(t, expert, tracker), np.float32))
        tracker.update(env, info)
        t += 1
        if terminated or truncated:
            return tracker.result()


def still(gripper=0.0):
    a = np.zeros(7, np.float32)
    a[6] = gripper
    return a


def test_the_expert_succeeds_and_an_arm_that_stays_home_never_reaches(env_cache):
    env = env_cache("base-1")
    assert play(env, lambda t, e, tr: e.act()) == ("success", 1)
    assert play(env, lambda t, e, tr: still()) == ("never reached", 0)


@pytest.mark.parametrize(("task", "held"), [("base-2", "held, too low"), ("speed-1", "held, not placed")])
def test_a_goal_let_go_is_dropped_and_one_still_in_the_fingers_is_held(env_cache, task, held):
    env = env_cache(task)  # a lift task and a place task
    grasped = {}

    def let_go(t, e, tr):  # the expert until it holds the ball for 5 steps, then the fingers open, the arm stays
        if tr.goals and tr.goals[0].held_now:
            grasped.setdefault("at", t)
        return e.act() if "at" not in grasped or t < grasped["at"] + 5 else still(0.0)

    assert play(env, let_go) == ("dropped", 0)
    grasped.clear()

    def keep(t, e, tr):  # the same, the fingers kept closed: held where it was, never over the basket
        if tr.goals and tr.goals[0].held_now:
            grasped.setdefault("at", t)
        return e.act() if "at" not in grasped or t < grasped["at"] + 5 else still(1.0)

    assert play(env, keep) == (held, 0)


def test_the_outcome_is_the_first_stage_the_goal_missed():
    def ended(**g):
        tr = OutcomeTracker(goals=[GoalTrace(**g)])
        return tr.result()[0]

    assert ended() == "never reached"
    assert ended(reached=True) == "never grasped"
    assert ended(reached=True, knocked=True) == "knocked off"
    assert ended(reached=True, held=True) == "dropped"
    assert ended(reached=True, held=True, held_now=True) == "held, not placed"
    assert OutcomeTracker(goals=[GoalTrace(reached=True, held=True, held_now=True)], lift=True).result()[0] == \
        "held, too low"
    assert OutcomeTracker(order_broken=True, placed=2).result() == ("order broken", 2)
    # Amount: the second of two goals is the one that stopped; the first stays placed
    two = OutcomeTracker(goals=[GoalTrace(reached=True, held=True), GoalTrace(reached=True)], current=1, placed=1)
    assert two.result() == ("never grasped", 1)
    assert {"success", "knocked off", "never reached"} <= set(OUTCOMES)


@pytest.mark.parametrize("task", ["amount-1"])
def test_an_amount_episode_counts_its_goals_placed(env_cache, task):
    assert play(env_cache(task), lambda t, e, tr: e.act()) == ("success", 2)
