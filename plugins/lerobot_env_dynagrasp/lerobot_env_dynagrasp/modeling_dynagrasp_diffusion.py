"""The ``dynagrasp_diffusion`` policy (see :mod:`lerobot_env_dynagrasp.configuration_dynagrasp_diffusion`):
lerobot's ``DiffusionPolicy`` with a rollout queue that keeps every control step's observation and hands the model
the strided ones, and (with ``instruction_vocab``) a U-Net conditioned on the episode's instruction too."""

from __future__ import annotations

from collections import deque

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_env_dynagrasp.configuration_dynagrasp_diffusion import DynagraspDiffusionConfig, instruction_words

TASK = "task"  # the batch key of the episode's instruction (lerobot's datasets and rollouts set it)


def bag_of_words(tasks: list[str] | str, vocab: list[str]) -> Tensor:
    """(B, V) float32: 1 where the vocabulary's word occurs in the instruction (a string is a batch of one)."""
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    index = {w: i for i, w in enumerate(vocab)}
    out = torch.zeros(len(tasks), len(vocab))
    for b, text in enumerate(tasks):
        for w in instruction_words(text):
            if w in index:
                out[b, index[w]] = 1.0
    return out


class DynagraspDiffusionModel(DiffusionModel):
    """Diffusion's model with the instruction added to its global conditioning: ``cond + W @ words`` with W
    (global_cond_dim, V) starting at zero."""

    def __init__(self, config: DynagraspDiffusionConfig):
        super().__init__(config)
        dim = config.robot_state_feature.shape[0]
        if config.image_features:
            enc = self.rgb_encoder[0] if isinstance(self.rgb_encoder, nn.ModuleList) else self.rgb_encoder
            dim += enc.feature_dim * len(config.image_features)
        if config.env_state_feature:
            dim += config.env_state_feature.shape[0]
        self.instruction = nn.Linear(len(config.instruction_vocab), dim * config.n_obs_steps, bias=False)
        nn.init.zeros_(self.instruction.weight)

    def _prepare_global_conditioning(self, batch: dict[str, Tensor]) -> Tensor:
        cond = super()._prepare_global_conditioning(batch)  # (B, global_cond_dim)
        if TASK not in batch:
            raise KeyError(f"this dynagrasp_diffusion policy is conditioned on the instruction: the batch needs "
                           f"'{TASK}' (the episode's instruction), it has {sorted(batch)}")
        words = bag_of_words(batch[TASK], self.config.instruction_vocab).to(cond.device, cond.dtype)  # (B, V)
        if words.shape[0] != cond.shape[0]:
            raise ValueError(f"{words.shape[0]} instructions for a batch of {cond.shape[0]}")
        return cond + self.instruction(words)


class DynagraspDiffusionPolicy(DiffusionPolicy):
    config_class = DynagraspDiffusionConfig
    name = "dynagrasp_diffusion"

    def __init__(self, config: DynagraspDiffusionConfig, **kwargs):
        super().__init__(config, **kwargs)
        if config.instruction_vocab:  # rebuilt only then: an unconditioned policy is lerobot's, draw for draw
            self.diffusion = DynagraspDiffusionModel(config)

    def reset(self) -> None:
        """Clear the queues (``env.reset()``): the observation queues hold the last ``(n_obs_steps - 1) * obs_stride
        + 1`` control steps (``select_action`` is called every step), the action queue ``n_action_steps``."""
        super().reset()
        span = (self.config.n_obs_steps - 1) * self.config.obs_stride + 1
        for key in self._queues:
            if key != ACTION:
                self._queues[key] = deque(maxlen=span)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, horizon, action_dim) actions. Online (queues filled by ``select_action``): the queued observations
        ``obs_stride`` steps apart, oldest first. Offline: the batch as it is, (B, n_obs_steps, ...) per key (a
        dataloader batch, or the strided history a caller stacked), or (B, ...) with ``n_obs_steps`` 1."""
        if any(len(q) > 0 for q in self._queues.values()):
            s = self.config.obs_stride
            stacked = {k: torch.stack(list(self._queues[k])[::s], dim=1) for k in batch if k in self._queues}
            if TASK in batch:  # the instruction is not queued: the current one
                stacked[TASK] = batch[TASK]
            batch = stacked
            return self.diffusion.generate_actions(batch, noise=noise)
        return super().predict_action_chunk(batch, noise=noise)
