"""Base family (2 tasks): basic interception of a rolling ball, in two orthogonal directions."""

from __future__ import annotations

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import moving
from dynagrasp_data.sim.tasks.spec import Range, SuccessSpec, TaskSpec


@task
def base_1() -> TaskSpec:
    """Description: a red ball glides across the table from the robot's right to its left (+y), in front of the
    arm. Lift it.

    Randomizations: the ball's start (x, y), heading (about +y) and speed, each uniform in the spec's ranges.

    Success: the ball's lowest point at least 0.20 m above the table top.
    """
    return TaskSpec(
        name="base-1",
        family="base",
        index=1,
        max_steps=300,
        motion="glides +y across the workspace",
        objects=(moving("ball", "red", "left", Range(0.08, 0.12)),),
        success=SuccessSpec("lift"),
    )


@task
def base_2() -> TaskSpec:
    """Description: a red ball glides towards the robot (-x), from the far side of the table. Lift it.

    Randomizations: the ball's start (x, y), heading (about -x) and speed, each uniform in the spec's ranges.

    Success: the ball's lowest point at least 0.20 m above the table top.
    """
    return TaskSpec(
        name="base-2",
        family="base",
        index=2,
        max_steps=300,
        motion="glides -x towards the robot",
        objects=(moving("ball", "red", "toward", Range(0.06, 0.09)),),
        success=SuccessSpec("lift"),
    )
