"""Objects family (6 tasks): colour, shape, size and direction of the moving target vary; place it in the
instructed basket (two baskets, whose slots are drawn per episode)."""

from __future__ import annotations

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import moving, place_task
from dynagrasp_data.sim.tasks.spec import Range, TaskSpec

_SPEED = Range(0.07, 0.11)


def _place(index: int, obj, basket: int, motion: str) -> TaskSpec:
    return place_task("objects", index, (obj,), basket, motion)


@task
def objects_1() -> TaskSpec:
    """Description: a ball of one of five colours glides +y across the workspace; put it in the blue basket.

    Randomizations: the ball's colour (from the spec's choices; the instruction names it), start, heading and
    speed; the two baskets' slots.

    Success: the ball released inside the blue basket.
    """
    return _place(
        1, moving("ball", ("red", "orange", "yellow", "purple", "pink"), "left", _SPEED), 1, "glides +y; colour drawn per episode"
    )


@task
def objects_2() -> TaskSpec:
    """Description: a red cube slides +y across the workspace; put it in the green basket.

    Randomizations: the cube's start, heading and speed; the two baskets' slots.

    Success: the cube released inside the green basket.
    """
    return _place(2, moving("cube", "red", "left", _SPEED), 0, "cube slides +y")


@task
def objects_3() -> TaskSpec:
    """Description: an upright yellow cylinder slides -y across the workspace; put it in the blue basket.

    Randomizations: the cylinder's start, heading and speed; the two baskets' slots.

    Success: the cylinder released inside the blue basket.
    """
    return _place(3, moving("cylinder", "yellow", "right", _SPEED, size=Range(0.02, 0.02)), 1, "upright cylinder slides -y")


@task
def objects_4() -> TaskSpec:
    """Description: a purple ball of varying size glides +y across the workspace; put it in the green basket.

    Randomizations: the ball's radius (from 1.6 to 3.2 cm), start, heading and speed; the two baskets' slots.

    Success: the ball released inside the green basket.
    """
    return _place(4, moving("ball", "purple", "left", _SPEED, size=Range(0.016, 0.032)), 0, "glides +y; radius drawn per episode")


@task
def objects_5() -> TaskSpec:
    """Description: a red ball glides in a direction drawn per episode, anywhere from forward-left to
    backward-left; put it in the blue basket.

    Randomizations: the ball's heading (a wide range), start and speed; the two baskets' slots.

    Success: the ball released inside the blue basket.
    """
    obj = moving("ball", "red", "left", _SPEED, heading_deg=Range(40, 140), start_x=Range(0.58, 0.64))
    return _place(5, obj, 1, "glides in a direction drawn per episode")


@task
def objects_6() -> TaskSpec:
    """Description: a cube of varying colour and size slides -y; put it in the green basket.

    Randomizations: the cube's colour (the instruction names it), half-edge (1.8 to 2.8 cm), start, heading and
    speed; the two baskets' slots.

    Success: the cube released inside the green basket.
    """
    obj = moving("cube", ("orange", "yellow", "purple", "red"), "right", _SPEED, size=Range(0.018, 0.028))
    return _place(6, obj, 0, "cube slides -y; colour and size drawn per episode")
