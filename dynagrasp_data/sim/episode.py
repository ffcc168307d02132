"""One episode's randomization: drawn from a task's ranges by a seeded generator, applied to model and data.

``draw_episode(task, seed)`` is a pure function of the seed, so the same seed gives the same episode anywhere
(another process, another machine); ``apply_episode`` writes it into the compiled model (appearance, sizes,
static body positions) and the data (robot home, object launch).
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from dynagrasp_data.sim import robot
from dynagrasp_data.sim.scene import DISTRACTOR_SLOTS, SceneIds
from dynagrasp_data.sim.tasks.spec import BASKET_SLOTS, COLORS, ObjectSpec, Range, TaskSpec


@dataclass(frozen=True)
class ObjectDraw:
    color: str
    size: float
    start: tuple[float, float]
    heading_deg: float
    speed: float

    @property
    def velocity(self) -> tuple[float, float]:
        h = np.deg2rad(self.heading_deg)
        return (self.speed * float(np.cos(h)), self.speed * float(np.sin(h)))


@dataclass(frozen=True)
class EpisodeDraw:
    seed: int
    objects: tuple[ObjectDraw, ...]
    basket_slots: tuple[int, ...]
    light_intensity: float
    light_tint: str
    light_azimuth_deg: float
    floor_color: str
    table_color: str
    distractor_slots: tuple[int, ...]

    def to_dict(self) -> dict:
        return asdict(self)


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(r.lo) if r.lo == r.hi else float(rng.uniform(r.lo, r.hi))


def _choice(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[0] if len(options) == 1 else options[int(rng.integers(len(options)))]


def rest_height(ob: ObjectSpec, size: float) -> float:
    """Height of the object's centre when it rests on the table."""
    return size * ob.cylinder_aspect if ob.shape == "cylinder" else size


def draw_episode(task: TaskSpec, seed: int) -> EpisodeDraw:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _task_salt(task.name)]))
    objects = []
    for ob in task.objects:
        objects.append(
            ObjectDraw(
                color=_choice(rng, ob.colors),
                size=_u(rng, ob.size),
                start=(_u(rng, ob.start_x), _u(rng, ob.start_y)),
                heading_deg=_u(rng, ob.heading_deg),
                speed=_u(rng, ob.speed),
            )
        )
    slots: list[int] = []
    for b in task.baskets:
        free = [s for s in b.slots if s not in slots]
        slots.append(free[int(rng.integers(len(free)))])
    sc = task.scene
    return EpisodeDraw(
        seed=int(seed),
        objects=tuple(objects),
        basket_slots=tuple(slots),
        light_intensity=_u(rng, sc.light_intensity),
        light_tint=_choice(rng, sc.light_tint),
        light_azimuth_deg=_u(rng, sc.light_azimuth_deg),
        floor_color=_choice(rng, sc.floor_colors),
        table_color=_choice(rng, sc.table_colors),
        distractor_slots=tuple(int(s) for s in rng.permutation(len(DISTRACTOR_SLOTS))[: len(sc.distractors)]),
    )


def _task_salt(name: str) -> int:
    # A stable per-task integer (Python's hash() is salted per process), so tasks sharing ranges differ.
    return zlib.crc32(name.encode())


def apply_episode(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    ids: SceneIds,
    task: TaskSpec,
    ep: EpisodeDraw,
    base_key_dir: np.ndarray,
    base_key_diffuse: np.ndarray,
) -> None:
    """Write ``ep`` into ``model`` and reset ``data`` to the episode's first state (objects already moving)."""
    for i, (ob, draw) in enumerate(zip(task.objects, ep.objects, strict=True)):
        g = ids.object_geoms[i]
        model.geom_rgba[g] = COLORS[draw.color]
        s = draw.size
        h = rest_height(ob, s)
        if ob.shape == "ball":
            model.geom_size[g] = (s, 0, 0)
            model.geom_rbound[g] = s
        elif ob.shape == "cube":
            model.geom_size[g] = (s, s, s)
            model.geom_rbound[g] = s * np.sqrt(3)
        else:
            model.geom_size[g] = (s, h, 0)
            model.geom_rbound[g] = np.hypot(s, h)
        model.geom_aabb[g] = (0, 0, 0, s, s, h)  # local box: centre, half-sizes
    for i, slot in enumerate(ep.basket_slots):
        model.body_pos[ids.basket_bodies[i]][:2] = BASKET_SLOTS[slot]
    for i, slot in enumerate(ep.distractor_slots):
        model.body_pos[ids.distractor_bodies[i]][:2] = DISTRACTOR_SLOTS[slot]
    tint = np.array(COLORS[ep.light_tint][:3]) if ep.light_tint != "white" else np.ones(3)
    for li in ids.key_lights:
        model.light_diffuse[li] = np.clip(base_key_diffuse * ep.light_intensity * tint, 0, 1)
        a = np.deg2rad(ep.light_azimuth_deg)
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        model.light_dir[li] = rot @ base_key_dir
    model.mat_rgba[ids.floor_mat] = COLORS[ep.floor_color]
    model.mat_rgba[ids.table_mat] = COLORS[ep.table_color]

    mujoco.mj_resetData(model, data)
    data.qpos[list(ids.arm_qpos)] = robot.HOME_QPOS
    data.qpos[list(ids.finger_qpos)] = robot.FINGER_OPEN
    data.ctrl[list(ids.arm_actuators)] = robot.HOME_QPOS
    data.ctrl[list(ids.finger_actuators)] = robot.FINGER_OPEN
    for i, (ob, draw) in enumerate(zip(task.objects, ep.objects, strict=True)):
        q, dof = ids.object_qpos[i], ids.object_dof[i]
        data.qpos[q : q + 7] = (*draw.start, rest_height(ob, draw.size), 1.0, 0.0, 0.0, 0.0)
        data.qvel[dof : dof + 6] = (*draw.velocity, 0.0, 0.0, 0.0, 0.0)
    mujoco.mj_forward(model, data)
