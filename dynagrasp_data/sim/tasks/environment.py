"""Environment family (6 tasks): the Objects-style placing task under varied illumination, floor and table
appearance, and distractor objects (static props and a moving non-target)."""

from __future__ import annotations

from dynagrasp_data.sim.tasks import task
from dynagrasp_data.sim.tasks.common import moving, place_task
from dynagrasp_data.sim.tasks.spec import Range, SceneSpec, TaskSpec

_SPEED = Range(0.07, 0.11)


def _place(index: int, scene: SceneSpec, basket: int, motion: str, extra=()) -> TaskSpec:
    target = moving("ball", "red", "left" if index % 2 else "right", _SPEED)
    return place_task("environment", index, (target, *extra), basket, motion, scene=scene)


@task
def environment_1() -> TaskSpec:
    """Description: put the red ball gliding +y in the green basket, under dim light.

    Randomizations: key-light intensity (dim range), the ball's start, heading and speed; the baskets' slots.

    Success: the ball released inside the green basket.
    """
    return _place(1, SceneSpec(light_intensity=Range(0.15, 0.4)), 0, "glides +y; dim light")


@task
def environment_2() -> TaskSpec:
    """Description: put the red ball gliding -y in the blue basket, under coloured light from a varying
    direction.

    Randomizations: key-light tint (from the spec's choices), azimuth and intensity; the ball's start, heading
    and speed; the baskets' slots.

    Success: the ball released inside the blue basket.
    """
    scene = SceneSpec(
        light_intensity=Range(0.9, 1.6), light_tint=("orange", "blue", "purple", "teal"), light_azimuth_deg=Range(-120, 120)
    )
    return _place(2, scene, 1, "glides -y; tinted light")


@task
def environment_3() -> TaskSpec:
    """Description: put the red ball gliding +y in the blue basket; the floor's colour changes per episode.

    Randomizations: floor colour (from the spec's choices); the ball's start, heading and speed; the baskets'
    slots.

    Success: the ball released inside the blue basket.
    """
    return _place(3, SceneSpec(floor_colors=("black", "white", "teal", "brown", "purple")), 1, "glides +y; floor varies")


@task
def environment_4() -> TaskSpec:
    """Description: put the red ball gliding -y in the green basket, on a checkered table whose colour changes
    per episode.

    Randomizations: table colour (from the spec's choices); the ball's start, heading and speed; the baskets'
    slots.

    Success: the ball released inside the green basket.
    """
    scene = SceneSpec(table_colors=("white", "grey", "brown", "teal"), table_checker=True)
    return _place(4, scene, 0, "glides -y; table appearance varies")


@task
def environment_5() -> TaskSpec:
    """Description: put the red ball gliding +y in the green basket; static distractor props (one of them a red
    cube) stand on the table.

    Randomizations: which distractor slot each prop takes; the ball's start, heading and speed; the baskets'
    slots.

    Success: the ball released inside the green basket.
    """
    scene = SceneSpec(distractors=(("cube", "red"), ("cylinder", "yellow"), ("ball", "orange"), ("cube", "purple")))
    return _place(5, scene, 0, "glides +y; static distractors")


@task
def environment_6() -> TaskSpec:
    """Description: put the red ball gliding -y in the blue basket while a yellow ball, not the target, glides
    the other way on a farther lane, under light from a varying direction.

    Randomizations: the distractor ball's start and speed; key-light azimuth and intensity; the target's start,
    heading and speed; the baskets' slots.

    Success: the red ball released inside the blue basket (the yellow ball may be anywhere).
    """
    distractor = moving("ball", "yellow", "left", Range(0.06, 0.10), is_target=False, start_x=Range(0.74, 0.78))
    scene = SceneSpec(light_intensity=Range(0.6, 1.4), light_azimuth_deg=Range(-150, 150))
    return _place(6, scene, 1, "glides -y; a moving distractor ball", extra=(distractor,))
