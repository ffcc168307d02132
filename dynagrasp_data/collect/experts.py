"""Scripted interception experts: privileged, predictive, smooth.

Each expert reads the simulator (``env.model`` / ``env.data``) and ``info`` and emits the same 7-D actions a
policy would. Its core is *prediction by simulation*: :class:`Predictor` copies the current ``MjData`` and rolls
it forward with the robot's collisions switched off, so friction, rebounds off walls, posts and ramps, and
collisions between targets come for free. From the predicted track the expert picks the earliest interception
time it can make, given a cruise speed and a descent margin, at a point that is reachable and where the target's
motion is steady (no rebound just before or after), flies there, descends while matching the target's velocity,
closes, lifts, and (for placing tasks) carries to the instructed basket, lowers and releases. Amount tasks repeat
this per goal, in the instructed order.

Motion is smooth by construction: the expert commands a velocity for the controller's target point that is
limited in magnitude and in change per step (acceleration), with the target's velocity as feed-forward, so
demonstrations have no jitter and no idle waits.

Families map onto configurations of one expert class (``EXPERTS``): base lifts; objects, environment and speed
place; obstacle places with a stricter "steady motion" window around the interception point; amount sequences
goals.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np

from dynagrasp_data.registry import Registry
from dynagrasp_data.sim.controller import MAX_DPOS
from dynagrasp_data.sim.env import SUBSTEPS, DynaGraspEnv
from dynagrasp_data.sim.episode import rest_height
from dynagrasp_data.sim.scene import ARENA_X, ARENA_Y

DT = 1.0 / 30.0
#: Fingertips are ~4.3 cm below the ``end_effector`` site; the pads span from 1 cm above it to the tips. Holding
#: the site this far above an object's centre puts the centre mid-pad and the tips just above the table.
GRASP_OFFSET = 0.022
MIN_GRASP_Z = 0.046
WALL_CLEARANCE = 0.06  # m: closer than this to an arena wall, the fingers turn parallel to it


def _wrap_half(a: float) -> float:
    """Angle wrapped to [-pi/2, pi/2): a parallel gripper looks the same after half a turn."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


@dataclass(frozen=True)
class ExpertConfig:
    cruise_speed: float = 0.45  # m/s, planning speed of the approach
    max_speed: float = 0.70  # m/s, hard cap on the commanded target velocity (controller limit 0.75)
    max_accel: float = 1.8  # m/s^2
    gain: float = 5.0  # 1/s, position error -> velocity
    hover_z: float = 0.13  # site height while flying to the interception point
    descend_margin: float = 0.45  # s, time reserved for the descent when choosing the interception time
    steady_before: float = 0.25  # s of steady target motion required before the interception time
    steady_after: float = 0.9  # s ... and after it
    steady_tol: float = 0.15  # relative velocity change that still counts as steady
    horizon: float = 6.0  # s of prediction
    repredict_every: int = 45  # control steps
    repredict_error: float = 0.004  # m of drift from the prediction that forces a new one
    close_steps: int = 7
    release_steps: int = 6
    lift_z: float = 0.30  # site height for lift tasks (success needs the object's bottom >= 0.20 m)
    carry_z: float = 0.20
    reach: tuple[float, float, float, float] = (0.30, 0.80, -0.40, 0.40)  # interception region x0, x1, y0, y1


