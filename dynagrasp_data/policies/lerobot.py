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
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from dynagrasp_data.datasets import DatasetRef, repo_id
from dynagrasp_data.features import CAMERAS, HORIZON, OBS_IMAGES, OBS_STATE
from dynagrasp_data.policies.base import POLICIES, PolicyRef, PolicySpec, check_chunk, checkpoint_hash


def lerobot_batch(obs: dict, instruction: str) -> dict:
    """The lerobot batch of one env observation: ``observation.images.<cam>`` float (1, 3, H, W) in [0, 1],
    ``observation.state`` (1, 9) float32, ``task`` [instruction] — what a ``LeRobotDataset`` frame holds."""
    import torch

    batch = {OBS_IMAGES[c]: torch.from_numpy(obs["pixels"][c]).permute(2, 0, 1)[None].float() / 255.0 for c in CAMERAS}
    batch[OBS_STATE] = torch.from_numpy(np.asarray(obs["agent_pos"], np.float32))[None]
    batch["task"] = [instruction]
    return batch


class FrameSource:
    """Map-style dataset: store row (dataset, episode, frame) -> the lerobot batch item a deployed policy would see
    at that frame."""

    def __init__(self, refs: list[DatasetRef], index: np.ndarray):
        self.refs, self.index = refs, index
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
        item = self._datasets[d][int(self._starts[d][ep] + fr)]
        out = {OBS_IMAGES[c]: item[OBS_IMAGES[c]] for c in CAMERAS}
        out[OBS_STATE] = item[OBS_STATE]
        out["task"] = item["task"]
        return out


class LeRobotPolicy:
    """A frozen lerobot checkpoint (eval mode, no gradients), for caching and for evaluation.

    Sampling policies (Diffusion, the flow-matching VLAs) draw their noise from torch's global generator: caching
    seeds it per batch (the batch's first row), evaluation per episode (``reset``), so a chunk is a function of
    (checkpoint, frame, seed)."""

    needs_images = True

    def __init__(self, path: str | Path, device: str = "cpu", horizon: int = HORIZON):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.path = str(path)
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = device
        self.config = cfg
        self.type = cfg.type
        if getattr(cfg, "n_obs_steps", 1) != 1:
            raise ValueError(f"{self.path}: a {cfg.type} checkpoint with n_obs_steps={cfg.n_obs_steps}; dynagrasp feeds "
                             "one observation per chunk (finetune-base trains with --policy.n_obs_steps=1)")
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.policy.eval()
        self.policy.requires_grad_(False)
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=self.path)
        self.hash = checkpoint_hash(self.path)
        self.horizon = horizon
        self._torch = torch

    @classmethod
    def from_ref(cls, ref: PolicyRef, device: str = "cpu") -> LeRobotPolicy:
        return cls(ref.path, device=device)

    # ------------------------------------------------------------------------------------------- one batch
    def chunk_batch(self, batch: dict, seed: int | None = None) -> np.ndarray:
        """(B, H, 7) float32 chunks for a lerobot batch; raises ChunkShapeError on a wrong shape or NaN.
        ``seed`` (if given) seeds torch's global generator first."""
        if seed is not None:
            self._torch.manual_seed(seed)
        with self._torch.inference_mode():
            self.policy.reset()
            b = self.pre(dict(batch))
            if self.type == "diffusion" and b["observation.state"].ndim == 2:
                # lerobot's offline predict_action_chunk adds the observation-step axis to the images, not to the
                # state it then reads n_obs_steps from: (B, 9) -> (B, 1, 9)
                b["observation.state"] = b["observation.state"].unsqueeze(1)
            actions = self.policy.predict_action_chunk(b)
            actions = self.post(actions)
        return check_chunk(actions, self.horizon, f"{self.type} policy at {self.path}")

    # ------------------------------------------------------------------------------------------- evaluation
    def reset(self, env, seed: int) -> None:
        self._torch.manual_seed(seed)

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self.chunk_batch(lerobot_batch(obs, info["instruction"]))

    def advance(self, n: int) -> None:
        pass

    # ------------------------------------------------------------------------------------------- caching
    def cache_shards(self, refs: list[DatasetRef], store, shards: list[int], *, batch_size: int, num_workers: int,
                     on_rows: Callable[[int], None]) -> Iterator[tuple[int, np.ndarray]]:
        """The recorded frames of ``shards`` through :meth:`chunk_batch` with one loader (decoding overlaps compute
        when ``num_workers`` > 0); each shard is yielded as soon as its last row is done."""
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
            FrameSource(refs, index), batch_sampler=batches, num_workers=num_workers,
            multiprocessing_context="spawn" if num_workers else None,
        )
        rows = np.concatenate([np.arange(lo, hi) for lo, hi in spans])
        pending: list[np.ndarray] = []
        have = k = offset = 0
        for batch in loader:
            # seeded by the batch's first row (see above): a resumed or multi-rank run draws a single run's noise
            chunks = self.chunk_batch(batch, seed=int(rows[offset]))
            offset += len(chunks)
            pending.append(chunks)
            have += len(chunks)
            on_rows(len(chunks))
            while k < len(shards) and have >= spans[k][1] - spans[k][0]:
                done = np.concatenate(pending)
                n = spans[k][1] - spans[k][0]
                yield shards[k], done[:n]
                pending, have, k = [done[n:]], have - n, k + 1


# ---------------------------------------------------------------------------------------------- the registry
#: lerobot-train flags that make every policy emit H = 10 x 7 chunks from one observation.
_CHUNK10 = ("--policy.chunk_size=10", "--policy.n_action_steps=10")
#: The knobs that decide a from-scratch policy's CPU cost: FinetuneConfig field -> the lerobot-train flag it becomes.
#: They land in the checkpoint's config.json (the policy resizes its own inputs and samples as it was told), so
#: caching and evaluation feed every checkpoint the same 256 px frames and the policy sees what it was trained on.
#: Diffusion trained with DDPM samples with 100 denoising steps by default; DDIM with 10, on the same trained weights
#: (both schedulers noise the training samples alike), is several times cheaper a chunk (docs/results.md).
_DIFFUSION_KNOBS = {"resize": "--policy.resize_shape=[{v},{v}]", "down_dims": "--policy.down_dims=[{v}]",
                    "sampler": "--policy.noise_scheduler_type={v}", "inference_steps": "--policy.num_inference_steps={v}"}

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
               cost_knobs=_DIFFUSION_KNOBS),
):
    POLICIES.add(_spec.name, _spec)
