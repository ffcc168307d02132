"""Speed family (6 tasks): the target's speed is drawn per episode from a wide range (at least 2x between its
ends), so a policy must read the motion, not assume it.

The six tasks differ only in numbers and words, so they are one table (:data:`SPEED_TASKS`), each row registered as
``speed-<index>`` with its docstring (Description / Randomizations / Success) written from the row.
"""

from __future__ import annotations

from typing import NamedTuple

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import moving, place_task
from dynagrasp_data.sim.tasks.spec import Range, TaskSpec

BASKETS = ("green", "blue")  # the instructed basket, by its index


class SpeedTask(NamedTuple):
    index: int
    shape: str  # the red target's shape
    heading: str  # common.moving's heading name
    speed: tuple[float, float]  # m/s, drawn per episode
    basket: int  # BASKETS index
    motion: str  # the spec's motion label
    moves: str  # how the description says it moves


SPEED_TASKS = (
    SpeedTask(1, "ball", "left", (0.05, 0.12), 0, "+y, slow to medium", "glides +y at a speed drawn per episode (slow range)"),
    SpeedTask(2, "ball", "right", (0.06, 0.15), 1, "-y, slow to medium-fast", "glides -y at a speed drawn per episode"),
    SpeedTask(3, "ball", "toward", (0.04, 0.10), 0, "-x towards the robot, slow to medium",
              "glides towards the robot at a speed drawn per episode"),
    SpeedTask(4, "ball", "diagonal", (0.06, 0.16), 1, "diagonal, slow to fast", "glides diagonally at a speed drawn per episode"),
    SpeedTask(5, "cube", "left", (0.08, 0.20), 0, "cube +y, medium to fast",
              "slides +y at a speed drawn per episode (fast range)"),
    SpeedTask(6, "ball", "right", (0.05, 0.24), 1, "-y, slow to very fast",
              "glides -y at a speed drawn per episode from the widest range"),
)


def _register(row: SpeedTask) -> None:
    lo, hi = row.speed

    def spec() -> TaskSpec:
        target = moving(row.shape, "red", row.heading, Range(lo, hi))
        return place_task("speed", row.index, (target,), row.basket, row.motion)

    basket = BASKETS[row.basket]
    spec.__name__ = f"speed_{row.index}"
    spec.__doc__ = (f"Description: a red {row.shape} {row.moves}; put it in the {basket} basket.\n\n"
                    f"Randomizations: speed ({lo:.2f} to {hi:.2f} m/s), start and heading; the baskets' slots.\n\n"
                    f"Success: the {row.shape} released inside the {basket} basket.")
    task(spec)


for _row in SPEED_TASKS:
    _register(_row)
