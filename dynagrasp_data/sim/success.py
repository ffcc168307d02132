"""Success rules, evaluated from the simulator state after every control step.

* ``lift``: the target's lowest point is at least ``lift_height`` (0.20 m) above the table top (z = 0).
* ``place``: an object is *in* a basket when its centre lies inside the basket's inner walls (x and y), below the
  rim, and no finger touches it (it was released). A task succeeds when every goal's object is in its basket at
  the same step; for ``ordered`` tasks the objects must also have been *first* placed in the instructed order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from dynagrasp_data.sim.episode import EpisodeDraw, rest_height
from dynagrasp_data.sim.scene import SceneIds
from dynagrasp_data.sim.tasks.spec import TaskSpec


def lift_height(data: mujoco.MjData, ids: SceneIds, task: TaskSpec, ep: EpisodeDraw, obj: int) -> float:
    """Height of the object's lowest point above the table top (m), for an upright object."""
    z = float(data.xpos[ids.object_bodies[obj]][2])
    return z - rest_height(task.objects[obj], ep.objects[obj].size)


def touching_fingers(model: mujoco.MjModel, data: mujoco.MjData, ids: SceneIds, obj: int) -> bool:
    g = ids.object_geoms[obj]
    for c in data.contact[: data.ncon]:
        if (c.geom1 == g and c.geom2 in ids.finger_geoms) or (c.geom2 == g and c.geom1 in ids.finger_geoms):
            return True
    return False


def in_basket(model: mujoco.MjModel, data: mujoco.MjData, ids: SceneIds, task: TaskSpec, obj: int, basket: int) -> bool:
    b = task.baskets[basket]
    centre = data.xpos[ids.basket_bodies[basket]]
    p = data.xpos[ids.object_bodies[obj]]
    half = b.inner / 2
    inside_xy = bool(np.all(np.abs(p[:2] - centre[:2]) < half))
    below_rim = bool(centre[2] < p[2] < centre[2] + b.height + 0.01)
    return inside_xy and below_rim and not touching_fingers(model, data, ids, obj)


@dataclass
class SuccessTracker:
    """Follows one episode: which goals are met now, when each was first met, and whether order was broken."""

    task: TaskSpec
    first_placed: list[int | None] = field(default_factory=list)
    order_broken: bool = False

    def reset(self) -> None:
        self.first_placed = [None] * len(self.task.success.goals)
        self.order_broken = False

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, ids: SceneIds, ep: EpisodeDraw, step: int) -> dict:
        rule = self.task.success
        if rule.kind == "lift":
            t = self.task.targets[0]
            h = lift_height(data, ids, self.task, ep, t)
            return {"success": h >= rule.lift_height, "lift_height": h}
        placed = [in_basket(model, data, ids, self.task, g.obj, g.basket) for g in rule.goals]
        for k, now in enumerate(placed):
            if now and self.first_placed[k] is None:
                self.first_placed[k] = step
                if rule.ordered and any(self.first_placed[j] is None for j in range(k)):
                    self.order_broken = True
        success = all(placed) and not (rule.ordered and self.order_broken)
        return {"success": success, "placed": placed, "first_placed": list(self.first_placed), "order_broken": self.order_broken}


def current_goals(placed: np.ndarray, goals: np.ndarray | int) -> np.ndarray:
    """(N,) the goal a policy works on at each of N moments: the first of its ``goals`` (N,) (or one count for all)
    whose object is not placed (``placed`` (N, G) bool, goal order), the last when all are. The same rule for the
    privileged policy (the simulator's placed flags) and the learned one (the flags it perceives)."""
    placed = np.asarray(placed, bool)
    goals = np.broadcast_to(np.asarray(goals, np.int64), placed.shape[:1])
    open_ = ~placed & (np.arange(placed.shape[1])[None] < goals[:, None])  # (N, G)
    return np.where(open_.any(1), open_.argmax(1), goals - 1).astype(np.int64)