class Predictor:
    """Future object tracks from a scratch copy of the simulation with the robot made intangible."""

    def __init__(self, env: DynaGraspEnv):
        self.env = env
        self.scratch = mujoco.MjData(env.model)
        m = env.model
        robot_bodies = {i for i in range(m.nbody) if m.body(i).name.startswith("panda0_")}
        self.robot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_bodies])

    def predict(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities of every object for the next ``steps`` control steps: (steps+1, n, 3) each."""
        m, d, s = self.env.model, self.env.data, self.scratch
        ids = self.env.ids
        mujoco.mj_copyData(s, m, d)
        saved = (m.geom_contype[self.robot_geoms].copy(), m.geom_conaffinity[self.robot_geoms].copy())
        m.geom_contype[self.robot_geoms] = 0
        m.geom_conaffinity[self.robot_geoms] = 0
        n = len(ids.object_bodies)
        pos = np.empty((steps + 1, n, 3))
        vel = np.empty((steps + 1, n, 3))
        dofs = [list(range(a, a + 3)) for a in ids.object_dof]
        try:
            for k in range(steps + 1):
                if k:
                    mujoco.mj_step(m, s, nstep=SUBSTEPS)
                pos[k] = s.xpos[list(ids.object_bodies)]
                vel[k] = [s.qvel[dd] for dd in dofs]
        finally:
            m.geom_contype[self.robot_geoms], m.geom_conaffinity[self.robot_geoms] = saved
        return pos, vel


class InterceptExpert:
    """Intercept, grasp, lift; then (placing tasks) carry, lower, release; goal after goal."""

    def __init__(self, env: DynaGraspEnv, config: ExpertConfig | None = None):
        self.env = env
        self.cfg = config or ExpertConfig()
        self.task = env.spec_task
        self.predictor = Predictor(env)

    # ------------------------------------------------------------------ episode
    def reset(self, obs=None, info=None) -> None:
        rule = self.task.success
        self.queue = [g.obj for g in rule.goals] if rule.kind == "place" else [self.task.targets[0]]
        self.baskets = [g.basket for g in rule.goals] if rule.kind == "place" else [None]
        self.goal = 0
        self.placed_in: dict[int, int] = {}
        self.vel = np.zeros(3)
        self._start_goal()

    def _start_goal(self) -> None:
        self.phase = "approach"
        self.phase_t = 0
        self.track = None
        self.track_t = 0

    # ------------------------------------------------------------------ helpers
    def _obj(self) -> int:
        return self.queue[self.goal]

    def _size(self, obj: int) -> float:
        return self.env.episode.objects[obj].size

    def _half_height(self, obj: int) -> float:
        return rest_height(self.task.objects[obj], self._size(obj))

    def _grasp_z(self, obj: int, centre_z: float) -> float:
        return max(centre_z + GRASP_OFFSET, MIN_GRASP_Z)

    def _predict(self) -> None:
        steps = int(self.cfg.horizon / DT)
        self.track = self.predictor.predict(steps)
        self.track_t = 0

    def _steady(self, vel: np.ndarray, k: int) -> bool:
        c = self.cfg
        k0, k1 = max(0, k - int(c.steady_before / DT)), min(len(vel) - 1, k + int(c.steady_after / DT))
        v = vel[k0 : k1 + 1, :2]
        ref = vel[k, :2]
        scale = max(np.linalg.norm(ref), 0.02)
        return bool(np.max(np.linalg.norm(v - ref, axis=1)) <= c.steady_tol * scale)

    def _reachable(self, p: np.ndarray, obj: int) -> bool:
        x0, x1, y0, y1 = self.cfg.reach
        on_table = abs(p[2] - self._half_height(obj)) < 0.01
        return bool(x0 <= p[0] <= x1 and y0 <= p[1] <= y1 and np.hypot(p[0], p[1]) <= 0.80 and on_table)

    def _intercept(self, cmd: np.ndarray, obj: int) -> np.ndarray:
        """The earliest reachable, steady point of the predicted track the arm can get above in time."""
        pos, vel = self.track[0][self.track_t :, obj], self.track[1][self.track_t :, obj]
        c = self.cfg
        fallback = None
        for k in range(len(pos)):
            p = pos[k]
            if not self._reachable(p, obj):
                continue
            if fallback is None:
                fallback = p
            travel = np.linalg.norm(p[:2] - cmd[:2]) / c.cruise_speed + c.descend_margin
            if travel <= k * DT and self._steady(vel, k):
                return p
        return fallback if fallback is not None else pos[0]

    def _drive(self, cmd: np.ndarray, goal: np.ndarray, feedforward: np.ndarray | None = None,
               max_speed: float | None = None) -> np.ndarray:
        """Velocity command towards ``goal`` with feed-forward, limited in speed and acceleration -> delta (3,)."""
        c = self.cfg
        v_des = c.gain * (goal - cmd)
        if feedforward is not None:
            v_des = v_des + feedforward
        vmax = min(max_speed or c.max_speed, MAX_DPOS / DT)
        speed = np.linalg.norm(v_des)
        if speed > vmax:
            v_des *= vmax / speed
        dv = v_des - self.vel
        a = np.linalg.norm(dv)
        if a > c.max_accel * DT:
            dv *= c.max_accel * DT / a
        self.vel = self.vel + dv
        return self.vel * DT

    def _yaw(self) -> float:
        r = self.env.controller.target_rot
        return float(np.arctan2(r[1, 0], r[0, 0]))

    def _yaw_goal(self, obj: int, p: np.ndarray) -> float:
        """Gripper yaw for a grasp (0: fingers close along world y). Near an arena wall the fingers close parallel
        to it (a finger would hit it otherwise); a cube is gripped across two faces."""
        want = 0.0
        if self.task.scene.arena:
            (x0, x1), (y0, y1) = ARENA_X, ARENA_Y
            near_y = min(p[1] - y0, y1 - p[1]) < WALL_CLEARANCE
            near_x = min(p[0] - x0, x1 - p[0]) < WALL_CLEARANCE
            if near_y and not near_x:
                want = np.pi / 2
        if self.task.objects[obj].shape == "cube":
            q = self.env.data.xquat[self.env.ids.object_bodies[obj]]
            psi = float(np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)))
            options = [psi + k * np.pi / 2 for k in range(4)]
            want = min(options, key=lambda a: abs(_wrap_half(a - want)))
        return want

    def _turn(self, yaw_goal: float) -> float:
        """drz (rad) towards ``yaw_goal``, limited per step. Of the goal's two equivalent yaws (a parallel gripper
        is symmetric under a half-turn) the one nearest the home yaw is taken, so joint 7 never winds up."""
        return float(np.clip(_wrap_half(yaw_goal) - self._yaw(), -0.08, 0.08))

    def _basket_target(self, obj: int) -> np.ndarray:
        b = self.baskets[self.goal]
        centre = self.env.data.xpos[self.env.ids.basket_bodies[b]].copy()
        # Several objects for one basket: spread them along x.
        sharing = [k for k, bb in enumerate(self.baskets) if bb == b]
        if len(sharing) > 1:
            centre[0] += 0.032 * (sharing.index(self.goal) - (len(sharing) - 1) / 2)
        return centre

    # ------------------------------------------------------------------ policy
    def act(self, obs=None, info=None) -> np.ndarray:
        env, c = self.env, self.cfg
        cmd = env.controller.target_pos.copy()
        ee = env.data.site_xpos[env.ids.ee_site].copy()
        obj = self._obj()
        b = env.ids.object_bodies[obj]
        p = env.data.xpos[b].copy()
        v = env.data.qvel[env.ids.object_dof[obj] : env.ids.object_dof[obj] + 3].copy()
        self.phase_t += 1
        gripper = 0.0
        drz = 0.0

        if self.phase == "approach":
            if self.track is None or self.track_t >= c.repredict_every or (
                np.linalg.norm(self.track[0][self.track_t, obj] - p) > c.repredict_error):
                self._predict()
            q = self._intercept(cmd, obj)
            self.track_t += 1
            grasp_z = self._grasp_z(obj, p[2])
            d_obj = np.linalg.norm(p[:2] - ee[:2])
            # Far: fly to the interception point at hover height. Near: follow the object itself, matching its
            # velocity, and descend as the horizontal error closes.
            w = float(np.clip((d_obj - 0.03) / 0.06, 0.0, 1.0))
            lead = p + v * 0.05
            goal_xy = w * q[:2] + (1 - w) * lead[:2]
            z = grasp_z + float(np.clip((d_obj - 0.006) / 0.05, 0.0, 1.0)) * (c.hover_z - grasp_z)
            goal = np.array([*goal_xy, z])
            ff = np.array([*v[:2], 0.0]) * (1 - w)
            delta = self._drive(cmd, goal, ff)
            drz = self._turn(self._yaw_goal(obj, p))
            aligned = abs(_wrap_half(self._yaw_goal(obj, p)) - self._yaw()) < 0.1
            if d_obj < 0.009 and ee[2] - grasp_z < 0.008 and aligned:
                self.phase, self.phase_t = "close", 0
        elif self.phase == "close":
            gripper = 1.0
            goal = np.array([p[0] + v[0] * 0.05, p[1] + v[1] * 0.05, self._grasp_z(obj, p[2])])
            delta = self._drive(cmd, goal, np.array([*v[:2], 0.0]))
            if self.phase_t >= c.close_steps:
                self.phase, self.phase_t = "lift", 0
        elif self.phase == "lift":
            gripper = 1.0
            top = c.lift_z if self.task.success.kind == "lift" else c.carry_z
            delta = self._drive(cmd, np.array([cmd[0], cmd[1], top]), max_speed=0.35)
            lifted = p[2] - self._half_height(obj)
            if ee[2] > self._grasp_z(obj, self._half_height(obj)) + 0.05 and lifted < 0.02:
                self._start_goal()  # slipped: open and intercept again
            elif self.task.success.kind == "place" and ee[2] > c.carry_z - 0.03:
                self.phase, self.phase_t = "carry", 0
        elif self.phase == "carry":
            gripper = 1.0
            t = self._basket_target(obj)
            delta = self._drive(cmd, np.array([t[0], t[1], c.carry_z]), max_speed=0.45)
            if np.linalg.norm(ee[:2] - t[:2]) < 0.012:
                self.phase, self.phase_t = "lower", 0
            if p[2] - self._half_height(obj) < 0.02:  # dropped on the way
                self._start_goal()
        elif self.phase == "lower":
            gripper = 1.0
            t = self._basket_target(obj)
            bottom_gap = 0.025  # release this far above the basket floor
            z = 0.008 + bottom_gap + self._half_height(obj) + GRASP_OFFSET
            delta = self._drive(cmd, np.array([t[0], t[1], z]), max_speed=0.3)
            if ee[2] < z + 0.008:
                self.phase, self.phase_t = "release", 0
        elif self.phase == "release":
            gripper = 0.0
            delta = self._drive(cmd, cmd)
            if self.phase_t >= c.release_steps:
                self.phase, self.phase_t = "retreat", 0
        else:  # retreat, then the next goal
            gripper = 0.0
            delta = self._drive(cmd, np.array([cmd[0], cmd[1], c.hover_z + 0.02]), max_speed=0.4)
            if ee[2] > c.hover_z - 0.03:
                if self.goal + 1 < len(self.queue):
                    self.goal += 1
                self._start_goal()
        return np.array([*delta, 0.0, 0.0, drz, gripper])


EXPERTS: Registry[ExpertConfig] = Registry("expert")
EXPERTS.add("base", ExpertConfig())
EXPERTS.add("objects", ExpertConfig())
EXPERTS.add("environment", ExpertConfig())
EXPERTS.add("speed", ExpertConfig(cruise_speed=0.5))
EXPERTS.add("obstacle", ExpertConfig(steady_before=0.4, steady_after=1.2, steady_tol=0.12))
EXPERTS.add("amount", ExpertConfig(reach=(0.51, 0.75, -0.27, 0.27)))  # the arena, less a wall margin


def make_expert(env: DynaGraspEnv, **overrides) -> InterceptExpert:
    """The scripted expert of ``env``'s task family (``overrides`` replace config fields)."""
    cfg = EXPERTS.get(env.spec_task.family)
    return InterceptExpert(env, replace(cfg, **overrides) if overrides else cfg)


__all__ = ["EXPERTS", "ExpertConfig", "InterceptExpert", "Predictor", "make_expert"]
