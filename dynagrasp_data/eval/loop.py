"""The closed loop of one evaluation episode: observe, chunk, (regenerate), execute, replan.

Timeline, with latency ``K`` and ``M`` executed actions per chunk (H = 10 actions per chunk)::

    step:    t          t+1  ...  t+K-1   t+K            ...  t+K+M-1   t+K+M
    obs o_t  --> base chunk A_b (H, 7) from o_t, [DynaWM: A = g(A_b, V_t, s_t)]
    action:  hold       hold ...  hold    A[0]           ...  A[M-1]    | replan from o_{t+K+M}

* The base policy sees only the current observation o_t (three 256 x 256 views, the 9-D state, the instruction).
* DynaWM sees the base chunk, V_t = L = 5 frames of the three views ending at o_t, ``frame_stride`` control steps
  apart (1, the last five, unless the checkpoint says otherwise; at the start of an episode, missing frames repeat
  the first one, as lerobot pads a history window at an episode's start) and the state s_t. Without DynaWM the base
  chunk is executed.
* DynaWM's gripper is executed as a decision (``gripper="hysteresis"``, the default): closed once the regenerated
  command reaches 0.6, open again once it falls to 0.4, otherwise the previous decision; the fingers never
  receive a half-closed command (``(1 - g) * 0.04`` m each would half-close them, which the base may read as a grasp).
  ``"raw"`` executes the regenerated value as it is. The base arm executes its policy's commands unchanged
  (``LoopConfig.base_gripper="raw"``, the paper's base) unless ``base_gripper="hysteresis"``: the same decision
  applied to the base's own chunk, the control that tells DynaWM's gain from the gripper decision's.
  ``"release"`` (either arm) is the decision plus: a chunk that starts closed and plans to open later within its H
  actions (a command at or below 0.4) opens from its first action. A chunk-predicting policy can defer its release
  at every replan when the opening sits past the M executed actions (measured on the ``perceived`` base: carried
  over the basket, chunk after chunk closes for 4 actions and opens from the 5th; docs/results.md).
* ``wait_history`` (``--wait-history``, off by default): DynaWM regenerates only once its frame history holds real
  frames, ``(L - 1) * frame_stride`` steps into the episode (12 for L = 5 at stride 3); the chunks planned before
  that run as the base made them (the gripper executed as DynaWM's arm executes it). Without it the first chunks
  are regenerated from the padded clip, which is the padding lerobot trains on, but a still clip of a moving target.
* Noise-start variants draw the flow's starting noise per ``sampling``: ``"episode"`` (default) one draw per episode
  reused at every replan, so consecutive chunks are consistent; ``"fresh"`` a new draw at every replan; ``"zero"``
  x0 = 0. Base-start variants (``residual``, ``direct-start``) draw nothing.
* ``K`` (``latency_steps``, default 0) models inference that takes K control steps: the arm *holds* meanwhile (zero
  deltas, so the controller keeps its target pose, and the last gripper command), then the chunk computed from
  o_t starts. The chunk is not shifted: its first action is executed first, K steps late.
* ``M`` (``n_action_steps``) defaults to 5 (half the chunk, replanning at 6 Hz). Why not the whole chunk: a target
  moving at up to 0.24 m/s travels 8 cm during a 10-step chunk but 4 cm during five; the second half of a chunk is
  the most extrapolated part and the part a rebound invalidates, and both arms pay the same price for replanning
  (they replan at the same steps), so M = 5 measures what the chunks contain rather than how stale they get.
  ``M = 10`` executes whole chunks.
* The episode ends on success (``terminated``) or at the task's step limit (``truncated``), mid-chunk if need be.
"""

from __future__ import annotations

import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynagrasp_data.eval.outcomes import OutcomeTracker
from dynagrasp_data.features import ACTION_DIM, CAMERAS, DEFAULT_N_ACTION_STEPS, HISTORY, HORIZON
from dynagrasp_data.model.dynawm import find_dynawm_dir
from dynagrasp_data.policies import checkpoint_hash, chunk_many, frame_offsets, reads_history

