"""Base policies as the closed loop sees them: ``reset(env, seed)``, ``chunk(env, obs, info) -> (1, H, 7)``.

=========================  ===========================================================================================
``--vla``                  what emits the chunk
=========================  ===========================================================================================
smolvla, xvla, pi0, pi05,  a frozen lerobot checkpoint (:class:`~dynagrasp_data.cache.adapters.FrozenLeRobotPolicy`),
act, diffusion             fed the current observation as a lerobot batch (:func:`lerobot_batch`)
reactive                   :class:`~dynagrasp_data.cache.adapters.ReactivePolicy`: ``fine`` exact state, ``coarse``
                           0.01 m observation noise (as ``cache-chunks`` uses it)
expert                     the scripted expert (:mod:`dynagrasp_data.collect.experts`) wrapped as a base policy, for
                           sanity checks: its chunk is the expert's next H actions, found by looking ahead in the
                           simulator (:class:`ExpertBase`); executing the chunk reproduces the expert exactly
random                     uniform random actions inside the controller's limits (a policy that should never succeed)
=========================  ===========================================================================================

``expert`` and ``random`` are evaluation-only: they are not in the base-policy registry of the cache (nothing is
cached or trained for them) and their ``--ckpt`` is recorded but changes nothing.

Every base is re-seeded per episode from the episode's seed (``reset``), so an episode's chunks are a function of
its seed alone, whichever process runs it. A base that does not read pixels says so (``needs_images``); the loop then
skips rendering unless DynaWM or a video needs the frames (rendering is ~90 % of a control step).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from dynagrasp_data.cache.policies import BASE_POLICIES, check_ckpt_kind, checkpoint_hash, resolve_policy_path
from dynagrasp_data.cache.store import HORIZON
from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE
from dynagrasp_data.registry import Registry
from dynagrasp_data.sim.controller import ACTION_HIGH, ACTION_LOW

REACTIVE_NOISE = {"fine": 0.0, "coarse": 0.01}  # m of observation noise per checkpoint kind (cache-chunks' default)


@dataclass(frozen=True)
class EvalBaseSpec:
    name: str
    kind: str  # "lerobot" | "reactive" | "expert" | "random"
    note: str


EVAL_BASES: Registry[EvalBaseSpec] = Registry("base policy")
for _name in BASE_POLICIES.names():
    _p = BASE_POLICIES.get(_name)
    EVAL_BASES.add(_name, EvalBaseSpec(_name, "lerobot" if _p.kind == "lerobot" else "reactive", _p.note))
EVAL_BASES.add("expert", EvalBaseSpec("expert", "expert", "the scripted expert's next H actions (sanity check)"))
EVAL_BASES.add("random", EvalBaseSpec("random", "random", "uniform random actions (sanity check)"))


# ---------------------------------------------------------------------------------------------- observations
def lerobot_batch(obs: dict, instruction: str) -> dict:
    """The lerobot batch of one env observation: ``observation.images.<cam>`` float (1, 3, H, W) in [0, 1],
    ``observation.state`` (1, 9) float32, ``task`` [instruction] — what a ``LeRobotDataset`` frame holds."""
    import torch

    batch = {OBS_IMAGES[c]: torch.from_numpy(obs["pixels"][c]).permute(2, 0, 1)[None].float() / 255.0 for c in CAMERAS}
    batch[OBS_STATE] = torch.from_numpy(np.asarray(obs["agent_pos"], np.float32))[None]
    batch["task"] = [instruction]
    return batch


# ---------------------------------------------------------------------------------------------- adapters
class LeRobotBase:
    """A frozen lerobot checkpoint. ``torch.manual_seed(seed)`` per episode makes sampling policies (Diffusion,
    the flow-matching VLAs) repeatable."""

    needs_images = True

    def __init__(self, path: str | Path, device: str = "cpu"):
        from dynagrasp_data.cache.adapters import FrozenLeRobotPolicy

        self.policy = FrozenLeRobotPolicy(path, device=device)
        self.hash = self.policy.hash

    def reset(self, env, seed: int) -> None:
        import torch

        torch.manual_seed(seed)

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.policy.chunk(lerobot_batch(obs, info["instruction"]))

    def advance(self, n: int) -> None:
        pass


class ReactiveBase:
    """The privileged reactive diagnostic; its observation noise is drawn from a generator seeded per episode."""

    needs_images = False

    def __init__(self, obs_noise: float):
        from dynagrasp_data.cache.adapters import ReactivePolicy

        self.policy = ReactivePolicy(obs_noise=obs_noise)
        self.hash = self.policy.hash

    def reset(self, env, seed: int) -> None:
        self.policy.rng = np.random.default_rng(seed)

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.policy.chunk_from_env(env, info)

    def advance(self, n: int) -> None:
        pass


class RandomBase:
    """Uniform random actions inside the per-step limits (gripper uniform in [0, 1])."""

    needs_images = False
    hash = "random"

    def __init__(self, horizon: int = HORIZON):
        self.horizon = horizon
        self.rng = np.random.default_rng(0)

    def reset(self, env, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.rng.uniform(ACTION_LOW, ACTION_HIGH, (1, self.horizon, len(ACTION_LOW))).astype(np.float32)

    def advance(self, n: int) -> None:
        pass


class EnvSnapshot:
    """Everything a control step reads or writes, copied so that stepping ahead can be undone exactly.

    ``mj_copyData`` copies the whole ``MjData`` — state, warm start, *and* the derived quantities (body and site
    positions, contacts) that the env reads after a step and that ``mj_setState`` + ``mj_forward`` would recompute
    from the integrated state rather than restore. Beside the simulator: the controller's joint command and target
    pose (its mink configuration is rebuilt from ``q_cmd`` at every step), the success tracker and the step count.
    """

    def __init__(self, env):
        self.data = mujoco.MjData(env.model)

    def save(self, env) -> None:
        mujoco.mj_copyData(self.data, env.model, env.data)
        c = env.controller
        self.controller = (c.q_cmd.copy(), c.target_pos.copy(), c.target_rot.copy())
        self.tracker = (list(env.tracker.first_placed), env.tracker.order_broken)
        self.steps = env.steps

    def restore(self, env) -> None:
        mujoco.mj_copyData(env.data, env.model, self.data)
        c = env.controller
        c.q_cmd, c.target_pos, c.target_rot = (a.copy() for a in self.controller)
        env.tracker.first_placed, env.tracker.order_broken = list(self.tracker[0]), self.tracker[1]
        env.steps = self.steps


class ExpertBase:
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
    hash = "expert"
    _OWN = ("env", "cfg", "task", "predictor")  # expert fields that are not episode state

    def __init__(self, horizon: int = HORIZON):
        self.horizon = horizon
        self.expert = None
        self._env = None

    def reset(self, env, seed: int) -> None:
        from dynagrasp_data.collect.experts import make_expert

        if self._env is not env:
            self._env, self.expert, self.snapshot = env, make_expert(env), EnvSnapshot(env)
        self.expert.reset()
        self._after: list[dict] = []

    def _fields(self) -> dict:
        return copy.deepcopy({k: v for k, v in vars(self.expert).items() if k not in self._OWN})

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        out = np.zeros((1, self.horizon, len(ACTION_LOW)), np.float32)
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


# ---------------------------------------------------------------------------------------------- resolution
@dataclass(frozen=True)
class BaseRef:
    """What a process needs to build the base policy (picklable, resolved once in the main process)."""

    vla: str
    ckpt: str
    kind: str
    path: str | None  # lerobot checkpoint dir or hub id
    hash: str

    def build(self, device: str = "cpu"):
        if self.kind == "lerobot":
            return LeRobotBase(self.path, device)
        if self.kind == "reactive":
            return ReactiveBase(REACTIVE_NOISE[self.ckpt])
        if self.kind == "expert":
            return ExpertBase()
        return RandomBase()


def resolve_base(vla: str, ckpt: str, policy_path: str | Path | None = None,
                 checkpoint_root: str | Path = "checkpoints") -> BaseRef:
    """Check ``vla`` / ``ckpt`` and find the checkpoint (``UnknownNameError``, ``ValueError`` or
    ``MissingCheckpointError`` saying what is wrong) without loading any weights."""
    spec = EVAL_BASES.get(vla)
    check_ckpt_kind(ckpt)
    if spec.kind == "lerobot":
        path = resolve_policy_path(vla, ckpt, policy_path, checkpoint_root)
        return BaseRef(vla, ckpt, spec.kind, str(path), checkpoint_hash(path))
    if policy_path is not None:
        raise ValueError(f"--policy-path is for lerobot checkpoints; {vla!r} has no weights")
    if spec.kind == "reactive":
        return BaseRef(vla, ckpt, spec.kind, None, f"reactive-noise{REACTIVE_NOISE[ckpt]:g}")
    return BaseRef(vla, ckpt, spec.kind, None, spec.kind)
