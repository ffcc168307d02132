"""The ``dynagrasp_diffusion`` policy (see :mod:`lerobot_env_dynagrasp.configuration_dynagrasp_diffusion`):
lerobot's ``DiffusionPolicy`` with a rollout queue that keeps every control step's observation and hands the model
the strided ones."""

from __future__ import annotations

from collections import deque

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.utils.constants import ACTION

from lerobot_env_dynagrasp.configuration_dynagrasp_diffusion import DynagraspDiffusionConfig


class DynagraspDiffusionPolicy(DiffusionPolicy):
    config_class = DynagraspDiffusionConfig
    name = "dynagrasp_diffusion"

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
            batch = {k: torch.stack(list(self._queues[k])[::s], dim=1) for k in batch if k in self._queues}
            return self.diffusion.generate_actions(batch, noise=noise)
        return super().predict_action_chunk(batch, noise=noise)