GRIPPER_MODES = ("hysteresis", "raw", "release")


@dataclass(frozen=True)
class LoopConfig:
    n_action_steps: int = DEFAULT_N_ACTION_STEPS  # M: chunk actions executed before replanning
    latency_steps: int = 0  # K: hold steps between an observation and the start of its chunk
    horizon: int = HORIZON
    history: int = HISTORY
    #: the base arm's gripper at execution: "raw" (its policy's commands, the paper's base) | "hysteresis" (the
    #: decision DynaWM's gripper gets, applied to the base chunk: a control, not the paper's base) | "release" (the
    #: decision, a planned release executed from the chunk's first action; see the module docstring)
    base_gripper: str = "raw"

    def __post_init__(self) -> None:
        if self.base_gripper not in GRIPPER_MODES:
            raise ValueError(f"base_gripper must be one of {GRIPPER_MODES}, got {self.base_gripper!r}")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps must be in [1, {self.horizon}] (the chunk's length), got {self.n_action_steps}")
        if self.latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {self.latency_steps}")


# ---------------------------------------------------------------------------------------------- frame history
class FrameHistory:
    """``length`` frames of every view, ``stride`` observations apart, the newest last; before the episode has
    produced them, the first frame is repeated."""

    def __init__(self, length: int = HISTORY, stride: int = 1):
        self.length, self.stride = length, stride
        self.window = (length - 1) * stride + 1
        self.frames: dict[str, deque] = {c: deque(maxlen=self.window) for c in CAMERAS}
        self.seen = 0  # observations of this episode so far

    def reset(self, obs: dict) -> None:
        for c in CAMERAS:
            self.frames[c].clear()
            self.frames[c].extend([obs["pixels"][c]] * self.window)
        self.seen = 1

    def push(self, obs: dict) -> None:
        for c in CAMERAS:
            self.frames[c].append(obs["pixels"][c])
        self.seen += 1

    @property
    def full(self) -> bool:
        """Whether every frame of the window is a real observation (none is the padding)."""
        return self.seen >= self.window

    def video(self) -> np.ndarray:
        """(1, K, L, 3, H, W) uint8, views in ``CAMERAS`` order, frames oldest to newest (the newest is o_t)."""
        clip = np.stack([np.stack(list(self.frames[c])[::self.stride]) for c in CAMERAS])  # (K, L, H, W, 3)
        return np.ascontiguousarray(clip.transpose(0, 1, 4, 2, 3))[None]  # (1, K, L, 3, H, W)


# ---------------------------------------------------------------------------------------------- DynaWM
@dataclass(frozen=True)
class DynaWMRef:
    """A resolved DynaWM checkpoint: where it is and what it is, read without loading the weights."""

    path: str
    hash: str
    variant: str
    size: str
    vision: bool
    name: str  # the run's name for a `dynagrasp train` checkpoint (<run>@<step>), else the directory's
    trained_on: dict | None = None  # the base policy of the chunk store it was trained on (name, ckpt, hash), if recorded
    flow_steps: int | None = None  # None: the checkpoint's own
    frame_stride: int = 1  # control steps between the history's frames (the checkpoint's)
    sampling: str = "episode"  # noise-start variants: "episode" | "fresh" | "zero" (see the module docstring)
    gripper: str = "hysteresis"  # "hysteresis" | "raw" | "release"
    wait_history: bool = False  # True: the base's chunks run until the frame history is real (module docstring)
    #: the loop it was trained for, from ``dynagrasp train``'s provenance (None: not recorded): latency K (its
    #: targets start K steps after the observation) and M (the executed actions of its closed-loop validation)
    trained_latency: int | None = None
    trained_n_action_steps: int | None = None

    def loop_mismatch(self, loop: LoopConfig) -> list[str]:
        """How ``loop`` differs from the loop this DynaWM was trained for (empty: it does not, or is not recorded)."""
        out = []
        if self.trained_latency is not None and self.trained_latency != loop.latency_steps:
            out.append(f"latency K: trained {self.trained_latency}, now {loop.latency_steps}")
        if self.trained_n_action_steps is not None and self.trained_n_action_steps != loop.n_action_steps:
            out.append(f"executed actions M: trained {self.trained_n_action_steps}, now {loop.n_action_steps}")
        return out

    @classmethod
    def resolve(cls, path: str | Path, flow_steps: int | None = None, sampling: str = "episode",
                gripper: str = "hysteresis", wait_history: bool = False) -> DynaWMRef:
        from dynagrasp_data.model.config import DynaWMConfig
        from dynagrasp_data.model.dynawm import CONFIG_FILE

        d = find_dynawm_dir(path)
        cfg = DynaWMConfig.from_dict(json.loads((d / CONFIG_FILE).read_text())["config"])
        if cfg.horizon != HORIZON or cfg.action_dim != ACTION_DIM:
            raise ValueError(f"DynaWM at {d} makes ({cfg.horizon}, {cfg.action_dim}) chunks; the loop needs "
                             f"({HORIZON}, {ACTION_DIM})")
        if cfg.variant_spec.vision and (cfg.video.num_views, cfg.video.num_frames) != (len(CAMERAS), HISTORY):
            raise ValueError(f"DynaWM at {d} expects {cfg.video.num_views} views x {cfg.video.num_frames} frames; "
                             f"the loop gives {len(CAMERAS)} x {HISTORY}")
        if flow_steps is not None and flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {flow_steps}")
        if sampling not in SAMPLING:
            raise ValueError(f"sampling must be one of {SAMPLING}, got {sampling!r}")
        if gripper not in GRIPPER_MODES:
            raise ValueError(f"gripper must be one of {GRIPPER_MODES}, got {gripper!r}")
        if wait_history and not cfg.variant_spec.vision:
            raise ValueError(f"--wait-history waits for DynaWM's frame history, but DynaWM at {d} ({cfg.variant}) "
                             "reads no video; drop --wait-history")
        real = d.resolve()
        name = f"{real.parent.parent.name}@{real.name}" if real.parent.name == "checkpoints" else real.name
        trained_on = latency = n_action = None
        prov = d / "provenance.json"  # written beside the weights by `dynagrasp train`
        if prov.is_file():
            record = json.loads(prov.read_text())
            policy = record.get("store_provenance", {}).get("policy")
            if policy:
                trained_on = {k: policy.get(k) for k in ("name", "ckpt", "hash")}
            loop = record.get("loop") or {}
            if "recipe" in record:  # a run's recipe: K recorded since latency-trained runs exist, 0 before
                latency = int(loop.get("latency_steps", record["recipe"].get("latency_steps", 0)))
            n_action = loop.get("n_action_steps")
        return cls(str(d), checkpoint_hash(d), cfg.variant, cfg.size, cfg.variant_spec.vision, name, trained_on,
                   flow_steps, cfg.video.frame_stride, sampling, gripper, bool(wait_history), latency, n_action)


SAMPLING = ("episode", "fresh", "zero")
GRIP_CLOSE, GRIP_OPEN = 0.6, 0.4  # hysteresis thresholds of the gripper decision


def decide_gripper(commands: np.ndarray, closed: bool, release: bool = False) -> np.ndarray:
    """Gripper commands (n,) -> decisions (n,) in {0, 1}: close at >= GRIP_CLOSE, open at <= GRIP_OPEN, else keep
    the previous decision (``closed`` before the first). ``release``: decisions that start closed and open later
    in the chunk open from the first (the chunk's planned release, executed now)."""
    out = np.empty(len(commands), np.float32)
    for k, g in enumerate(commands):
        closed = True if g >= GRIP_CLOSE else False if g <= GRIP_OPEN else closed
        out[k] = float(closed)
    if release and len(out) and out[0] == 1.0 and (out == 0.0).any():
        out[:] = 0.0
    return out


def execute_gripper(chunk: np.ndarray, mode: str, gripper: float) -> np.ndarray:
    """(1, H, 7) chunk -> the chunk its arm executes under gripper ``mode`` (:data:`GRIPPER_MODES`), the last
    executed command ``gripper`` deciding the hysteresis' start; "raw" returns ``chunk`` itself."""
    if mode == "raw":
        return chunk
    chunk = np.array(chunk, np.float32)  # the caller's array stays as it was
    chunk[0, :, 6] = decide_gripper(chunk[0, :, 6], closed=gripper >= 0.5, release=mode == "release")
    return chunk


class RegenState:
    """One episode's draws of DynaWM's flow noise: its generator, seeded from the episode's seed, and the noise of
    ``sampling="episode"`` / ``"zero"`` (None for ``"fresh"``, drawn at every replan)."""

    def __init__(self, generator, noise):
        self.generator, self.noise = generator, noise


class Regenerator:
    """DynaWM at evaluation time: frozen, one torch generator seeded per episode for the flow's starting noise.
    :meth:`regenerate_many` regenerates the chunks of several episodes in one forward pass, each with its own noise
    (:class:`RegenState`), so an episode's draws do not depend on the others beside it."""

    def __init__(self, ref: DynaWMRef, device: str = "cpu"):
        import torch

        from dynagrasp_data.model.dynawm import DynaWM

        self.ref = ref
        self.model = DynaWM.from_pretrained(ref.path, device=device).eval().requires_grad_(False)
        self.needs_images = ref.vision
        self.device = device
        self._torch = torch
        self._state: RegenState | None = None  # reset / regenerate: one episode at a time

    def new_state(self, seed: int) -> RegenState:
        """The flow-noise draws of the episode of ``seed``."""
        torch = self._torch
        generator = torch.Generator(device=self.device)
        generator.manual_seed(int(seed))
        cfg = self.model.config
        shape = (1, cfg.horizon, cfg.action_dim)
        noise = None  # "fresh": drawn at every replan
        if self.ref.sampling == "episode":
            noise = torch.randn(shape, generator=generator, device=self.device)
        elif self.ref.sampling == "zero":
            noise = torch.zeros(shape, device=self.device)
        return RegenState(generator, noise)

    def reset(self, seed: int) -> None:
        self._state = self.new_state(seed)

    def regenerate(self, base_chunk: np.ndarray, video: np.ndarray | None, state: np.ndarray) -> np.ndarray:
        """(1, H, 7) base chunk, (1, K, L, 3, H, W) uint8 video (None without vision), (9,) state -> (1, H, 7), for
        the episode of the last :meth:`reset`."""
        return self.regenerate_many([self._state], base_chunk, video, np.asarray(state, np.float32)[None])

    def regenerate_many(self, states: list[RegenState], base_chunks: np.ndarray, videos: np.ndarray | None,
                        robot: np.ndarray) -> np.ndarray:
        """(B, H, 7) base chunks, (B, K, L, 3, H, W) uint8 videos (None without vision), (B, 9) states -> (B, H, 7),
        episode ``i`` starting from its own noise (``states[i]``)."""
        torch = self._torch
        cfg = self.model.config
        if self.model.variant.start == "base":
            noise = None  # base-start variants draw nothing
        else:
            noise = torch.cat([s.noise if s.noise is not None else
                               torch.randn((1, cfg.horizon, cfg.action_dim), generator=s.generator, device=self.device)
                               for s in states])
        with torch.inference_mode():
            out = self.model.generate(
                torch.from_numpy(np.asarray(base_chunks, np.float32)).to(self.device),
                torch.from_numpy(videos).to(self.device) if videos is not None and self.needs_images else None,
                torch.from_numpy(np.asarray(robot, np.float32)).to(self.device),
                steps=self.ref.flow_steps,
                noise=noise,
            )
        return out.cpu().numpy().astype(np.float32)


# ---------------------------------------------------------------------------------------------- one episode
@dataclass
class EpisodeResult:
    task: str
    family: str
    seed: int
    success: bool
    steps: int
    target_speed: float  # the first target's drawn speed (m/s)
    chunks: int
    base_ms: float  # mean per chunk
    dynawm_ms: float | None  # mean per chunk DynaWM regenerated, None where it regenerated none
    dynawm_chunks: int  # the chunks DynaWM regenerated (all of them, unless it waited for its history)
    wall_s: float
    instruction: str
    actions: np.ndarray = field(repr=False)  # (steps, 7) float32, what was executed
    outcome: str = "success"  # how it ended (:mod:`dynagrasp_data.eval.outcomes`)
    goals_placed: int = 0


def planned_frames(offsets: tuple[int, ...], period: int, fixed: tuple[int, ...] = ()) -> Callable[[int], bool]:
    """Whether the observation at control step ``t`` is read by some chunk: chunks are planned at steps 0,
    ``period``, 2 ``period``, ... (each plan is ``latency_steps`` holds + ``n_action_steps`` actions) and each reads
    the observations at its step + ``offsets``, and the policy reads those of the steps ``fixed`` as well."""
    return lambda t: t in fixed or any((t - o) % period == 0 for o in offsets)


def hold(gripper: float) -> np.ndarray:
    a = np.zeros(ACTION_DIM, np.float32)
    a[6] = gripper
    return a


def next_plan(env, obs: dict, info: dict, base, cfg: LoopConfig, gripper: float,
              regenerator: Regenerator | None = None, history: FrameHistory | None = None
              ) -> tuple[list[np.ndarray], float, float | None]:
    """For a loop that steps itself (recovery collection): the actions to execute from observation ``obs`` until
    the next replan, as :class:`Episode` plans them for one episode (``regenerator`` reset for this episode). Returns
    them with the base's and DynaWM's seconds (None where DynaWM did not run)."""
    t0 = time.perf_counter()
    chunk = base.chunk(env, obs, info)  # (1, H, 7)
    base_s, dynawm_s = time.perf_counter() - t0, None
    if regenerator is not None:
        t0 = time.perf_counter()
        if not (regenerator.ref.wait_history and not (history is not None and history.full)):
            chunk = regenerator.regenerate(chunk, history.video() if history is not None else None, obs["agent_pos"])
            dynawm_s = time.perf_counter() - t0
        chunk = execute_gripper(np.array(chunk, np.float32), regenerator.ref.gripper, gripper)
    else:
        chunk = execute_gripper(chunk, cfg.base_gripper, gripper)
    plan = [hold(gripper)] * cfg.latency_steps + [np.asarray(a, np.float32) for a in chunk[0, : cfg.n_action_steps]]
    return plan, base_s, dynawm_s


class Episode:
    """One closed-loop episode of ``base`` (a :class:`~dynagrasp_data.policies.BasePolicy`), regenerated by DynaWM
    when ``regenerator`` is given, advanced one control step at a time: :func:`plan_chunks` gives it its next
    plan when :attr:`replans`, :meth:`step` executes one action of it. Several episodes step in lockstep
    (:func:`run_lockstep`), each with its own env and policy fork; one episode alone is :func:`run_episode`.
    ``env.render_images`` must be on where the base, DynaWM or ``on_frame`` (called with every observation and
    info, the first included) reads pixels."""

    def __init__(self, env, base, seed: int, cfg: LoopConfig = LoopConfig(), regenerator: Regenerator | None = None,
                 on_frame: Callable[[dict, dict], None] | None = None):
        self.t_start = time.perf_counter()
        self.env, self.base, self.seed, self.cfg, self.regenerator, self.on_frame = \
            env, base, int(seed), cfg, regenerator, on_frame
        self.obs, self.info = env.reset(seed=seed)
        base.reset(env, seed)
        self.observes = reads_history(base)
        if self.observes:
            base.observe(0, self.obs)
        self.history = self.regen_state = None
        if regenerator is not None:
            self.regen_state = regenerator.new_state(seed)
            if regenerator.needs_images:
                self.history = FrameHistory(cfg.history, regenerator.ref.frame_stride)
                self.history.reset(self.obs)
        if on_frame is not None:
            on_frame(self.obs, self.info)
        target = env.spec_task.targets[0]
        self.speed = float(self.info["episode"].objects[target].speed)
        self.outcome = OutcomeTracker()
        self.executed: list[np.ndarray] = []
        self.base_s: list[float] = []
        self.dynawm_s: list[float] = []
        self.gripper = 0.0
        self.done = False
        self.plan: list[np.ndarray] = []
        self.k = self.n_chunk = 0
        self.observe_s = 0.0  # the base's seconds on observations since its last chunk (counted in its next)
        # when only the base reads pixels (no DynaWM history, no video), the three views are rendered only for the
        # observations a chunk is planned from (and those the base reads besides): rendering (most of a control step
        # on CPU) does not touch the physics, so the episode is the same step for step
        self.sparse = env.render_images and self.history is None and on_frame is None
        self.wanted = planned_frames(frame_offsets(base), cfg.latency_steps + cfg.n_action_steps,
                                     tuple(getattr(base, "fixed_frames", ())))

    @property
    def replans(self) -> bool:
        return not self.done and self.k >= len(self.plan)

    @property
    def waits(self) -> bool:
        """Whether DynaWM lets the base's chunk run now (``wait_history`` and a history not yet real)."""
        r = self.regenerator
        return r is not None and r.ref.wait_history and not (self.history is not None and self.history.full)

    def take(self, chunk: np.ndarray, base_s: float, dynawm_s: float | None) -> None:
        """The chunk (H, 7) this episode executes from now (DynaWM's where it ran): K holds (the last gripper
        command) then its first M actions, its gripper executed as this arm executes it."""
        mode = self.regenerator.ref.gripper if self.regenerator is not None else self.cfg.base_gripper
        chunk = execute_gripper(np.asarray(chunk, np.float32)[None], mode, self.gripper)
        self.plan = [hold(self.gripper)] * self.cfg.latency_steps + \
            [np.asarray(a, np.float32) for a in chunk[0, : self.cfg.n_action_steps]]
        self.k = self.n_chunk = 0
        self.base_s.append(base_s + self.observe_s)
        self.observe_s = 0.0
        if dynawm_s is not None:
            self.dynawm_s.append(dynawm_s)

    def step(self) -> None:
        """Execute the next action of the plan."""
        env, a = self.env, self.plan[self.k]
        if self.sparse:
            env.render_images = self.wanted(env.steps + 1)  # a chunk is planned from (or reads) this observation
        self.obs, _, terminated, truncated, self.info = env.step(a)
        self.outcome.update(env, self.info)
        if self.observes and self.wanted(env.steps) and (env.render_images or not self.base.needs_images):
            t0 = time.perf_counter()  # only the observations a chunk reads: the same in both arms
            self.base.observe(env.steps, self.obs)
            self.observe_s += time.perf_counter() - t0
        self.executed.append(a)
        self.gripper = float(np.clip(a[6], 0.0, 1.0))
        self.n_chunk += self.k >= self.cfg.latency_steps
        self.k += 1
        if self.history is not None:
            self.history.push(self.obs)
        if self.on_frame is not None:
            self.on_frame(self.obs, self.info)
        self.done = bool(terminated or truncated)
        if self.done or self.k >= len(self.plan):
            self.base.advance(self.n_chunk)

    def close(self) -> None:
        if self.sparse:
            self.env.render_images = True

    def result(self) -> EpisodeResult:
        self.close()
        outcome, placed = self.outcome.result()
        return EpisodeResult(
            task=self.env.spec_task.name,
            family=self.env.spec_task.family,
            seed=self.seed,
            success=bool(self.info["success"]),
            steps=int(self.env.steps),
            target_speed=self.speed,
            chunks=len(self.base_s),
            base_ms=1e3 * float(np.mean(self.base_s)),
            dynawm_ms=1e3 * float(np.mean(self.dynawm_s)) if self.dynawm_s else None,
            dynawm_chunks=len(self.dynawm_s),
            wall_s=time.perf_counter() - self.t_start,
            instruction=self.info["instruction"],
            actions=np.stack(self.executed),
            outcome=outcome,
            goals_placed=placed,
        )


def plan_chunks(episodes: list[Episode]) -> None:
    """The next plan of every episode in ``episodes`` (all replanning now, their bases forks of one policy): the
    base policy once for all of them, then DynaWM once for those of its arm whose turn it is. A batched call's
    seconds are shared equally among its episodes."""
    t0 = time.perf_counter()
    chunks = chunk_many([e.base for e in episodes], [e.env for e in episodes], [e.obs for e in episodes],
                        [e.info for e in episodes])  # (B, H, 7)
    base_s = (time.perf_counter() - t0) / len(episodes)
    dyn_s: dict[int, float] = {}
    regen = [i for i, e in enumerate(episodes) if e.regenerator is not None and not e.waits]
    if regen:
        t0 = time.perf_counter()
        r = episodes[regen[0]].regenerator
        videos = [episodes[i].history.video() for i in regen] if r.needs_images else None
        out = r.regenerate_many([episodes[i].regen_state for i in regen], chunks[regen],
                                np.concatenate(videos) if videos else None,
                                np.stack([np.asarray(episodes[i].obs["agent_pos"], np.float32) for i in regen]))
        chunks = np.array(chunks, np.float32)  # the base's array left as it returned it
        chunks[regen] = out
        share = (time.perf_counter() - t0) / len(regen)
        dyn_s = {i: share for i in regen}
    for i, e in enumerate(episodes):
        e.take(chunks[i], base_s, dyn_s.get(i))


def run_lockstep(next_episode: Callable[[bool], Episode | None], slots: int,
                 done: Callable[[Episode, EpisodeResult], None]) -> None:
    """Up to ``slots`` episodes in lockstep: every control step the episodes that replan get their plans in one batch
    (:func:`plan_chunks`) and each executes one action; ``done(episode, result)`` as each ends. A free slot asks
    ``next_episode(idle)`` for the next episode: None means none now, and the end once ``idle`` (no episode running).
    An episode's actions do not depend on the others beside it (each has its own env, policy fork and generators), up
    to the floating point of a batched forward pass."""
    running: list[Episode] = []
    try:
        while True:
            while len(running) < slots:
                ep = next_episode(not running)
                if ep is None:
                    break
                running.append(ep)
            if not running:
                return
            need = [e for e in running if e.replans]
            if need:
                plan_chunks(need)
            for e in running:
                e.step()
            for e in [e for e in running if e.done]:
                running.remove(e)
                done(e, e.result())
    finally:
        for e in running:
            e.close()


def run_episode(env, base, seed: int, cfg: LoopConfig = LoopConfig(), regenerator: Regenerator | None = None,
                on_frame: Callable[[dict, dict], None] | None = None) -> EpisodeResult:
    """One closed-loop episode of ``base``, regenerated by DynaWM when ``regenerator`` is given (:class:`Episode`;
    the same code as episodes run side by side, one slot)."""
    out: list[EpisodeResult] = []
    first = [Episode(env, base, seed, cfg, regenerator, on_frame)]
    run_lockstep(lambda idle: first.pop() if first else None, 1, lambda e, r: out.append(r))
    return out[0]
