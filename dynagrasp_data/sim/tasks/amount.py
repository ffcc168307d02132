"""Amount family (6 tasks): two or three moving targets, each bound to a basket by the instruction, some in a
given order. Targets move inside a low arena (``SceneSpec.arena``), so they keep rebounding within reach while
the robot deals with the others."""

from __future__ import annotations

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import baskets
from dynagrasp_data.sim.tasks.spec import Goal, ObjectSpec, Range, SceneSpec, SuccessSpec, TaskSpec, const

_SLOW = Range(0.05, 0.08)
_ARENA = SceneSpec(arena=True)
#: Three start regions inside the arena, far enough apart that targets never start overlapping.
_STARTS = (
    {"start_x": Range(0.52, 0.56), "start_y": Range(-0.24, -0.18), "heading_deg": Range(55, 80)},
    {"start_x": Range(0.72, 0.76), "start_y": Range(0.18, 0.24), "heading_deg": Range(235, 260)},
    {"start_x": Range(0.62, 0.66), "start_y": Range(-0.02, 0.02), "heading_deg": Range(170, 190)},
)


def _obj(k: int, shape, color: str, speed: Range = _SLOW) -> ObjectSpec:
    return ObjectSpec(shape, (color,), const(0.022), speed=speed, **_STARTS[k])


def _amount(index: int, objs, basket_colors, goals, ordered: bool, motion: str) -> TaskSpec:
    return TaskSpec(
        name=f"amount-{index}",
        family="amount",
        index=index,
        max_steps=300 * len(goals),
        motion=motion,
        objects=tuple(objs),
        baskets=baskets(*basket_colors),
        scene=_ARENA,
        success=SuccessSpec("place", tuple(Goal(o, b) for o, b in goals), ordered=ordered),
    )


@task
def amount_1() -> TaskSpec:
    """Description: two balls (red, yellow) glide and rebound inside an arena; put each in its basket, in any
    order.

    Randomizations: each ball's start, heading and speed; the two baskets' slots.

    Success: both balls released inside their baskets at the same time.
    """
    return _amount(
        1,
        (_obj(0, "ball", "red"), _obj(1, "ball", "yellow")),
        ("green", "blue"),
        ((0, 0), (1, 1)),
        False,
        "two balls rebounding in an arena",
    )


@task
def amount_2() -> TaskSpec:
    """Description: a red cube and a yellow ball move inside an arena; put the cube in its basket first, then the
    ball in its basket.

    Randomizations: each object's start, heading and speed; the two baskets' slots.

    Success: both released inside their baskets, the cube placed before the ball.
    """
    return _amount(
        2,
        (_obj(0, "cube", "red"), _obj(1, "ball", "yellow")),
        ("green", "blue"),
        ((0, 1), (1, 0)),
        True,
        "cube then ball, in order",
    )


@task
def amount_3() -> TaskSpec:
    """Description: three balls (red, yellow, purple) move inside an arena; put each in its own basket, in any
    order.

    Randomizations: each ball's start, heading and speed; the three baskets' slots.

    Success: all three balls released inside their baskets at the same time.
    """
    objs = (_obj(0, "ball", "red"), _obj(1, "ball", "yellow"), _obj(2, "ball", "purple"))
    return _amount(3, objs, ("green", "blue", "pink"), ((0, 0), (1, 1), (2, 2)), False, "three balls, any order")


@task
def amount_4() -> TaskSpec:
    """Description: a red ball, a yellow cube and a purple cylinder move inside an arena; place them in their
    baskets in the instructed order.

    Randomizations: each object's start, heading and speed; the three baskets' slots.

    Success: all three released inside their baskets, first placed in the instructed order.
    """
    objs = (
        _obj(0, "ball", "red"),
        _obj(1, "cube", "yellow"),
        ObjectSpec("cylinder", ("purple",), const(0.02), speed=_SLOW, **_STARTS[2]),
    )
    return _amount(4, objs, ("green", "blue", "pink"), ((1, 2), (0, 0), (2, 1)), True, "three objects, in order")


@task
def amount_5() -> TaskSpec:
    """Description: two balls (red, orange) move inside an arena; put both in the green basket (the blue basket
    is a decoy), in any order.

    Randomizations: each ball's start, heading and speed; the two baskets' slots.

    Success: both balls released inside the green basket at the same time.
    """
    return _amount(
        5,
        (_obj(0, "ball", "red"), _obj(1, "ball", "orange")),
        ("green", "blue"),
        ((0, 0), (1, 0)),
        False,
        "two balls into one basket",
    )


@task
def amount_6() -> TaskSpec:
    """Description: a yellow cube and a red cylinder move faster inside an arena; put the cylinder in its basket
    first, then the cube.

    Randomizations: each object's start, heading and speed (a faster range); the two baskets' slots.

    Success: both released inside their baskets, the cylinder placed before the cube.
    """
    fast = Range(0.08, 0.12)
    objs = (_obj(0, "cube", "yellow", fast), ObjectSpec("cylinder", ("red",), const(0.02), speed=fast, **_STARTS[1]))
    return _amount(6, objs, ("green", "blue"), ((1, 0), (0, 1)), True, "cylinder then cube, faster")
