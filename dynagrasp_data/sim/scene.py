"""Compose a task's MuJoCo scene with ``mujoco.MjSpec``: table, floor, lights, cameras, Panda, objects,
baskets, obstacles.

The model is compiled once per task; everything an episode randomizes (object colour, size and launch,
basket slots, lighting, floor and table colour, distractor positions) is written into the compiled model and
data at reset by :mod:`dynagrasp_data.sim.episode`, so a reset costs microseconds, not a recompile.

Frame: world origin at the robot base on the table top, +x away from the robot, +z up. The table top is z = 0.
Contacts: the table top is frictionless for the objects (friction combines by maximum in MuJoCo, and objects
and table both have zero sliding friction), so a launched object glides at constant speed until something
touches it; fingers (friction 1) and basket floors (friction 1) still grip. Obstacles use a stiff, lightly
damped contact so targets rebound.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dynagrasp_data.features import CAMERAS, IMAGE_SIZE
from dynagrasp_data.sim import robot
from dynagrasp_data.sim.tasks.spec import BASKET_SLOTS, COLORS, ObstacleSpec, TaskSpec

TABLE_X = (-0.25, 0.95)
TABLE_Y = (-0.75, 0.75)
TABLE_THICKNESS = 0.04
FLOOR_Z = -0.75
#: Motion zone enclosed by an ``arena`` (x range, y range) and the arena wall height.
ARENA_X = (0.46, 0.80)
ARENA_Y = (-0.32, 0.32)
ARENA_HEIGHT = 0.035
#: Where static distractor props may be placed (kept out of every motion zone and basket slot).
DISTRACTOR_SLOTS: tuple[tuple[float, float], ...] = ((0.88, 0.30), (0.88, -0.30), (0.88, 0.0), (0.12, 0.58), (0.12, -0.58))
#: Bouncy contact for obstacles: (timeconst, dampratio) with a high solmix so the obstacle's solref wins.
BOUNCE_SOLREF = (0.02, 0.2)
BOUNCE_SOLMIX = 100.0
OBJECT_FRICTION = (0.0, 0.005, 0.0001)
GRIP_FRICTION = (1.0, 0.005, 0.0001)

FRONT_CAMERA = {"pos": (1.50, 0.0, 0.95), "lookat": (0.40, 0.0, 0.08), "fovy": 52.0}
SIDE_CAMERA = {"pos": (0.50, -1.30, 0.80), "lookat": (0.45, 0.0, 0.08), "fovy": 52.0}
#: Wrist camera in the hand's frame (``panda0_link7``): beside the hand, looking past the fingertips.
WRIST_CAMERA = {"pos": (0.045, -0.045, 0.09), "lookat": (0.0, 0.0, 0.32), "up": (0.707, -0.707, 0.0), "fovy": 75.0}


@dataclass(frozen=True)
class SceneIds:
    """Indices into the compiled model that episodes and success checks use."""

    object_bodies: tuple[int, ...]
    object_geoms: tuple[int, ...]
    object_qpos: tuple[int, ...]  # qpos address of each object's free joint
    object_dof: tuple[int, ...]  # dof address of each object's free joint
    basket_bodies: tuple[int, ...]
    basket_geoms: tuple[tuple[int, ...], ...]
    distractor_bodies: tuple[int, ...]
    distractor_geoms: tuple[int, ...]
    finger_geoms: frozenset[int]
    key_lights: tuple[int, ...]
    floor_mat: int
    table_mat: int
    arm_qpos: tuple[int, ...]
    finger_qpos: tuple[int, ...]
    arm_actuators: tuple[int, ...]
    finger_actuators: tuple[int, ...]
    ee_site: int


def _lookat_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion (w, x, y, z) of a MuJoCo camera at ``pos`` looking at ``target``, image-up towards ``up``."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    back = pos - target
    back /= np.linalg.norm(back)  # camera +z points away from the scene
    right = np.cross(np.asarray(up, float), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([right, up, back]).ravel())
    return quat


def _yaw_pitch_quat(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    qz, qy, q = np.zeros(4), np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(qz, [0, 0, 1], np.deg2rad(yaw_deg))
    mujoco.mju_axisAngle2Quat(qy, [0, 1, 0], -np.deg2rad(pitch_deg))
    mujoco.mju_mulQuat(q, qz, qy)
    return q


def _material(spec: mujoco.MjSpec, name: str, rgba, texture: str | None = None, repeat=(1, 1), **kw) -> None:
    mat = spec.add_material(name=name, rgba=list(rgba), **kw)
    if texture:
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
        mat.texrepeat = list(repeat)
        mat.texuniform = True


def _add_obstacle(spec: mujoco.MjSpec, i: int, ob: ObstacleSpec) -> None:
    sx, sy, sz = ob.size
    if ob.kind == "ramp":
        # A plank pitched up by pitch_deg, its low edge flush with the table at ``pos``.
        pitch = np.deg2rad(ob.pitch_deg)
        yaw = np.deg2rad(ob.yaw_deg)
        centre = np.array(ob.pos) + sx * np.cos(pitch) * np.array([np.cos(yaw), np.sin(yaw)])
        z = sx * np.sin(pitch) - sz * np.cos(pitch)
        body = spec.worldbody.add_body(name=f"obstacle{i}", pos=[*centre, z], quat=_yaw_pitch_quat(ob.yaw_deg, ob.pitch_deg))
    else:
        body = spec.worldbody.add_body(name=f"obstacle{i}", pos=[*ob.pos, sz], quat=_yaw_pitch_quat(ob.yaw_deg))
    gtype = mujoco.mjtGeom.mjGEOM_CYLINDER if ob.kind == "post" else mujoco.mjtGeom.mjGEOM_BOX
    size = [sx, sz, 0] if ob.kind == "post" else [sx, sy, sz]
    body.add_geom(
        name=f"obstacle{i}_geom",
        type=gtype,
        size=size,
        rgba=list(COLORS[ob.color]),
        solref=list(BOUNCE_SOLREF),
        solmix=BOUNCE_SOLMIX,
        friction=list(OBJECT_FRICTION),
    )


def build_scene(task: TaskSpec, quality: bool = False) -> tuple[mujoco.MjModel, SceneIds]:
    """Compile the scene of ``task``. ``quality`` keeps full meshes, shadows and 4x multisampling."""
    spec = robot.panda_spec(quality=quality)
    spec.modelname = task.name
    _set_options(spec, quality)
    _add_table(spec, task)
    _add_lights(spec, quality)
    _add_cameras(spec)
    _add_objects(spec, task)
    _add_baskets(spec, task)
    for i, ob in enumerate(task.obstacles):
        _add_obstacle(spec, i, ob)
    if task.scene.arena:
        _add_arena(spec)
    _add_distractors(spec, task)
    model = spec.compile()
    return model, _ids(model, task)


def _set_options(spec: mujoco.MjSpec, quality: bool) -> None:
    """Physics (17 steps per 30 Hz control step, elliptic cones) and rendering (offscreen size, headlight)."""
    spec.option.timestep = 1.0 / (30 * 17)  # 17 physics steps per 30 Hz control step
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0  # firm, non-slipping grasps
    spec.visual.global_.offwidth = IMAGE_SIZE
    spec.visual.global_.offheight = IMAGE_SIZE
    spec.visual.quality.shadowsize = 4096 if quality else 0
    spec.visual.quality.offsamples = 4 if quality else 0
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]


def _add_table(spec: mujoco.MjSpec, task: TaskSpec) -> None:
    """The checker texture, the floor and table materials (their colours are redrawn per episode), the floor plane,
    the frictionless table top and its legs."""
    spec.add_texture(
        name="checker",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[1.0, 1.0, 1.0],
        rgb2=[0.72, 0.72, 0.72],
        width=256,
        height=256,
    )
    _material(spec, "floor_mat", COLORS[task.scene.floor_colors[0]], texture="checker", repeat=(2, 2))
    _material(
        spec,
        "table_mat",
        COLORS[task.scene.table_colors[0]],
        texture="checker" if task.scene.table_checker else None,
        repeat=(8, 8),
        specular=0.2,
    )
    world = spec.worldbody
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[4, 4, 0.1],
        pos=[0, 0, FLOOR_Z],
        material="floor_mat",
        contype=1,
        conaffinity=1,
    )
    cx, cy = np.mean(TABLE_X), np.mean(TABLE_Y)
    hx, hy = (TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, TABLE_THICKNESS / 2],
        pos=[cx, cy, -TABLE_THICKNESS / 2],
        material="table_mat",
        friction=list(OBJECT_FRICTION),
    )
    leg_h = (-TABLE_THICKNESS - FLOOR_Z) / 2
    for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        world.add_geom(
            name=f"table_leg{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.03, 0.03, leg_h],
            pos=[cx + sx * (hx - 0.05), cy + sy * (hy - 0.05), FLOOR_Z + leg_h],
            rgba=[0.3, 0.3, 0.3, 1],
            contype=0,
            conaffinity=0,
        )


def _add_lights(spec: mujoco.MjSpec, quality: bool) -> None:
    """A directional key light (its intensity is redrawn per episode; shadows only in ``quality``) and a fill."""
    key = spec.worldbody.add_light(
        name="key_light",
        pos=[0.9, -0.6, 2.2],
        dir=[-0.3, 0.3, -1.0],
        diffuse=[0.6, 0.6, 0.6],
        specular=[0.2, 0.2, 0.2],
        castshadow=quality,
    )
    key.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    spec.worldbody.add_light(
        name="fill_light",
        pos=[0.4, 0.8, 2.0],
        dir=[0.0, -0.3, -1.0],
        diffuse=[0.3, 0.3, 0.3],
        specular=[0.0, 0.0, 0.0],
        castshadow=False,
    )


def _add_cameras(spec: mujoco.MjSpec) -> None:
    """The front and side cameras on the world, the wrist camera on the hand, in ``features.CAMERAS`` order."""
    for name, cam in (("front", FRONT_CAMERA), ("side", SIDE_CAMERA)):
        spec.worldbody.add_camera(name=name, pos=list(cam["pos"]), quat=_lookat_quat(cam["pos"], cam["lookat"]),
                                  fovy=cam["fovy"])
    # Wrist camera on the last link, behind the hand, looking along the gripper axis at the fingertips.
    w = WRIST_CAMERA
    spec.body(robot.HAND_BODY).add_camera(
        name="wrist", pos=list(w["pos"]), quat=_lookat_quat(w["pos"], w["lookat"], w["up"]), fovy=w["fovy"]
    )
    if tuple(c.name for c in spec.cameras) != CAMERAS:
        raise RuntimeError(f"camera order {[c.name for c in spec.cameras]} differs from features.CAMERAS {CAMERAS}")


def _add_objects(spec: mujoco.MjSpec, task: TaskSpec) -> None:
    """One free body per target object (ball, cube or cylinder) at its range's midpoint; episodes move it."""
    for i, ob in enumerate(task.objects):
        body = spec.worldbody.add_body(name=f"obj{i}", pos=[ob.start_x.mid, ob.start_y.mid, ob.size.mid])
        body.add_freejoint(name=f"obj{i}_free")
        size = ob.size.mid
        if ob.shape == "ball":
            gtype, gsize = mujoco.mjtGeom.mjGEOM_SPHERE, [size, 0, 0]
        elif ob.shape == "cube":
            gtype, gsize = mujoco.mjtGeom.mjGEOM_BOX, [size, size, size]
        else:
            gtype, gsize = mujoco.mjtGeom.mjGEOM_CYLINDER, [size, size * ob.cylinder_aspect, 0]
        body.add_geom(
            name=f"obj{i}_geom",
            type=gtype,
            size=gsize,
            mass=ob.mass,
            rgba=list(COLORS[ob.color]),
            friction=list(OBJECT_FRICTION),
            condim=4,
            priority=0,
        )


