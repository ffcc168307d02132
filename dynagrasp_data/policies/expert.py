"""The scripted expert as a base policy (``--vla expert``): an evaluation-only sanity check.

Its chunk is the expert's own next H actions, found by looking ahead in the simulator (:class:`ExpertPolicy`);
executing the chunk reproduces the expert exactly. Nothing is cached or trained for it, and its ``--ckpt`` is
recorded but changes nothing.
"""

from __future__ import annotations

import copy

import numpy as np

from dynagrasp_data.features import ACTION_DIM, HORIZON
from dynagrasp_data.policies.base import POLICIES, PolicyRef, PolicySpec


class EnvSnapshot:
    """Everything a control step reads or writes, copied so that stepping ahead can be undone exactly.

    ``mj_copyData`` copies the whole ``MjData`` — state, warm start, *and* the derived quantities (body and site
    positions, contacts) that the env reads after a step and that ``mj_setState`` + ``mj_forward`` would recompute
    from the integrated state rather than restore. Beside the simulator: the controller's joint command and target
    pose (its mink configuration is rebuilt from ``q_cmd`` at every step), the success tracker and the step count.
    """

    def __init__(self, env):
        import mujoco  # imported here: the registry is read by every CLI call, the simulator only by episodes

        self._copy = mujoco.mj_copyData
        self.data = mujoco.MjData(env.model)

    def save(self, env) -> None:
        self._copy(self.data, env.model, env.data)
        c = env.controller
        self.controller = (c.q_cmd.copy(), c.target_pos.copy(), c.target_rot.copy())
        self.tracker = (list(env.tracker.first_placed), env.tracker.order_broken)
        self.steps = env.steps

    def restore(self, env) -> None:
        self._copy(env.data, env.model, self.data)
        c = env.controller
        c.q_cmd, c.target_pos, c.target_rot = (a.copy() for a in self.controller)
        env.tracker.first_placed, env.tracker.order_broken = list(self.tracker[0]), self.tracker[1]
        env.steps = self.steps


class ExpertPolicy:
    """The scripted expert as a base policy: its chunk is the expert's own next H actions.

    ``chunk`` saves the env (:class:`EnvSnapshot`) and the expert's fields, steps the expert H times without
    rendering, records its actions and the expert's fields after each of them, and restores the env. Physics is
    deterministic and actions are float32-quantised the same way in both passes, so executing the chunk reproduces
    the expert step for step. After the loop executes the first ``n`` chunk actions it calls ``advance(n)``, which
    moves the expert's fields (phase, commanded velocity, predicted track) to where they were after those ``n``
    actions; with latency holds or DynaWM in between, the expert then plans from the state the env is really in,
    with the internal state of having issued its own actions.

    If the episode ends during the look-ahead the rest of the chunk holds (zero deltas, the last gripper command).
    """

    needs_images = False
    hash = type = "expert"
    _OWN = ("env", "cfg", "task", "predictor")  # expert fields that are not episode state

    def __init__(self, horizon: int = HORIZON):
        self.horizon = horizon
        self.expert = None
        self._env = None

    @classmethod
    def from_ref(cls, ref: PolicyRef, device: str = "cpu") -> ExpertPolicy:
        return cls()

    def fork(self) -> ExpertPolicy:
        """Another episode's expert, beside this one's (its own env, planner and snapshot)."""
        return type(self)(self.horizon)

    def reset(self, env, seed: int) -> None:
        from dynagrasp_data.collect.experts import make_expert

        if self._env is not env:
            self._env, self.expert, self.snapshot = env, make_expert(env), EnvSnapshot(env)
        self.expert.reset()
        self._after: list[dict] = []

    def _fields(self) -> dict:
        return copy.deepcopy({k: v for k, v in vars(self.expert).items() if k not in self._OWN})

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        out = np.zeros((1, self.horizon, ACTION_DIM), np.float32)
        start = self._fields()
        self.snapshot.save(env)
        render, env.render_images = env.render_images, False
        self._after = []
        try:
            done = False
            for k in range(self.horizon):
                if done:
                    out[0, k, 6] = out[0, k - 1, 6]
                else:
                    out[0, k] = np.asarray(self.expert.act(), np.float32)
                    _, _, terminated, truncated, _ = env.step(out[0, k])
                    done = terminated or truncated
                self._after.append(self._fields())
        finally:
            env.render_images = render
            self.snapshot.restore(env)
            vars(self.expert).update(start)
        return out

    def advance(self, n: int) -> None:
        if n:
            vars(self.expert).update(self._after[n - 1])


POLICIES.add("expert", PolicySpec("expert", "the scripted expert's next H actions (sanity check, evaluation only)",
                                  ExpertPolicy.from_ref, cacheable=False, privileged=True,
                                  ceiling=True))
