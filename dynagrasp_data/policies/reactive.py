"""The privileged ``reactive`` base policy: a diagnostic baseline, clearly not a learned policy.

It reads the simulator and plans every chunk towards where the target is **now**, ignoring its velocity — the
failure mode the paper attributes to weak base policies. ``coarse`` adds Gaussian noise to the positions it
observes (:data:`NOISE`, the one place the 1 cm is written). Caching replays each recorded episode from its seed
(the simulator is deterministic and actions are stored as float32, so the replay is exact) and plans from the
simulator state at every frame, with the observation noise of a row drawn from the row's identity
(:func:`row_rng`); evaluation draws it per episode from the episode's seed. Both go through
:meth:`ReactivePolicy.chunk_from_env`.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from dynagrasp_data.datasets import DatasetRef, episode_seeds, repo_id
from dynagrasp_data.features import HORIZON
from dynagrasp_data.policies.base import POLICIES, PolicyRef, PolicySpec
from dynagrasp_data.sim.success import current_goals

NOISE = {"fine": 0.0, "coarse": 0.01}  # m of observation noise per checkpoint kind
HASH_FORMAT = "reactive-noise{setting:g}"  # the policy's identity in stores, runs and results


class ReactivePolicy:
    """Plans H steps towards the target's *current* position (then basket), from privileged simulator state.

    Stateless: the phase is read off the state (which goals are placed, whether the current object is held), so
    every frame's chunk can be computed independently — from a live env in evaluation, or by replaying a
    recorded episode from its seed when caching.
    """

    SPEED = 0.45  # m/s, commanded target speed
    HOVER_Z = 0.13
    CARRY_Z = 0.20

    needs_images = False
    type = "reactive"

    def __init__(self, obs_noise: float = 0.0, seed: int = 0, horizon: int = HORIZON):
        self.obs_noise = obs_noise
        self.rng = np.random.default_rng(seed)
        self.horizon = horizon
        self.hash = HASH_FORMAT.format(setting=obs_noise)

    @classmethod
    def from_ref(cls, ref: PolicyRef, device: str = "cpu") -> ReactivePolicy:
        return cls(obs_noise=ref.setting)

    def _current_goal(self, env, info) -> tuple[int, int | None]:
        rule = env.spec_task.success
        if rule.kind == "lift":
            return env.spec_task.targets[0], None
        placed = info.get("placed") or [False] * len(rule.goals)
        g = rule.goals[int(current_goals(np.array([placed]), len(rule.goals))[0])]
        return g.obj, g.basket

    def chunk_from_env(self, env, info: dict) -> np.ndarray:
        """(1, H, 7) chunk for the env's current state."""
        from dynagrasp_data.collect.experts import GRASP_OFFSET, MIN_GRASP_Z
        from dynagrasp_data.sim.controller import MAX_DPOS
        from dynagrasp_data.sim.episode import rest_height

        obj, basket = self._current_goal(env, info)
        ids = env.ids
        p = env.data.xpos[ids.object_bodies[obj]].copy()
        if self.obs_noise:
            p[:2] += self.rng.normal(0.0, self.obs_noise, 2)
        size = env.episode.objects[obj].size
        half = rest_height(env.spec_task.objects[obj], size)
        cmd = env.controller.target_pos.copy()
        fingers = env.data.qpos[list(ids.finger_qpos)]
        closed = float(np.mean(fingers)) < 0.03
        # Held: the fingers stopped on the object (not fully shut) and it is between them.
        held = closed and float(np.mean(fingers)) > 0.004 and np.linalg.norm(p[:2] - cmd[:2]) < 0.03 and \
            abs(p[2] + GRASP_OFFSET - cmd[2]) < 0.03
        grasp_z = max(half + GRASP_OFFSET, MIN_GRASP_Z)
        step = min(self.SPEED / 30.0, MAX_DPOS)
        out = np.zeros((self.horizon, 7), np.float32)
        for k in range(self.horizon):
            if held and basket is None:  # lift
                goal, grip = np.array([cmd[0], cmd[1], 0.30]), 1.0
            elif held:  # carry, lower over the basket, release
                c = env.data.xpos[ids.basket_bodies[basket]]
                over = np.linalg.norm(cmd[:2] - c[:2]) < 0.015
                low_z = 0.008 + 0.025 + half + GRASP_OFFSET
                goal = np.array([c[0], c[1], low_z if over else self.CARRY_Z])
                grip = 0.0 if over and cmd[2] < low_z + 0.01 else 1.0
            else:  # chase the object where it is now
                d = np.linalg.norm(p[:2] - cmd[:2])
                z = grasp_z + float(np.clip((d - 0.006) / 0.05, 0.0, 1.0)) * (self.HOVER_Z - grasp_z)
                goal = np.array([p[0], p[1], z])
                grip = 1.0 if (closed or (d < 0.01 and cmd[2] - grasp_z < 0.01)) else 0.0
            delta = goal - cmd
            n = np.linalg.norm(delta)
            if n > step:
                delta *= step / n
            cmd = cmd + delta
            out[k, :3] = delta
            out[k, 6] = grip
        return out[None]

    # ------------------------------------------------------------------------------------------- evaluation
    def reset(self, env, seed: int) -> None:
        self.rng = np.random.default_rng(seed)  # the episode's observation noise, from its seed alone

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.chunk_from_env(env, info)

    def advance(self, n: int) -> None:
        pass

    # ------------------------------------------------------------------------------------------- caching
    def cache_shards(self, refs: list[DatasetRef], store, shards: list[int], *, batch_size: int, num_workers: int,
                     on_rows: Callable[[int], None]) -> Iterator[tuple[int, np.ndarray]]:
        """Replay each recorded episode of a shard from its seed and plan at every frame from the simulator state
        (``batch_size`` and ``num_workers`` do not apply: one process replays)."""
        for s in shards:
            lo, hi = store.shard_rows(s)
            yield s, self.replay_chunks(refs, store.index(slice(lo, hi)), on_rows)

    def replay_chunks(self, refs: list[DatasetRef], index: np.ndarray, on_rows: Callable[[int], None]) -> np.ndarray:
        """(rows, H, 7): the chunk at each (dataset, episode, frame) row of ``index``, by replaying its episode."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from dynagrasp_data.sim.env import make_env

        out = np.empty((len(index), self.horizon, 7), np.float32)
        keys = index[:, :2]
        boundaries = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
        for seg in np.split(np.arange(len(index)), boundaries):
            d, ep = (int(x) for x in index[seg[0], :2])
            ref = refs[d]
            ds = LeRobotDataset(repo_id(ref.name), root=ref.root)
            lo = int(np.sum(ref.episode_lengths[:ep]))
            actions = np.asarray(ds.hf_dataset.select(range(lo, lo + ref.episode_lengths[ep]))["action"], np.float32)
            env = make_env(ref.name, render_images=False)
            _, info = env.reset(seed=episode_seeds(Path(ref.root))[ep])
            want = {int(index[r, 2]): r for r in seg}
            for t in range(max(want) + 1):
                if t in want:
                    # the observation noise of a row is a function of (dataset, episode, frame) alone, never of the
                    # process or of where a resumed run started
                    self.rng = row_rng(ref.name, ep, t)
                    out[want[t]] = self.chunk(env, None, info)[0]
                _, _, _, _, info = env.step(actions[t])
            env.close()
            on_rows(len(seg))
        return out


def row_rng(dataset: str, episode: int, frame: int) -> np.random.Generator:
    """The generator of one cached row's randomness, seeded by the row's identity (dataset name, episode, frame)."""
    return np.random.default_rng([zlib.crc32(dataset.encode()), int(episode), int(frame)])


POLICIES.add("reactive", PolicySpec(
    "reactive", "privileged diagnostic: aims at where the target is now (coarse: 1 cm observation noise)",
    ReactivePolicy.from_ref, settings=NOISE, hash_format=HASH_FORMAT, privileged=True,
    note="aims at where the target is now; coarse adds observation noise"))