def _add_baskets(spec: mujoco.MjSpec, task: TaskSpec) -> None:
    """Each basket: a gripping floor and four walls, at its first slot (episodes move it among its slots)."""
    for i, b in enumerate(task.baskets):
        x, y = BASKET_SLOTS[b.slots[0]]
        body = spec.worldbody.add_body(name=f"basket{i}", pos=[x, y, 0.0])
        wall_t, half = 0.006, b.inner / 2
        rgba = list(COLORS[b.color])
        body.add_geom(
            name=f"basket{i}_floor",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half + wall_t, half + wall_t, 0.004],
            pos=[0, 0, 0.004],
            rgba=rgba,
            friction=list(GRIP_FRICTION),
        )
        for k, (dx, dy, sx, sy) in enumerate(
            (
                (1, 0, wall_t, half + wall_t),
                (-1, 0, wall_t, half + wall_t),
                (0, 1, half + wall_t, wall_t),
                (0, -1, half + wall_t, wall_t),
            )
        ):
            body.add_geom(
                name=f"basket{i}_wall{k}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[sx, sy, b.height / 2],
                pos=[dx * (half + wall_t), dy * (half + wall_t), b.height / 2],
                rgba=rgba,
                friction=list(GRIP_FRICTION),
            )


def _add_arena(spec: mujoco.MjSpec) -> None:
    """Four low, bouncy walls around the motion zone ``ARENA_X`` x ``ARENA_Y``."""
    (x0, x1), (y0, y1), h, t = ARENA_X, ARENA_Y, ARENA_HEIGHT / 2, 0.008
    walls = (
        ((x0 + x1) / 2, y0 - t, (x1 - x0) / 2 + 2 * t, t),
        ((x0 + x1) / 2, y1 + t, (x1 - x0) / 2 + 2 * t, t),
        (x0 - t, 0.0, t, (y1 - y0) / 2),
        (x1 + t, 0.0, t, (y1 - y0) / 2),
    )
    for k, (x, y, sx, sy) in enumerate(walls):
        spec.worldbody.add_geom(
            name=f"arena_wall{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[sx, sy, h],
            pos=[x, y, h],
            rgba=[0.75, 0.75, 0.78, 1],
            solref=list(BOUNCE_SOLREF),
            solmix=BOUNCE_SOLMIX,
            friction=list(OBJECT_FRICTION),
        )


