"""Uniform random actions as a base policy (``--vla random``): an evaluation-only sanity check that should never
succeed."""

from __future__ import annotations

import numpy as np

from dynagrasp_data.features import HORIZON
from dynagrasp_data.policies.base import POLICIES, PolicyRef, PolicySpec


class RandomPolicy:
    """Uniform random actions inside the per-step limits (gripper uniform in [0, 1])."""

    needs_images = False
    hash = type = "random"

    def __init__(self, horizon: int = HORIZON):
        self.horizon = horizon
        self.rng = np.random.default_rng(0)

    @classmethod
    def from_ref(cls, ref: PolicyRef, device: str = "cpu") -> RandomPolicy:
        return cls()

    def reset(self, env, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        from dynagrasp_data.sim.controller import ACTION_HIGH, ACTION_LOW

        return self.rng.uniform(ACTION_LOW, ACTION_HIGH, (1, self.horizon, len(ACTION_LOW))).astype(np.float32)

    def advance(self, n: int) -> None:
        pass


POLICIES.add("random", PolicySpec("random", "uniform random actions (sanity check, evaluation only)",
                                  RandomPolicy.from_ref, cacheable=False))
