"""Frozen lerobot checkpoints as base policies: SmolVLA, X-VLA, pi0, pi0.5 (the paper's VLAs), ACT and Diffusion
Policy (trainable from scratch on a CPU).

:class:`LeRobotPolicy` wraps any lerobot policy checkpoint: lerobot's own pre-processor (normalisation,
tokenisation of the instruction, device), ``predict_action_chunk`` and post-processor (un-normalisation).
Its input is a lerobot batch — ``observation.images.<cam>`` float (B, 3, H, W) in [0, 1], ``observation.state``
(B, 9), ``task`` list[str] — exactly what a ``LeRobotDataset`` frame holds; caching feeds it the recorded frames
(:class:`FrameSource`), evaluation the live observation (:func:`lerobot_batch`), both through :meth:`chunk_batch`.

=========  ===========================  =====================  ===============================================
name       lerobot type                 published base         fine-tune budget (paper): fine / coarse epochs
=========  ===========================  =====================  ===============================================
smolvla    ``smolvla``                  lerobot/smolvla_base   4-5 / 0.5
xvla       ``xvla``                     lerobot/xvla-base      4-5 / 0.5
pi0        ``pi0``                      lerobot/pi0_base       2-3 / 0.5
pi05       ``pi05``                     lerobot/pi05_base      2-3 / 0.5
act        ``act`` (from scratch)       -                      4-5 / 0.5   (trainable on a CPU)
diffusion  ``diffusion`` (from scratch) -                      4-5 / 0.5   (trainable on a CPU)
=========  ===========================  =====================  ===============================================

``diffusion`` trained with an observation history (``finetune-base --obs-steps/--obs-stride``) is the plugin's
``dynagrasp_diffusion`` type (:mod:`lerobot_env_dynagrasp.configuration_dynagrasp_diffusion`).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from dynagrasp_data.datasets import DatasetRef, repo_id
from dynagrasp_data.features import CAMERAS, HORIZON, OBS_IMAGES, OBS_STATE, OBS_TARGET
from dynagrasp_data.policies.base import POLICIES, PolicyRef, PolicySpec, check_chunk, verified_hash
from dynagrasp_data.sim.success import current_goals, in_basket
from dynagrasp_data.stores.targets import target_fields


def lerobot_batch(obs: dict | list[dict], instruction: str, images: bool = True) -> dict:
    """The lerobot batch of one env observation: ``observation.images.<cam>`` float (1, 3, H, W) in [0, 1] (unless
    ``images`` is off), ``observation.state`` (1, 9) float32, ``observation.environment_state`` (1, 6) where the
    observation holds the task state (``obs["target"]``: :func:`with_target`), ``task`` [instruction] — what a
    ``LeRobotDataset`` frame holds. A list of observations (a policy's history, oldest first) stacks them:
    (1, T, 3, H, W), (1, T, 9) and (1, T, 6)."""
    import torch

    if isinstance(obs, list):
        one = [lerobot_batch(o, instruction, images) for o in obs]
        batch = {k: torch.stack([b[k][0] for b in one])[None] for k in one[0] if k != "task"}
        batch["task"] = [instruction]
        return batch
    batch = {}
    if images:
        batch = {OBS_IMAGES[c]: torch.from_numpy(obs["pixels"][c]).permute(2, 0, 1)[None].float() / 255.0
                 for c in CAMERAS}
    batch[OBS_STATE] = torch.from_numpy(np.asarray(obs["agent_pos"], np.float32))[None]
    if "target" in obs:
        batch[OBS_TARGET] = torch.from_numpy(np.asarray(obs["target"], np.float32))[None]
    batch["task"] = [instruction]
    return batch


#: the privileged task state a checkpoint trained on ``observation.environment_state`` reads: the target's x, y (m)
#: and vx, vy (m/s) (``cache-targets``' fields) and the centre x, y (m) of the basket it goes to (0, 0 in a lift task)
TASK_STATE_FIELDS = ("x", "y", "vx", "vy", "basket_x", "basket_y")


def with_target(obs: dict, env) -> dict:
    """``obs`` with ``"target"``: (6,) :data:`TASK_STATE_FIELDS` now (privileged, from the simulator) of the goal
    being worked on: the first whose object is not placed (:func:`~dynagrasp_data.sim.success.current_goals`, as the
    target store labels the training frames); a lift task's target with basket (0, 0)."""
    task = env.spec_task
    rule = task.success
    if rule.kind != "place":
        obj, basket = task.targets[0], np.zeros(2, np.float32)
    else:
        placed = [in_basket(env.model, env.data, env.ids, task, g.obj, g.basket) for g in rule.goals]
        goal = rule.goals[int(current_goals(np.array([placed]), len(rule.goals))[0])]
        obj, basket = goal.obj, env.data.xpos[env.ids.basket_bodies[goal.basket]][:2].astype(np.float32)
    return {**obs, "target": np.concatenate([target_fields(env.object_states()[obj]), basket])}


def history_frames(frame: int, offsets: tuple[int, ...]) -> list[int]:
    """The frames a policy with observation ``offsets`` (non-positive, oldest first) reads at ``frame``: before the
    episode's first frame, the first (as lerobot's dataset clamps its delta indices to the episode)."""
    return [max(0, frame + o) for o in offsets]


class FrameSource:
    """Map-style dataset: store row (dataset, episode, frame) -> the lerobot batch item a deployed policy would see
    at that frame: its views (3, H, W) and state (9,), or with observation ``offsets`` other than (0,) the frames
    of its history stacked, (T, 3, H, W) and (T, 9) (:func:`history_frames`)."""

    def __init__(self, refs: list[DatasetRef], index: np.ndarray, offsets: tuple[int, ...] = (0,)):
        self.refs, self.index, self.offsets = refs, index, tuple(offsets)
        self._datasets = None  # opened lazily, once per process (decoders do not survive a fork)

    def _open(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._datasets = [LeRobotDataset(repo_id(r.name), root=r.root) for r in self.refs]
        self._starts = [np.concatenate([[0], np.cumsum(r.episode_lengths)]) for r in self.refs]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        if self._datasets is None:
            self._open()
        d, ep, fr = (int(x) for x in self.index[i])
        start = int(self._starts[d][ep])
        if self.offsets == (0,):
            item = self._datasets[d][start + fr]
            out = {OBS_IMAGES[c]: item[OBS_IMAGES[c]] for c in CAMERAS}
            out[OBS_STATE] = item[OBS_STATE]
        else:
            import torch

            items = [self._datasets[d][start + f] for f in history_frames(fr, self.offsets)]
            item = items[-1]
            out = {k: torch.stack([it[k] for it in items]) for k in (*(OBS_IMAGES[c] for c in CAMERAS), OBS_STATE)}
        out["task"] = item["task"]
        return out


class LeRobotPolicy:
    """A frozen lerobot checkpoint (eval mode, no gradients), for caching and for evaluation.

    Sampling policies (Diffusion, the flow-matching VLAs) draw their noise from torch's global generator: caching
    seeds it per batch (the batch's first row), evaluation per episode (``reset``), so a chunk is a function of
    (checkpoint, frame, seed). In evaluation each episode keeps its own generator state (restored around its draws),
    so episodes run side by side (:meth:`chunk_many`, one policy :meth:`fork` per episode) draw what each would draw
    alone. :meth:`chunk_many` runs one forward pass for all of them where the type's noise can be handed in
    (:data:`BATCHED_NOISE`: Diffusion with DDIM, SmolVLA) or it draws none (ACT), else one pass per episode.

    A checkpoint with an observation history (``n_obs_steps`` > 1: ``dynagrasp_diffusion``'s frames ``obs_stride``
    steps apart, or lerobot Diffusion's consecutive ones) reads the frames at ``frame_offsets``: caching stacks them
    from the recording (:class:`FrameSource`), evaluation from the rendered observations the loop hands to
    :meth:`observe`.

    A checkpoint trained on the task state (``observation.environment_state``: the target's position and velocity
    and its basket's position, :data:`TASK_STATE_FIELDS`; privileged: the state policy of the ``perceived`` base,
    :mod:`dynagrasp_data.cache.perceived`) is fed it from the simulator in evaluation; one without image features
    renders nothing (``needs_images`` False). Neither can be cached from the recordings, which hold no task state
    (the ``perceived`` base, :mod:`.perceived`, feeds the same policy a state perceived from the views instead)."""

    #: lerobot types whose offline ``predict_action_chunk`` takes a stacked history (B, T, ...)
    HISTORY_TYPES = ("diffusion", "dynagrasp_diffusion")
    #: lerobot types whose inference draws no random numbers: any batch of episodes is one forward pass
    DETERMINISTIC = ("act",)

    def __init__(self, path: str | Path, device: str = "cpu", horizon: int = HORIZON, checked_hash: str | None = None):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()  # as lerobot's own scripts do: the plugin's types (dynagrasp_diffusion)
        self.path = str(path)
        # first: a damaged checkpoint is refused before its weights are read (``checked_hash``: one resolve_policy verified)
        self.hash = checked_hash or verified_hash(self.path)
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = device
        self.config = cfg
        self.type = cfg.type
        n_obs = getattr(cfg, "n_obs_steps", 1)
        if n_obs != 1 and cfg.type not in self.HISTORY_TYPES:
            raise ValueError(f"{self.path}: a {cfg.type} checkpoint with n_obs_steps={n_obs}; dynagrasp feeds an "
                             f"observation history only to {', '.join(self.HISTORY_TYPES)} (retrain with one)")
        #: (T,) control-step offsets of the observations a chunk reads, oldest first; (0,): the current one only
        self.frame_offsets = tuple(int(o) for o in cfg.observation_delta_indices) if n_obs != 1 else (0,)
        self._frames: dict[int, dict] = {}  # evaluation: control step -> rendered observation (the history)
        self.needs_images = bool(cfg.image_features)
        self.reads_target = cfg.env_state_feature is not None
        self._env = None  # evaluation: the episode's env (a policy that reads the target's state reads it there)
        self._rng = None  # evaluation: the episode's state of torch's global generator (set by reset)
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.policy.eval()
        self.policy.requires_grad_(False)
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=self.path)
        self.horizon = horizon
        self._torch = torch

    @classmethod
    def from_ref(cls, ref: PolicyRef, device: str = "cpu") -> LeRobotPolicy:
        return cls(ref.path, device=device, checked_hash=ref.hash)

    # ------------------------------------------------------------------------------------------- one batch
    def chunk_batch(self, batch: dict, seed: int | None = None, noise=None) -> np.ndarray:
        """(B, H, 7) float32 chunks for a lerobot batch; raises ChunkShapeError on a wrong shape or NaN.
        ``seed`` (if given) seeds torch's global generator first; ``noise`` (B, *:meth:`noise_shape`) is where the
        sampling starts (types of :data:`BATCHED_NOISE` only)."""
        if seed is not None:
            self._torch.manual_seed(seed)
        kwargs = {} if noise is None else {"noise": noise}
        with self._torch.inference_mode():
            self.policy.reset()
            b = self.pre(dict(batch))
            if self.type in self.HISTORY_TYPES and b["observation.state"].ndim == 2:
                # lerobot's offline predict_action_chunk adds the observation-step axis to the images, not to the
                # state it then reads n_obs_steps from: (B, 9) -> (B, 1, 9)
                b["observation.state"] = b["observation.state"].unsqueeze(1)
            actions = self.policy.predict_action_chunk(b, **kwargs)
            actions = self.post(actions)
        return check_chunk(actions, self.horizon, f"{self.type} policy at {self.path}")

    # ------------------------------------------------------------------------------------------- evaluation
    def fork(self) -> LeRobotPolicy:
        """Another episode's policy on the same frozen weights: its own history, env and generator state."""
        other = copy.copy(self)
        other._frames, other._env, other._rng = {}, None, None
        return other

    def _rng_state(self):
        torch = self._torch
        cuda = torch.cuda.get_rng_state_all() if str(self.config.device).startswith("cuda") else None
        return torch.get_rng_state(), cuda

    def _set_rng_state(self, state) -> None:
        cpu, cuda = state
        self._torch.set_rng_state(cpu)
        if cuda is not None:
            self._torch.cuda.set_rng_state_all(cuda)

    def reset(self, env, seed: int) -> None:
        self._torch.manual_seed(seed)  # every device's generator
        self._rng = self._rng_state()  # the episode's generator states (restored around its draws)
        self._frames = {}
        self._env = env

    @contextlib.contextmanager
    def _episode_rng(self):
        """Torch's global generator in this episode's state while inside; the state it left is kept for the next."""
        if self._rng is None:
            yield
            return
        outer = self._rng_state()
        self._set_rng_state(self._rng)
        try:
            yield
        finally:
            self._rng = self._rng_state()
            self._set_rng_state(outer)

    def noise_shape(self) -> tuple[int, int] | None:
        """(steps, dims) of the noise one chunk's sampling starts from where it can be handed in (:data:`BATCHED_NOISE`),
        else None."""
        shape = BATCHED_NOISE.get(self.type)
        if shape is None or (self.type in self.HISTORY_TYPES and self.config.noise_scheduler_type != "DDIM"):
            return None  # DDPM also draws at every denoising step, from the global generator
        return shape(self.config)

    def _live_batch(self, env, obs: dict, info: dict) -> dict:
        """The lerobot batch (batch size 1) of the live observation, with this episode's history where it reads one."""
        if self.frame_offsets == (0,):
            obs = with_target(obs, env) if self.reads_target else obs
            return lerobot_batch(obs, info["instruction"], self.needs_images)
        t = int(env.steps)
        self.observe(t, obs)
        want = history_frames(t, self.frame_offsets)
        missing = [s for s in want if s not in self._frames]
        if missing:
            raise RuntimeError(f"{self.type} policy at {self.path} reads the observations of steps {want}; steps "
                               f"{missing} were not observed (the loop must render them and call observe)")
        return lerobot_batch([self._frames[s] for s in want], info["instruction"], self.needs_images)

    def observe(self, step: int, obs: dict) -> None:
        """A rendered observation at control step ``step`` (the reset's is 0); only the frames a later chunk reads
        are kept. The loop calls it for policies whose ``frame_offsets`` reach back (:func:`reads_history`)."""
        self._frames[step] = with_target(obs, self._env) if self.reads_target else obs
        for s in [s for s in self._frames if s < step + self.frame_offsets[0]]:
            del self._frames[s]

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.chunk_many([self], [env], [obs], [info])

    @staticmethod
    def chunk_many(policies: list[LeRobotPolicy], envs: list, obss: list[dict], infos: list[dict]) -> np.ndarray:
        """(B, H, 7): the chunk of each episode (``policies`` forks of one checkpoint, one per episode), in one
        forward pass where the noise can be handed in or none is drawn, else one pass per episode; each episode's
        noise comes from its own generator state either way."""
        torch = policies[0]._torch
        batches = [p._live_batch(e, o, i) for p, e, o, i in zip(policies, envs, obss, infos, strict=True)]
        first = policies[0]
        shape = first.noise_shape()
        if len(policies) > 1 and shape is None and first.type not in first.DETERMINISTIC:
            out = []
            for p, b in zip(policies, batches, strict=True):
                with p._episode_rng():
                    out.append(p.chunk_batch(b))
            return np.concatenate(out)
        noise = None
        if shape is not None:
            draws = []
            for p in policies:
                with p._episode_rng():
                    draws.append(torch.randn((1, *shape)))
            noise = torch.cat(draws).to(first.config.device)
        batch = {k: torch.cat([b[k] for b in batches]) for k in batches[0] if k != "task"}
        batch["task"] = [t for b in batches for t in b["task"]]
        if noise is None:
            with first._episode_rng():  # deterministic types draw nothing; one episode's state, should one draw
                return first.chunk_batch(batch)
        return first.chunk_batch(batch, noise=noise)

    def advance(self, n: int) -> None:
        pass

    # ------------------------------------------------------------------------------------------- caching
    def cache_shards(self, refs: list[DatasetRef], store, shards: list[int], *, batch_size: int, num_workers: int,
                     on_rows: Callable[[int], None]) -> Iterator[tuple[int, np.ndarray]]:
        """The recorded frames of ``shards`` through :meth:`chunk_batch` with one loader (decoding overlaps compute
        when ``num_workers`` > 0); each shard is yielded as soon as its last row is done."""
        if self.reads_target:
            raise ValueError(f"{self.type} policy at {self.path} reads the target's state (observation."
                             "environment_state), which the recordings do not hold: it can be evaluated, not cached")
        yield from iter_shard_chunks(refs, store, shards, self.frame_offsets, self.chunk_batch, batch_size=batch_size,
                                     num_workers=num_workers, on_rows=on_rows)


def iter_shard_chunks(refs: list[DatasetRef], store, shards: list[int], offsets: tuple[int, ...],
                      chunk_fn: Callable[[dict, int], np.ndarray], *, batch_size: int, num_workers: int,
                      on_rows: Callable[[int], None]) -> Iterator[tuple[int, np.ndarray]]:
    """(shard, its chunks (rows, H, 7)) for each of ``shards``: the recorded frames at ``offsets`` of every row
    (:class:`FrameSource`) through ``chunk_fn(batch, seed)`` with one loader (decoding overlaps compute when
    ``num_workers`` > 0); each shard is yielded as soon as its last row is done."""
    import torch

    spans = [store.shard_rows(s) for s in shards]
    if not spans:
        return
    index = np.concatenate([store.index(slice(lo, hi)) for lo, hi in spans])
    # batches never cross a shard boundary: each starts at its shard's start + k * batch_size whichever shards are
    # pending, so the seed below (the batch's first row) is the same in a clean, a resumed and a multi-rank run
    batches, pos = [], 0
    for lo, hi in spans:
        batches += [list(range(pos + a, pos + min(a + batch_size, hi - lo))) for a in range(0, hi - lo, batch_size)]
        pos += hi - lo
    loader = torch.utils.data.DataLoader(
        FrameSource(refs, index, offsets), batch_sampler=batches, num_workers=num_workers,
        multiprocessing_context="spawn" if num_workers else None,
    )
    rows = np.concatenate([np.arange(lo, hi) for lo, hi in spans])
    pending: list[np.ndarray] = []
    have = k = offset = 0
    for batch in loader:
        # seeded by the batch's first row (see above): a resumed or multi-rank run draws a single run's noise
        chunks = chunk_fn(batch, int(rows[offset]))
        offset += len(chunks)
        pending.append(chunks)
        have += len(chunks)
        on_rows(len(chunks))
        while k < len(shards) and have >= spans[k][1] - spans[k][0]:
            done = np.concatenate(pending)
            n = spans[k][1] - spans[k][0]
            yield shards[k], done[:n]
            pending, have, k = [done[n:]], have - n, k + 1


#: lerobot type -> (steps, dims) of the noise its sampling starts from, for types whose ``predict_action_chunk`` takes
#: it (``noise=``): Diffusion's (horizon, action dims) (with DDIM, which draws nothing else), SmolVLA's (chunk size,
#: padded action dims). pi0, pi0.5 and X-VLA draw inside; they run one forward pass per episode.
BATCHED_NOISE: dict[str, Callable] = {
    "diffusion": lambda c: (c.horizon, c.output_features["action"].shape[0]),
    "dynagrasp_diffusion": lambda c: (c.horizon, c.output_features["action"].shape[0]),
    "smolvla": lambda c: (c.chunk_size, c.max_action_dim),
}


# ---------------------------------------------------------------------------------------------- the registry
#: lerobot-train flags that make every policy emit H = 10 x 7 chunks from one observation.
_CHUNK10 = ("--policy.chunk_size=10", "--policy.n_action_steps=10")
#: The knobs that decide a from-scratch policy's CPU cost: FinetuneConfig field -> the lerobot-train flag it becomes.
#: They land in the checkpoint's config.json (the policy resizes its own inputs and samples as it was told), so
#: caching and evaluation feed every checkpoint the same 256 px frames and the policy sees what it was trained on.
#: Diffusion trained with DDPM samples with 100 denoising steps by default; DDIM with 10, on the same trained weights
#: (both schedulers noise the training samples alike), is several times cheaper a chunk (docs/results.md).
_DIFFUSION_KNOBS = {"resize": "--policy.resize_shape=[{v},{v}]", "down_dims": "--policy.down_dims=[{v}]",
                    "sampler": "--policy.noise_scheduler_type={v}", "inference_steps": "--policy.num_inference_steps={v}",
                    "obs_steps": "--policy.n_obs_steps={v}", "obs_stride": "--policy.obs_stride={v}"}

for _spec in (
    PolicySpec("smolvla", "SmolVLA (lerobot/smolvla_base fine-tuned)", LeRobotPolicy.from_ref, weights=True,
               lerobot_type="smolvla", base_checkpoint="lerobot/smolvla_base", fine_epochs=4.5, extra="smolvla",
               train_flags=_CHUNK10),
    PolicySpec("xvla", "X-VLA (lerobot/xvla-base fine-tuned)", LeRobotPolicy.from_ref, weights=True, lerobot_type="xvla",
               base_checkpoint="lerobot/xvla-base", fine_epochs=4.5, extra="xvla",
               train_flags=(*_CHUNK10, "--policy.action_mode=auto"),
               note="X-VLA's default action head is 20-D (ee6d); fine-tune with --policy.action_mode=auto"),
    PolicySpec("pi0", "pi0 (lerobot/pi0_base fine-tuned)", LeRobotPolicy.from_ref, weights=True, lerobot_type="pi0",
               base_checkpoint="lerobot/pi0_base", fine_epochs=2.5, extra="pi", train_flags=_CHUNK10),
    PolicySpec("pi05", "pi0.5 (lerobot/pi05_base fine-tuned)", LeRobotPolicy.from_ref, weights=True, lerobot_type="pi05",
               base_checkpoint="lerobot/pi05_base", fine_epochs=2.5, extra="pi", train_flags=_CHUNK10),
    PolicySpec("act", "ACT trained from scratch", LeRobotPolicy.from_ref, weights=True, lerobot_type="act",
               fine_epochs=4.5, train_flags=_CHUNK10),
    PolicySpec("diffusion", "Diffusion Policy trained from scratch", LeRobotPolicy.from_ref, weights=True,
               lerobot_type="diffusion", fine_epochs=4.5, extra="diffusion",
               train_flags=("--policy.n_obs_steps=1", "--policy.horizon=16", "--policy.n_action_steps=10",
                            "--policy.drop_n_last_frames=6"),
               cost_knobs=_DIFFUSION_KNOBS, history_type="dynagrasp_diffusion"),
):
    POLICIES.add(_spec.name, _spec)
