"""Obstacle family (6 tasks): collision surfaces change the target's path before it can be caught. Every
obstacle is a stiff, lightly damped contact (``scene.BOUNCE_SOLREF``), so the target rebounds."""

from __future__ import annotations

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import BALL, moving, place_task
from dynagrasp_data.sim.tasks.spec import ObstacleSpec, Range, TaskSpec, const


def _place(index: int, obj, obstacles: tuple[ObstacleSpec, ...], basket: int, motion: str) -> TaskSpec:
    return place_task("obstacle", index, (obj,), basket, motion, obstacles=obstacles)


@task
def obstacle_1() -> TaskSpec:
    """Description: a red ball glides +y into a wall across its path and rebounds back (-y); put it in the
    green basket.

    Randomizations: the ball's start, heading and speed; the two baskets' slots.

    Success: the ball released inside the green basket.
    """
    ball = moving("ball", "red", "left", Range(0.12, 0.18), start_y=Range(-0.14, -0.06))
    wall = ObstacleSpec("wall", pos=(0.61, 0.14), size=(0.16, 0.01, 0.03))
    return _place(1, ball, (wall,), 0, "+y into a wall, rebounds -y")


@task
def obstacle_2() -> TaskSpec:
    """Description: a red ball glides +y into a 45-degree deflector that turns it towards the robot (-x); put
    it in the blue basket.

    Randomizations: the ball's start, heading and speed; the two baskets' slots.

    Success: the ball released inside the blue basket.
    """
    ball = moving("ball", "red", "left", Range(0.10, 0.15), start_y=Range(-0.16, -0.08), start_x=Range(0.60, 0.66))
    deflector = ObstacleSpec("wall", pos=(0.63, 0.10), size=(0.12, 0.01, 0.03), yaw_deg=-45)
    return _place(2, ball, (deflector,), 1, "+y, deflected to -x by a 45-degree wall")


@task
def obstacle_3() -> TaskSpec:
    """Description: a red ball glides away from the robot (+x) up a gentle ramp, stops and rolls back down
    towards the robot; put it in the green basket.

    Randomizations: the ball's start, heading and speed; the two baskets' slots.

    Success: the ball released inside the green basket.
    """
    ball = moving("ball", "red", "toward", Range(0.14, 0.20), start_x=Range(0.50, 0.56), heading_deg=Range(-4, 4))
    ramp = ObstacleSpec("ramp", pos=(0.64, 0.0), size=(0.12, 0.22, 0.01), pitch_deg=4.0, color="grey")
    return _place(3, ball, (ramp,), 0, "+x up a ramp, turns back -x")


@task
def obstacle_4() -> TaskSpec:
    """Description: a red ball glides +y into a round post and glances off it at an angle that depends on where
    it hits; put it in the blue basket.

    Randomizations: the ball's lateral offset from the post (start x), start y, heading and speed; the two
    baskets' slots.

    Success: the ball released inside the blue basket.
    """
    ball = moving("ball", "red", "left", Range(0.10, 0.15), start_x=Range(0.565, 0.635), start_y=Range(-0.18, -0.10))
    post = ObstacleSpec("post", pos=(0.60, 0.04), size=(0.03, 0.03, 0.04))
    return _place(4, ball, (post,), 1, "+y, glances off a round post")


@task
def obstacle_5() -> TaskSpec:
    """Description: a red cube slides diagonally inside a corridor of two parallel walls and zigzags between
    them; put it in the green basket.

    Randomizations: the cube's start, heading and speed; the two baskets' slots.

    Success: the cube released inside the green basket.
    """
    cube = moving(
        "cube", "red", "diagonal", Range(0.10, 0.14), size=const(0.022), start_x=Range(0.54, 0.60), heading_deg=Range(40, 55)
    )
    walls = (
        ObstacleSpec("wall", pos=(0.47, 0.0), size=(0.01, 0.34, 0.03), yaw_deg=0),
        ObstacleSpec("wall", pos=(0.75, 0.0), size=(0.01, 0.34, 0.03), yaw_deg=0),
    )
    return _place(5, cube, walls, 0, "zigzags between two parallel walls")


@task
def obstacle_6() -> TaskSpec:
    """Description: a red ball glides diagonally into a corner of two walls and comes back out after a double
    rebound; put it in the blue basket.

    Randomizations: the ball's start, heading and speed; the two baskets' slots.

    Success: the ball released inside the blue basket.
    """
    ball = moving(
        "ball",
        "red",
        "diagonal",
        Range(0.10, 0.14),
        size=const(BALL),
        start_x=Range(0.52, 0.58),
        start_y=Range(-0.22, -0.16),
        heading_deg=Range(35, 50),
    )
    walls = (
        ObstacleSpec("wall", pos=(0.79, -0.02), size=(0.01, 0.17, 0.03)),
        ObstacleSpec("wall", pos=(0.65, 0.14), size=(0.15, 0.01, 0.03)),
    )
    return _place(6, ball, walls, 1, "double rebound out of a corner")
