"""Speed family (6 tasks): the target's speed is drawn per episode from a wide range (at least 2x between its
ends), so a policy must read the motion, not assume it."""

from __future__ import annotations

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import moving, place_task
from dynagrasp_data.sim.tasks.spec import Range, TaskSpec


def _speed(index: int, obj, basket: int, motion: str) -> TaskSpec:
    return place_task("speed", index, (obj,), basket, motion)


@task
def speed_1() -> TaskSpec:
    """Description: a red ball glides +y at a speed drawn per episode (slow range); put it in the green basket.

    Randomizations: speed (0.05 to 0.12 m/s), start and heading; the baskets' slots.

    Success: the ball released inside the green basket.
    """
    return _speed(1, moving("ball", "red", "left", Range(0.05, 0.12)), 0, "+y, slow to medium")


@task
def speed_2() -> TaskSpec:
    """Description: a red ball glides -y at a speed drawn per episode; put it in the blue basket.

    Randomizations: speed (0.06 to 0.15 m/s), start and heading; the baskets' slots.

    Success: the ball released inside the blue basket.
    """
    return _speed(2, moving("ball", "red", "right", Range(0.06, 0.15)), 1, "-y, slow to medium-fast")


@task
def speed_3() -> TaskSpec:
    """Description: a red ball glides towards the robot at a speed drawn per episode; put it in the green basket.

    Randomizations: speed (0.04 to 0.10 m/s), start and heading; the baskets' slots.

    Success: the ball released inside the green basket.
    """
    return _speed(3, moving("ball", "red", "toward", Range(0.04, 0.10)), 0, "-x towards the robot, slow to medium")


@task
def speed_4() -> TaskSpec:
    """Description: a red ball glides diagonally at a speed drawn per episode; put it in the blue basket.

    Randomizations: speed (0.06 to 0.16 m/s), start and heading; the baskets' slots.

    Success: the ball released inside the blue basket.
    """
    return _speed(4, moving("ball", "red", "diagonal", Range(0.06, 0.16)), 1, "diagonal, slow to fast")


@task
def speed_5() -> TaskSpec:
    """Description: a red cube slides +y at a speed drawn per episode (fast range); put it in the green basket.

    Randomizations: speed (0.08 to 0.20 m/s), start and heading; the baskets' slots.

    Success: the cube released inside the green basket.
    """
    return _speed(5, moving("cube", "red", "left", Range(0.08, 0.20)), 0, "cube +y, medium to fast")


@task
def speed_6() -> TaskSpec:
    """Description: a red ball glides -y at a speed drawn per episode from the widest range; put it in the blue
    basket.

    Randomizations: speed (0.05 to 0.24 m/s), start and heading; the baskets' slots.

    Success: the ball released inside the blue basket.
    """
    return _speed(6, moving("ball", "red", "right", Range(0.05, 0.24)), 1, "-y, slow to very fast")
