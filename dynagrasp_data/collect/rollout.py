"""One recorded episode: a policy (the scripted expert, a teleoperator, a recovery takeover) run on an env from a
seed until success or the step limit, every frame kept (:func:`run_episode`), with the target's rebound and contact
events (:class:`TargetEvents`) for the sidecar."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from dynagrasp_data.collect.recorder import Episode
from dynagrasp_data.features import CAMERAS, IMAGE_SIZE, STATE_DIM

#: A velocity change of the target larger than this fraction of its speed (floor 0.03 m/s) is an "event"
#: (rebound off an obstacle, a hit by another object); events closer than REBOUND_GAP steps are one.
REBOUND_FRACTION = 0.3
REBOUND_GAP = 5


class TargetEvents:
    """Per target: rebounds (large velocity changes) before the robot first touches it, and that step."""

    def __init__(self, env, info: dict):
        m = env.model
        joint = int(np.flatnonzero(m.jnt_qposadr == env.ids.arm_qpos[0])[0])
        robot_root = m.body_rootid[m.jnt_bodyid[joint]]
        self._robot_geoms = np.flatnonzero(m.body_rootid[m.geom_bodyid] == robot_root)
        self._env = env
        self.targets = [i for i, o in enumerate(info["objects"]) if o["is_target"]]
        self.rebounds = [0] * len(self.targets)
        self.contact_step: list[int | None] = [None] * len(self.targets)
        self._last_event = [-REBOUND_GAP] * len(self.targets)
        self._v = [np.asarray(info["objects"][i]["linvel"][:2]) for i in self.targets]

    def update(self, info: dict, step: int) -> None:
        data, ids = self._env.data, self._env.ids
        pairs = np.array([data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]]) if data.ncon else None
        for k, i in enumerate(self.targets):
            if self.contact_step[k] is not None:
                continue
            if pairs is not None:
                g = ids.object_geoms[i]
                other = np.concatenate([pairs[1][pairs[0] == g], pairs[0][pairs[1] == g]])
                if np.isin(other, self._robot_geoms).any():
                    self.contact_step[k] = step
                    continue
            v = np.asarray(info["objects"][i]["linvel"][:2])
            if np.linalg.norm(v - self._v[k]) > REBOUND_FRACTION * max(float(np.linalg.norm(self._v[k])), 0.03):
                if step - self._last_event[k] >= REBOUND_GAP:
                    self.rebounds[k] += 1
                self._last_event[k] = step
            self._v[k] = v

    def meta(self, episode) -> dict[str, Any]:
        steps = [s for s in self.contact_step if s is not None]
        return {
            "target_speeds": [round(float(episode.objects[i].speed), 5) for i in self.targets],
            "rebounds_before_contact": list(self.rebounds),
            "first_contact_step": min(steps) if steps else None,
        }


def run_episode(
    env, policy, seed: int, source: str = "scripted", keep_failed: bool = False, spool: Path | None = None
) -> Episode:
    """Run ``policy`` on ``env`` from ``seed`` until success or the step limit; record every frame.

    The action is cast to float32 *before* it is applied, so the recorded actions replayed open-loop from the
    same seed reproduce the episode exactly. Arrays are dropped from failed episodes unless ``keep_failed``.
    With ``spool`` (a directory), frames are rendered straight into raw files there (``ep.spool``, cut to the
    episode's length; deleted for a failed episode) instead of ``ep.images``.
    """
    obs, info = env.reset(seed=seed)
    policy.reset(obs, info)
    events = TargetEvents(env, info)
    cap = env.max_steps
    shape = (cap, IMAGE_SIZE, IMAGE_SIZE, 3)
    if spool is not None:
        paths = {cam: Path(spool) / f"{env.spec_task.name}-{seed}-{cam}.u8" for cam in CAMERAS}
        images = {cam: np.memmap(paths[cam], dtype=np.uint8, mode="w+", shape=shape) for cam in CAMERAS}
    else:
        images = {cam: np.empty(shape, np.uint8) for cam in CAMERAS}
    state = np.empty((cap, STATE_DIM), np.float32)
    action = np.empty((cap, 7), np.float32)
    instruction = info["instruction"]
    n = 0
    while True:
        a = np.asarray(policy.act(obs, info), dtype=np.float32)
        for cam in CAMERAS:
            images[cam][n] = obs["pixels"][cam]
        state[n] = obs["agent_pos"]
        action[n] = a
        obs, _, terminated, truncated, info = env.step(a)
        n += 1
        events.update(info, n)
        if terminated or truncated:
            break
    success = bool(info["success"])
    ep = Episode(
        task=env.spec_task.name,
        seed=int(seed),
        success=success,
        steps=n,
        instruction=instruction,
        source=source,
        meta=events.meta(info["episode"]),
    )
    if hasattr(policy, "episode_meta"):  # e.g. a recovery episode's takeover step (dynagrasp_data.eval.recovery)
        ep.meta.update(policy.episode_meta())
        if success and ep.meta.get("expert_from") is not None and ep.meta["expert_from"] >= n:
            success = ep.success = False  # finished before the expert took over: no expert frame to learn from
    keep = success or keep_failed
    if keep:
        ep.state, ep.action = state[:n].copy(), action[:n].copy()
    if spool is not None:
        del images  # unmap before cutting the files to length (or deleting them)
        for path in paths.values():
            if keep:
                os.truncate(path, n * IMAGE_SIZE * IMAGE_SIZE * 3)
            else:
                path.unlink()
        ep.spool = {cam: str(p) for cam, p in paths.items()} if keep else None
    elif keep:  # copies of the first n frames: a view would keep the whole step-limit buffer alive
        ep.images = {cam: images[cam][:n].copy() for cam in CAMERAS}
    return ep