def _add_distractors(spec: mujoco.MjSpec, task: TaskSpec) -> None:
    """Static props at ``DISTRACTOR_SLOTS`` (episodes redraw their positions among the slots)."""
    for i, (shape, color) in enumerate(task.scene.distractors):
        x, y = DISTRACTOR_SLOTS[i]
        body = spec.worldbody.add_body(name=f"distractor{i}", pos=[x, y, 0.03])
        gtype = {
            "ball": mujoco.mjtGeom.mjGEOM_SPHERE,
            "cube": mujoco.mjtGeom.mjGEOM_BOX,
            "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        }[shape]
        body.add_geom(name=f"distractor{i}_geom", type=gtype, size=[0.03, 0.03, 0.03], rgba=list(COLORS[color]))


def _ids(m: mujoco.MjModel, task: TaskSpec) -> SceneIds:
    def gid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

    def bid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

    def jid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

    def aid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)

    n = len(task.objects)
    finger_bodies = {bid(b) for b in robot.FINGER_BODIES}
    return SceneIds(
        object_bodies=tuple(bid(f"obj{i}") for i in range(n)),
        object_geoms=tuple(gid(f"obj{i}_geom") for i in range(n)),
        object_qpos=tuple(int(m.jnt_qposadr[jid(f"obj{i}_free")]) for i in range(n)),
        object_dof=tuple(int(m.jnt_dofadr[jid(f"obj{i}_free")]) for i in range(n)),
        basket_bodies=tuple(bid(f"basket{i}") for i in range(len(task.baskets))),
        basket_geoms=tuple(
            tuple(g for g in range(m.ngeom) if m.geom_bodyid[g] == bid(f"basket{i}")) for i in range(len(task.baskets))
        ),
        distractor_bodies=tuple(bid(f"distractor{i}") for i in range(len(task.scene.distractors))),
        distractor_geoms=tuple(gid(f"distractor{i}_geom") for i in range(len(task.scene.distractors))),
        finger_geoms=frozenset(g for g in range(m.ngeom) if m.geom_bodyid[g] in finger_bodies),
        key_lights=(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "key_light"),),
        floor_mat=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "floor_mat"),
        table_mat=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "table_mat"),
        arm_qpos=tuple(int(m.jnt_qposadr[jid(j)]) for j in robot.ARM_JOINTS),
        finger_qpos=tuple(int(m.jnt_qposadr[jid(j)]) for j in robot.FINGER_JOINTS),
        arm_actuators=tuple(aid(a) for a in robot.ARM_ACTUATORS),
        finger_actuators=tuple(aid(a) for a in robot.FINGER_ACTUATORS),
        ee_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, robot.EE_SITE),
    )
