"""Building blocks the family modules share: motion lanes and basket sets (ranges live here, once)."""

from __future__ import annotations

from dynagrasp_data.sim.tasks.spec import BasketSpec, Family, Goal, ObjectSpec, Range, Shape, SuccessSpec, TaskSpec, const

BALL = 0.025  # default object size (m): ball radius, cube half-edge, cylinder radius
ALL_SLOTS = (0, 1, 2, 3)

#: Start-region and heading ranges of the standard lanes (speeds are per task).
LANES: dict[str, dict[str, Range]] = {
    # across the workspace, robot's right to left (+y)
    "left": {"start_x": Range(0.56, 0.66), "start_y": Range(-0.36, -0.30), "heading_deg": Range(86, 94)},
    # across the workspace, robot's left to right (-y)
    "right": {"start_x": Range(0.56, 0.66), "start_y": Range(0.30, 0.36), "heading_deg": Range(266, 274)},
    # from the far side towards the robot (-x)
    "toward": {"start_x": Range(0.80, 0.86), "start_y": Range(-0.12, 0.12), "heading_deg": Range(176, 184)},
    # diagonal, from the near right corner to the far left
    "diagonal": {"start_x": Range(0.48, 0.54), "start_y": Range(-0.34, -0.28), "heading_deg": Range(58, 70)},
}


def moving(
    shape: Shape,
    colors: str | tuple[str, ...],
    lane: str,
    speed: Range,
    size: Range = const(BALL),
    is_target: bool = True,
    **overrides: Range,
) -> ObjectSpec:
    """An object launched along a standard ``lane`` (any of its ranges can be overridden)."""
    ranges = {**LANES[lane], **overrides}
    cols = (colors,) if isinstance(colors, str) else colors
    return ObjectSpec(shape, cols, size, speed=speed, is_target=is_target, **ranges)


def baskets(*colors: str) -> tuple[BasketSpec, ...]:
    """Baskets of ``colors``, each episode drawing distinct slots for them among the four basket slots."""
    return tuple(BasketSpec(c, ALL_SLOTS) for c in colors)


def place_task(family: Family, index: int, objects: tuple[ObjectSpec, ...], basket: int, motion: str,
               max_steps: int = 360, **fields) -> TaskSpec:
    """A single-goal placing task: ``objects[0]`` into basket ``basket`` of a green/blue pair (``fields`` adds
    obstacles, a scene, ...)."""
    return TaskSpec(
        name=f"{family}-{index}", family=family, index=index, max_steps=max_steps, motion=motion, objects=objects,
        baskets=baskets("green", "blue"), success=SuccessSpec("place", (Goal(0, basket),)), **fields,
    )
