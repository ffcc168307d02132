"""7-D end-effector delta actions -> joint position targets, by differential IK (mink) at 30 Hz.

The controller keeps a *target pose* for the ``end_effector`` site (between the fingertips). Each action moves
that target by ``(dx, dy, dz)`` metres and rotates it by the axis-angle ``(drx, dry, drz)`` radians, both in the
world frame, then mink solves one differential-IK step from the last joint command towards it; the seven arm
position servos receive the result and the fingers receive ``(1 - gripper) * 0.04`` m each.

Per-step limits (an action outside them is clipped, never rejected):

=================  ===============================  ================
component          limit per 30 Hz step             as a rate
=================  ===============================  ================
dx, dy, dz         +-0.025 m each                   0.75 m/s
drx, dry, drz      +-0.15 rad each                  4.5 rad/s
gripper            [0, 1] (0 open, 1 closed)        absolute command
=================  ===============================  ================

The target position is also kept inside ``WORKSPACE`` and within ``LEASH`` metres of the measured site position,
so a blocked arm does not wind up a target it would later jump to.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from dynagrasp_data.features import ACTION_DIM
from dynagrasp_data.sim import robot

MAX_DPOS = 0.025
MAX_DROT = 0.15
ACTION_LOW = np.array([-MAX_DPOS] * 3 + [-MAX_DROT] * 3 + [0.0], dtype=np.float32)
ACTION_HIGH = np.array([MAX_DPOS] * 3 + [MAX_DROT] * 3 + [1.0], dtype=np.float32)
WORKSPACE = np.array([[0.10, -0.65, 0.005], [0.90, 0.65, 0.60]])  # (low, high) for the site position, metres
LEASH = 0.10
#: Gripper pointing straight down, fingers closing along world y.
DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def validate_action(action) -> np.ndarray:
    """Return ``action`` as a (7,) array of float32 values or raise ``ValueError`` saying what was expected."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},): (dx, dy, dz, drx, dry, drz, gripper); got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite; got {a.tolist()}")
    # Quantised to float32, the datasets' dtype, so a recorded episode replays bit for bit from its seed.
    return a.astype(np.float32).astype(np.float64)


class DeltaEEController:
    """Differential IK from the robot-only Panda model, so object free joints never enter the solve."""

    def __init__(self, ik_iterations: int = 2):
        self.model = robot.panda_spec().compile()
        self.configuration = mink.Configuration(self.model)
        self.task = mink.FrameTask(robot.EE_SITE, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
        self.posture = mink.PostureTask(self.model, cost=1e-3)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.ik_iterations = ik_iterations
        self.q_cmd = np.zeros(self.model.nq)
        self.target_pos = np.zeros(3)
        self.target_rot = DOWN.copy()
        home = np.array([*robot.HOME_QPOS, robot.FINGER_OPEN, robot.FINGER_OPEN])
        self.posture.set_target(home)

    def reset(self, q: np.ndarray) -> None:
        """Start from measured robot joints ``q`` (9,): the target becomes the current site pose."""
        self.q_cmd = np.array(q, dtype=np.float64)
        self.configuration.update(self.q_cmd)
        pose = self.configuration.get_transform_frame_to_world(robot.EE_SITE, "site")
        self.target_pos = pose.translation().copy()
        self.target_rot = pose.rotation().as_matrix().copy()

    def step(self, action: np.ndarray, measured_ee: np.ndarray) -> tuple[np.ndarray, float]:
        """Apply one (validated) action; return the 7 arm joint targets and the per-finger opening (m)."""
        a = np.clip(action, ACTION_LOW, ACTION_HIGH)
        pos = np.clip(self.target_pos + a[:3], WORKSPACE[0], WORKSPACE[1])
        off = pos - measured_ee
        dist = float(np.linalg.norm(off))
        if dist > LEASH:
            pos = measured_ee + off * (LEASH / dist)
        self.target_pos = pos
        drot = np.zeros(9)
        quat = np.zeros(4)
        angle = float(np.linalg.norm(a[3:6]))
        if angle > 0:
            mujoco.mju_axisAngle2Quat(quat, a[3:6] / angle, angle)
            mujoco.mju_quat2Mat(drot, quat)
            self.target_rot = drot.reshape(3, 3) @ self.target_rot
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(self.target_rot), self.target_pos)
        self.task.set_target(target)
        self.configuration.update(self.q_cmd)
        dt = 1.0 / 30.0
        for _ in range(self.ik_iterations):
            v = mink.solve_ik(self.configuration, [self.task, self.posture], dt, "daqp", 1e-3, limits=self.limits)
            self.configuration.integrate_inplace(v, dt)
        self.q_cmd = self.configuration.q.copy()
        finger = (1.0 - float(a[6])) * robot.FINGER_OPEN
        return self.q_cmd[:7].copy(), finger
