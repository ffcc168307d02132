"""``perceived``: a learned, vision-only base in two parts, a perception net in front of a state policy.

End to end, a from-scratch Diffusion Policy on 64-96 px views trained on these cores rarely grasps the moving ball
(docs/results.md). The same policy class handed the task state (the target's position and velocity
and its basket's position) succeeds on Speed: perception is the wall, and it can be learned on its own, with direct
supervision, in a fraction of the time. This base is the two learned parts together; at inference it reads only what
a deployed policy reads, the three views, the robot state and the instruction:

1. :class:`PerceptionNet` reads the three views (resized to ``size`` px; the robot state too in checkpoints whose
   ``perception.json`` says ``state_input``) and the instruction (a bag of its words) and perceives, for each goal
   the instruction names in its order (up to :data:`MAX_GOALS`: the Amount family has two or three), the goal
   object's x, y and its basket's x, y (:data:`PERCEIVED`, metres), whether that object is placed, and whether the
   instruction has that goal at all. It is trained on the recordings with the labels ``cache-targets`` extracts
   (privileged in training only, as a simulator's labels are). The moving distractor and the static props are never
   labelled, so the net learns to look past them; the instruction tells it which object a slot is (the benchmark has
   one instruction template per task; a bag of words tells them apart, and a task whose instruction only reorders
   another's words would need an encoder that reads word order).
2. The state policy, a lerobot ``dynagrasp_diffusion`` checkpoint trained on the robot state plus the task state
   of the goal being worked on (``observation.environment_state``,
   :data:`~dynagrasp_data.policies.lerobot.TASK_STATE_FIELDS`; the first goal not yet placed,
   :func:`~dynagrasp_data.sim.success.current_goals`, the rule of the privileged ``reactive`` base) with 2 observation
   steps ``lag`` control steps apart, is fed the *perceived* task state: at t - lag and at t, the goal chosen by the
   same rule from the flags perceived there (:func:`chosen_goals`), that goal's positions, its velocity the finite
   difference of its position over ``lag`` steps (so the net runs at t - 2 lag, t - lag and t).

Checkpoint layout (``checkpoints/perceived/<fine|coarse>/pretrained_model/``, made by ``dynagrasp finetune-base
--vla perceived``, :mod:`dynagrasp_data.cache.perceived`): the state policy's lerobot files (``config.json``,
``model.safetensors``, the processors) plus ``perception.safetensors`` (the net's weights) and ``perception.json``
(:data:`PERCEPTION_FORMAT`: its architecture, goal slots, input size, lag, instruction vocabulary and the
standardisation of its inputs and outputs, and
``gripper``: ``"binary"`` rounds the chunks' gripper commands at 0.5; ``basket``: ``"held"`` feeds the state policy,
at every step, the median of each goal's baskets perceived at the observations of steps :data:`BASKET_HOLD_FRAMES`
(0, 5, ..., 20) the episode has reached, absent or ``"per-frame"`` the basket perceived at each frame). The checkpoint hash
covers both parts.

Why ``"held"``: the basket is static in an episode and perceived well before the arm moves (~10 mm median at step
0), but once the arm carries the target the net's basket drifts by 15-20 cm or jumps to the other basket (~0.9 m) in
closed loop (docs/results.md). The frames are fixed steps, not "whatever was rendered": caching takes the recorded
frames 0, 5, ..., 20 a row's frame has reached, and evaluation the same steps whatever else it renders (``fixed_frames``:
the loop renders them for the base arm too, which otherwise renders only what its chunks read), so the base's inputs at
every replan are the same in caching, in the base arm and in the DynaWM arm (which renders every step).

Caching reads the recorded frames t - 2 lag, t - lag and t (clamped to the episode, as lerobot's delta indices are)
through the same per-frame code evaluation runs on the rendered ones, so ``cache-chunks`` and DynaWM take this base
like any other.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dynagrasp_data.features import ACTION_NAMES, CAMERAS, OBS_IMAGES, OBS_STATE, OBS_TARGET, STATE_DIM
from dynagrasp_data.images import resize_uint8
from dynagrasp_data.policies.base import POLICIES, PolicyRef, PolicySpec, verified_hash
from dynagrasp_data.policies.lerobot import TASK_STATE_FIELDS, LeRobotPolicy, history_frames, iter_shard_chunks
from dynagrasp_data.sim.success import current_goals
from dynagrasp_data.stores.targets import MAX_GOALS

#: of :data:`TASK_STATE_FIELDS`, what the perception net regresses (the rest, vx and vy, are finite differences)
PERCEIVED = ("x", "y", "basket_x", "basket_y")
PERCEIVED_INDEX = [TASK_STATE_FIELDS.index(f) for f in PERCEIVED]
PERCEPTION_WEIGHTS = "perception.safetensors"
PERCEPTION_CONFIG = "perception.json"
PERCEPTION_FORMAT = "dynagrasp-perception/2"
#: formats still read: 1 is a net of one goal that reads no instruction and outputs only its 4 positions
READ_FORMATS = ("dynagrasp-perception/1", PERCEPTION_FORMAT)
GRIPPER = ACTION_NAMES.index("gripper")
CONTROL_HZ = 30.0
#: ``basket: "held"``: the basket is the median of those perceived at the observations of these steps (those reached)
BASKET_HOLD_STEPS = 20
BASKET_HOLD_FRAMES = tuple(range(0, BASKET_HOLD_STEPS + 1, 5))
BASKET_MODES = ("per-frame", "held")


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) -> (B, K, 2): the expected x, y in [-1, 1] of each channel's softmax over the image."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, k, h, w = x.shape
        p = torch.softmax(x.flatten(2), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=-1)


class PerceptionNet(nn.Module):
    """(B, V, 3, S, S) uint8 views + (B, 9) standardised state + (B, W) instruction words -> (B, G * 6): per goal
    slot g (the instruction's goals in order), the standardised :data:`PERCEIVED` of its object and basket, then G
    logits "goal g's object is placed", then G logits "the instruction has a goal g".

    One trunk shared by the views (4 convolutions, GroupNorm, ``keypoints`` spatial-softmax keypoints a view), an MLP
    over the V x K x 2 keypoint coordinates, the instruction's bag of words (``vocab`` words; none: not read) and,
    with ``state_input``, the robot state. The keypoints do not depend on the instruction: the head picks out of
    them the objects it names. Without ``state_input`` the state is not read: trained on demonstrations, where the
    ball is always near the closing gripper, a net that reads the state learns to place the ball at the end effector
    and keeps it there when a grasp misses. ``flags`` False (format 1): one goal, its 4 positions only."""

    def __init__(self, keypoints: int = 32, width: int = 32, views: int = len(CAMERAS), state_input: bool = True,
                 goals: int = MAX_GOALS, vocab: int = 0, flags: bool = True):
        super().__init__()

        def block(i, o, k, s):
            return [nn.Conv2d(i, o, k, s, k // 2), nn.GroupNorm(8, o), nn.ReLU()]

        # at 96 px: 5x5/2 -> 48 px, 3x3 -> 48, 3x3/2 -> 24, 3x3 -> 24, then one keypoint map a channel
        self.trunk = nn.Sequential(*block(3, 16, 5, 2), *block(16, width, 3, 1), *block(width, width, 3, 2),
                                   *block(width, width, 3, 1), nn.Conv2d(width, keypoints, 1), SpatialSoftmax())
        self.views, self.state_input, self.goals, self.flags = views, state_input, goals, flags
        out = goals * (len(PERCEIVED) + 2 * flags)
        self.head = nn.Sequential(nn.Linear(views * keypoints * 2 + STATE_DIM * state_input + vocab, 256), nn.ReLU(),
                                  nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, out))

    def forward(self, views: torch.Tensor, state: torch.Tensor, words: torch.Tensor | None = None) -> torch.Tensor:
        b = views.shape[0]
        x = views.flatten(0, 1).float() / 255.0  # (B * V, 3, S, S)
        parts = [self.trunk(x).reshape(b, -1)]  # (B, V * K * 2)
        if self.state_input:
            parts.append(state)
        if words is not None and words.shape[1]:
            parts.append(words)
        return self.head(torch.cat(parts, dim=-1))  # (B, G * 6), or (B, 4) without flags

    def split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The head's output -> positions (B, G, 4), placed logits (B, G), present logits (B, G) (None without
        flags)."""
        g, n = self.goals, len(PERCEIVED)
        pos = out[:, : g * n].reshape(-1, g, n)
        if not self.flags:
            return pos, None, None
        return pos, out[:, g * n: g * (n + 1)], out[:, g * (n + 1):]


def chosen_goals(placed: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(N,) the goal slot the state policy is fed at each of N observations, from what is perceived there: the first
    present goal not placed (:func:`~dynagrasp_data.sim.success.current_goals`, the privileged policy's rule)."""
    return current_goals(placed, np.maximum(1, np.asarray(present, bool).sum(-1)))


def check_perceived_dir(src, given: str, flag: str) -> Path:
    """``src`` (a checked ``--policy-path``/``--init-from``) as a local ``perceived`` checkpoint directory: both parts'
    files, or a one-line refusal naming what it is not."""
    if not isinstance(src, Path) or not all((src / f).is_file() for f in (PERCEPTION_CONFIG, PERCEPTION_WEIGHTS)):
        raise ValueError(f"{flag} {given} is not a perceived checkpoint: a local directory with {PERCEPTION_CONFIG} "
                         f"and {PERCEPTION_WEIGHTS} beside the state policy's files")
    return src


class Perception:
    """A trained :class:`PerceptionNet` with its input size, vocabulary and standardisation: views + state +
    instruction -> each goal's positions in metres and its flags."""

    def __init__(self, net: PerceptionNet, config: dict):
        self.net = net.eval().requires_grad_(False)
        self.config = config
        self.size = int(config["size"])
        self.lag = int(config["lag"])
        self.vocab = list(config.get("vocab") or [])
        self._mean, self._std = (np.asarray(config[k], np.float32) for k in ("mean", "std"))
        self._s_mean, self._s_std = (np.asarray(config[k], np.float32) for k in ("state_mean", "state_std"))

    @staticmethod
    def make_net(config: dict) -> PerceptionNet:
        """The untrained net a ``perception.json`` describes (format 1: one goal, no words, no flags)."""
        flags = config["format"] != READ_FORMATS[0]
        return PerceptionNet(keypoints=int(config["keypoints"]), width=int(config["width"]),
                             state_input=bool(config.get("state_input", True)),  # absent: a net that reads the state
                             goals=int(config.get("goals", 1)), vocab=len(config.get("vocab") or []), flags=flags)

    @classmethod
    def load(cls, path: str | Path) -> Perception:
        """From a ``perceived`` checkpoint directory (``perception.json`` + ``perception.safetensors``)."""
        from safetensors.torch import load_file

        p = Path(path)
        if not (p / PERCEPTION_CONFIG).is_file() or not (p / PERCEPTION_WEIGHTS).is_file():
            raise FileNotFoundError(f"{p} is not a perceived checkpoint: it lacks {PERCEPTION_CONFIG} or "
                                    f"{PERCEPTION_WEIGHTS} (make one with `dynagrasp finetune-base --vla perceived`)")
        config = json.loads((p / PERCEPTION_CONFIG).read_text())
        if config.get("format") not in READ_FORMATS:
            raise ValueError(f"{p / PERCEPTION_CONFIG}: format {config.get('format')!r}, expected one of {READ_FORMATS}")
        net = cls.make_net(config)
        net.load_state_dict(load_file(str(p / PERCEPTION_WEIGHTS)))
        return cls(net, config)

    def save(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        p = Path(path)
        save_file({k: v.contiguous() for k, v in self.net.state_dict().items()}, str(p / PERCEPTION_WEIGHTS))
        (p / PERCEPTION_CONFIG).write_text(json.dumps(self.config, indent=2))

    def standardise_state(self, state: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(((np.asarray(state, np.float32) - self._s_mean) / self._s_std).astype(np.float32))

    def words(self, texts: list[str]) -> torch.Tensor:
        """(N, W) the instructions' bag of words over the net's vocabulary ((N, 0) for a net that reads none)."""
        if not self.vocab:
            return torch.zeros(len(texts), 0)
        from lerobot_env_dynagrasp.modeling_dynagrasp_diffusion import bag_of_words

        return bag_of_words(list(texts), self.vocab)

    def __call__(self, views: torch.Tensor, state: np.ndarray, texts: list[str]) -> Percept:
        """(N, V, 3, H, W) uint8 views at any resolution + (N, 9) state + N instructions -> what is perceived."""
        n = views.shape[0]
        small = resize_uint8(views.flatten(0, 1), self.size).view(n, views.shape[1], 3, self.size, self.size)
        with torch.inference_mode():
            pos, placed, present = self.net.split(self.net(small, self.standardise_state(state), self.words(texts)))
        pos = pos.numpy() * self._std + self._mean  # (N, G, 4) metres
        if placed is None:  # format 1: one goal, never placed
            return Percept(pos, np.zeros(pos.shape[:2], bool), np.ones(pos.shape[:2], bool))
        return Percept(pos, placed.numpy() > 0, present.numpy() > 0)


@dataclass
class Percept:
    """What :class:`Perception` makes of N observations: per goal slot the object's and basket's x, y (N, G, 4)
    metres, whether the object is placed (N, G) and whether the instruction has that goal (N, G)."""

    pos: np.ndarray
    placed: np.ndarray
    present: np.ndarray

    def take(self, idx) -> Percept:
        return Percept(self.pos[idx], self.placed[idx], self.present[idx])


def task_state(now: np.ndarray, before: np.ndarray, lag: int) -> np.ndarray:
    """(..., 6) :data:`TASK_STATE_FIELDS` from the perceived positions (..., 4) at t and t - lag: x, y, the finite
    difference velocity over ``lag`` control steps, the basket's x, y."""
    v = (now[..., :2] - before[..., :2]) * CONTROL_HZ / lag
    return np.concatenate([now[..., :2], v, now[..., 2:]], axis=-1).astype(np.float32)


def perceived_task_state(seen: Percept, lag: int, held: np.ndarray | None = None) -> np.ndarray:
    """(B, 2, 6) the state policy's task state at t - lag and t from what is perceived at t - 2 lag, t - lag and t
    (``seen`` of shapes (B, 3, G, ...)): at each of the two, the goal chosen there (:func:`chosen_goals`), its
    position and basket, its velocity the finite difference of that goal's position over ``lag``; ``held`` (B, G, 2):
    the baskets held for the episode instead of those perceived at the frame."""
    b = np.arange(seen.pos.shape[0])
    out = []
    for j in (1, 2):
        k = chosen_goals(seen.placed[:, j], seen.present[:, j])  # (B,)
        now, before = seen.pos[b, j, k].copy(), seen.pos[b, j - 1, k]  # (B, 4)
        if held is not None:
            now[:, 2:] = held[b, k]
        out.append(task_state(now, before, lag))
    return np.stack(out, axis=1)


class PerceivedStateBase:
    """The ``perceived`` base (see the module docstring): :class:`Perception` at t - 2 lag, t - lag and t, the
    frozen state policy on what it perceives. Nothing privileged is read."""

    type = "perceived"
    needs_images = True

    def __init__(self, path: str | Path, device: str = "cpu", checked_hash: str | None = None):
        self.path = str(path)
        # first: a damaged checkpoint is refused before either part's weights are read (``checked_hash``: one resolve_policy
        # verified)
        checked_hash = checked_hash or verified_hash(path)
        self.perception = Perception.load(path)
        self.policy = LeRobotPolicy(path, device=device, checked_hash=checked_hash)
        lag = self.perception.lag
        if not self.policy.reads_target or self.policy.needs_images or self.policy.frame_offsets != (-lag, 0):
            raise ValueError(f"{path}: the state policy must read the state and the task state (no views) at t - {lag} "
                             f"and t; it reads offsets {self.policy.frame_offsets}, views {self.policy.needs_images}")
        self.frame_offsets = (-2 * lag, -lag, 0)
        self.hash = self.policy.hash  # over the whole directory: both parts
        #: "binary": the gripper column of every chunk rounded to 0 or 1 at 0.5, as the demonstrations' commands are
        #: (raw, a Diffusion policy's lie at 0.75-0.95 and leave the fingers half closed). Absent: raw.
        self.gripper = self.perception.config.get("gripper", "raw")
        if self.gripper not in ("raw", "binary"):
            raise ValueError(f"{path}/{PERCEPTION_CONFIG}: gripper {self.gripper!r}, expected 'raw' or 'binary'")
        #: "held": the state policy reads the median of the baskets perceived up to BASKET_HOLD_STEPS (module
        #: docstring). Absent: "per-frame", as checkpoints made before the field perceive it.
        self.basket = self.perception.config.get("basket", "per-frame")
        if self.basket not in BASKET_MODES:
            raise ValueError(f"{path}/{PERCEPTION_CONFIG}: basket {self.basket!r}, expected one of {BASKET_MODES}")
        #: the absolute control steps whose observations it reads besides its ``frame_offsets`` (the loop renders them)
        self.fixed_frames = BASKET_HOLD_FRAMES if self.basket == "held" else ()
        self._seen: dict[int, Percept] = {}  # evaluation: control step -> what is perceived there ((G, ...) arrays)
        self._state: dict[int, np.ndarray] = {}  # evaluation: control step -> robot state (9,)
        self._early: list[np.ndarray] = []  # evaluation: the baskets (G, 2) perceived at the steps BASKET_HOLD_FRAMES
        self._text = ""  # evaluation: the episode's instruction

    @classmethod
    def from_ref(cls, ref: PolicyRef, device: str = "cpu") -> PerceivedStateBase:
        return cls(ref.path, device=device, checked_hash=ref.hash)

    def chunks(self, target: np.ndarray, states: np.ndarray, tasks: list[str], seed: int | None = None,
               noise=None) -> np.ndarray:
        """(B, 2, 6) perceived task states and (B, 2, 9) robot states at t - lag, t -> (B, H, 7) chunks
        (``seed`` / ``noise``: as :meth:`LeRobotPolicy.chunk_batch`)."""
        batch = {OBS_STATE: torch.from_numpy(np.ascontiguousarray(states, np.float32)),  # (B, 2, 9)
                 OBS_TARGET: torch.from_numpy(np.ascontiguousarray(target, np.float32)), "task": list(tasks)}
        chunk = self.policy.chunk_batch(batch, seed=seed, noise=noise)  # (B, H, 7)
        if self.gripper == "binary":
            chunk[..., GRIPPER] = (chunk[..., GRIPPER] >= 0.5).astype(chunk.dtype)
        return chunk

    # ------------------------------------------------------------------------------------------- evaluation
    def fork(self) -> PerceivedStateBase:
        """Another episode's base on the same frozen parts: its own observations and generator state."""
        other = copy.copy(self)
        other.policy = self.policy.fork()
        other._seen, other._state, other._early, other._text = {}, {}, [], ""
        return other

    def reset(self, env, seed: int) -> None:
        self.policy.reset(env, seed)  # seeds the sampler's noise from the episode's seed
        self._seen, self._state, self._early = {}, {}, []
        self._text = env.instruction  # the episode's instruction, as a VLA is handed it

    def observe(self, step: int, obs: dict) -> None:
        """A rendered observation at control step ``step``: perceived once, kept while a later chunk reads it."""
        if step not in self._seen:
            views = torch.stack([torch.from_numpy(obs["pixels"][c]).permute(2, 0, 1) for c in CAMERAS])[None]
            state = np.asarray(obs["agent_pos"], np.float32)
            self._seen[step] = self.perception(views, state[None], [self._text]).take(0)
            self._state[step] = state
            if step in BASKET_HOLD_FRAMES:  # only these, however many others the loop renders
                self._early.append(self._seen[step].pos[:, 2:].copy())  # (G, 2)
        for s in [s for s in self._seen if s < step + self.frame_offsets[0]]:
            del self._seen[s], self._state[s]

    def _inputs(self, env, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        """(2, 6) perceived task states (the basket held where the checkpoint says) and (2, 9) robot states at
        t - lag and t."""
        t = int(env.steps)
        self.observe(t, obs)
        want = history_frames(t, self.frame_offsets)
        missing = [s for s in want if s not in self._seen]
        if missing:
            raise RuntimeError(f"perceived policy at {self.path} reads the observations of steps {want}; steps "
                               f"{missing} were not observed (the loop must render them and call observe)")
        seen = [self._seen[s] for s in want]
        stacked = Percept(*(np.stack([getattr(p, f) for p in seen])[None] for f in ("pos", "placed", "present")))
        held = None
        if self.basket == "held":
            if not self._early:
                raise RuntimeError(f"perceived policy at {self.path} holds the basket perceived at steps "
                                   f"{BASKET_HOLD_FRAMES}, but none was observed (the loop must observe step 0)")
            held = np.median(np.stack(self._early), axis=0)[None]  # (1, G, 2) over the observations so far
        target = perceived_task_state(stacked, self.perception.lag, held)[0]
        return target, np.stack([self._state[s] for s in want[1:]])

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.chunk_many([self], [env], [obs], [info])

    @staticmethod
    def chunk_many(bases: list[PerceivedStateBase], envs: list, obss: list[dict], infos: list[dict]) -> np.ndarray:
        """(B, H, 7): each episode's chunk (``bases`` forks of one checkpoint), the state policy run once for all
        with each episode's noise from its own generator state (as :meth:`LeRobotPolicy.chunk_many`)."""
        target, states = zip(*(b._inputs(e, o) for b, e, o in zip(bases, envs, obss, strict=True)), strict=True)
        first = bases[0]
        shape = first.policy.noise_shape()
        if shape is None:  # a sampler that draws inside: one episode at a time
            out = []
            for b, p, s, i in zip(bases, target, states, infos, strict=True):
                with b.policy._episode_rng():
                    out.append(b.chunks(p[None], s[None], [i["instruction"]]))
            return np.concatenate(out)
        draws = []
        for b in bases:
            with b.policy._episode_rng():
                draws.append(torch.randn((1, *shape)))
        return first.chunks(np.stack(target), np.stack(states), [i["instruction"] for i in infos],
                            noise=torch.cat(draws).to(first.policy.config.device))

    def advance(self, n: int) -> None:
        pass

    # ------------------------------------------------------------------------------------------- caching
    def cache_shards(self, refs: list, store, shards: list[int], *, batch_size: int, num_workers: int,
                     on_rows: Callable[[int], None]) -> Iterator[tuple[int, np.ndarray]]:
        """The recorded frames t - 2 lag, t - lag, t of every row through the code evaluation runs (the views back
        to uint8, resized as rendered ones are), seeded per batch as lerobot checkpoints are."""

        held = self.held_baskets(refs, store, shards, batch_size=batch_size) if self.basket == "held" else None

        def chunk_fn(batch: dict, seed: int) -> np.ndarray:
            views = torch.stack([batch[OBS_IMAGES[c]] for c in CAMERAS], dim=2)  # (B, 3 frames, V, 3, H, W) in [0, 1]
            b, t = views.shape[:2]
            u8 = (views * 255.0).round().clamp(0, 255).to(torch.uint8).flatten(0, 1)  # (B * 3, V, 3, H, W)
            states = batch[OBS_STATE].numpy()  # (B, 3, 9)
            texts = [x for x in batch["task"] for _ in range(t)]
            flat = self.perception(u8, states.reshape(b * t, -1), texts)
            seen = Percept(*(getattr(flat, f).reshape(b, t, *getattr(flat, f).shape[1:])
                             for f in ("pos", "placed", "present")))  # (B, 3, G, ...)
            hold = None
            if held is not None:  # a batch is the store rows seed, seed + 1, ... (iter_shard_chunks)
                hold = np.stack([np.median(held[int(d), int(ep)][: sum(f <= fr for f in BASKET_HOLD_FRAMES)], axis=0)
                                 for d, ep, fr in store.index(slice(seed, seed + b))])  # (B, G, 2)
            return self.chunks(perceived_task_state(seen, self.perception.lag, hold), states[:, 1:], batch["task"],
                               seed=seed)

        yield from iter_shard_chunks(refs, store, shards, self.frame_offsets, chunk_fn, batch_size=batch_size,
                                     num_workers=num_workers, on_rows=on_rows)

    def held_baskets(self, refs: list, store, shards: list[int], *, batch_size: int) -> dict:
        """``basket: "held"`` in caching: (dataset, episode) -> (n, G, 2) the baskets perceived at the recorded frames
        :data:`BASKET_HOLD_FRAMES` (those the episode has) of every episode with a row in ``shards``."""
        from dynagrasp_data.policies.lerobot import FrameSource

        index = np.concatenate([store.index(slice(*store.shard_rows(s))) for s in shards])
        last = {}
        for d, ep, fr in index:
            last[int(d), int(ep)] = max(last.get((int(d), int(ep)), 0), int(fr))
        rows = np.array([(d, ep, f) for (d, ep), n in sorted(last.items()) for f in BASKET_HOLD_FRAMES if f <= n],
                        np.int64).reshape(-1, 3)
        source = FrameSource(refs, rows)
        out: dict[tuple[int, int], list] = {}
        for lo in range(0, len(rows), batch_size):
            items = [source[i] for i in range(lo, min(lo + batch_size, len(rows)))]
            views = torch.stack([torch.stack([it[OBS_IMAGES[c]] for c in CAMERAS]) for it in items])  # (B, V, 3, H, W)
            u8 = (views * 255.0).round().clamp(0, 255).to(torch.uint8)
            states = torch.stack([it[OBS_STATE] for it in items]).numpy()  # (B, 9)
            pos = self.perception(u8, states, [it["task"] for it in items]).pos  # (B, G, 4)
            for (d, ep, _), p in zip(rows[lo: lo + len(items)], pos, strict=True):
                out.setdefault((int(d), int(ep)), []).append(p[:, 2:])
        return {k: np.stack(v) for k, v in out.items()}


POLICIES.add("perceived", PolicySpec(
    "perceived", "perception net (views + instruction -> each goal's object, basket, placed) + Diffusion state policy, "
    "both from scratch",
    PerceivedStateBase.from_ref, weights=True, fine_epochs=4.5, extra="diffusion",
    trainer="dynagrasp_data.cache.perceived:run_perceived_finetune",
    cost_knobs={"resize": "the perception net's input in px (default 96)",
                "perception_epochs": "the perception net's epochs (default 8 at the fine budget, 1 at coarse)",
                "inference_steps": "the state policy's DDIM denoising steps per chunk (default 20)"},
    note="trained by dynagrasp's own loop (cache/perceived.py), not lerobot-train",
))
