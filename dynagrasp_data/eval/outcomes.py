"""How an episode ended: the furthest stage its goal reached, from the simulator's state after every control step.

A success rate says how often; an outcome says where the rest stopped, which is what a diagnosis per family needs
(a base that never reaches a moving target has another problem than one that drops it over the basket). The
tracker follows the *current goal* (the first goal whose object is not placed, the rule every policy works by;
a lift task's target) and records, per goal, whether the arm reached its object (the end-effector within
:data:`REACH_M` of its centre, or any part of the robot touching it), whether the fingers held it off the table, and
whether it left the table. An episode's outcome is the first of:

* ``success``;
* ``order broken`` (an ordered task whose goals were placed out of order);
* ``knocked off`` (reached, never held, and then it left the table: the arm pushed it away; the table top is
  frictionless, so a pushed object glides until it falls);
* ``never reached`` (the arm never reached it, whether it glided off the table meanwhile or not);
* ``never grasped`` (reached, never held off the table, still on it);
* ``dropped`` (held, then neither held nor placed at the end);
* ``held, not placed`` (a place goal still in the fingers at the end) / ``held, too low`` (a lift goal held below the
  success height at the end).

``goals_placed`` counts the goals in their baskets at the end (the Amount family has two or three; a lift task's
goal counts once lifted). Reading the
positions and the finger contacts costs a few microseconds a step, nothing beside rendering.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dynagrasp_data.sim.success import current_goals, lift_height

#: an end-effector within this distance (m) of an object's centre has reached it (a gripper's grasp envelope)
REACH_M = 0.06
#: an object this far (m) off the table top and touched by the fingers is held
HELD_M = 0.01
#: an object whose centre is this far (m) below the table top has left the table
OFF_TABLE_M = 0.05

OUTCOMES = ("success", "order broken", "knocked off", "never reached", "never grasped", "dropped", "held, not placed",
            "held, too low")


def robot_contacts(env, obj: int) -> tuple[bool, bool]:
    """Whether the fingers touch object ``obj`` now, and whether any part of the robot does (a body of the tree the
    end-effector belongs to: links, hand or fingers)."""
    m, d, ids = env.model, env.data, env.ids
    g, root = ids.object_geoms[obj], m.body_rootid[m.site_bodyid[ids.ee_site]]
    fingers = robot = False
    for c in d.contact[: d.ncon]:
        if g in (c.geom1, c.geom2):
            other = c.geom2 if c.geom1 == g else c.geom1
            fingers |= other in ids.finger_geoms
            robot |= m.body_rootid[m.geom_bodyid[other]] == root
    return fingers, bool(robot)


@dataclass
class GoalTrace:
    reached: bool = False
    held: bool = False  # ever
    held_now: bool = False
    knocked: bool = False  # left the table after the arm reached it, before it was ever held


@dataclass
class OutcomeTracker:
    """Follows one episode (``update`` after every control step with the env and its ``info``); ``result()`` at its
    end: ``(outcome, goals_placed)``."""

    goals: list[GoalTrace] = field(default_factory=list)
    current: int = 0
    placed: int = 0
    success: bool = False
    order_broken: bool = False
    lift: bool = False

    def update(self, env, info: dict) -> None:
        task, rule = env.spec_task, env.spec_task.success
        self.lift = rule.kind == "lift"
        if self.lift:
            objs, placed = [task.targets[0]], np.zeros(1, bool)
        else:
            objs, placed = [g.obj for g in rule.goals], np.asarray(info["placed"], bool)
        if not self.goals:
            self.goals = [GoalTrace() for _ in objs]
        k = int(current_goals(placed[None], len(objs))[0])
        obj, g = objs[k], self.goals[k]
        pos = env.data.xpos[env.ids.object_bodies[obj]]
        fingers, robot = robot_contacts(env, obj)
        g.reached |= robot or float(np.linalg.norm(env.data.site_xpos[env.ids.ee_site] - pos)) <= REACH_M
        g.held_now = fingers and lift_height(env.data, env.ids, task, env.episode, obj) >= HELD_M
        g.held |= g.held_now
        g.knocked |= pos[2] < -OFF_TABLE_M and g.reached and not g.held
        self.current, self.placed = k, int(placed.sum())
        self.success, self.order_broken = bool(info["success"]), bool(info.get("order_broken", False))

    def result(self) -> tuple[str, int]:
        if self.success:
            return "success", len(self.goals) if self.lift else self.placed
        if self.order_broken:
            return "order broken", self.placed
        g = self.goals[self.current] if self.goals else GoalTrace()
        if g.knocked:
            outcome = "knocked off"
        elif not g.reached:
            outcome = "never reached"
        elif not g.held:
            outcome = "never grasped"
        elif not g.held_now:
            outcome = "dropped"
        else:
            outcome = "held, too low" if self.lift else "held, not placed"
        return outcome, self.placed
