"""The replay policy's model (see :mod:`lerobot_env_dynagrasp.configuration_dynagrasp_replay`)."""

from __future__ import annotations

from collections import deque

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy

from dynagrasp_data.features import ACTION_DIM, OBS_IMAGES, OBS_STATE, STATE_DIM
from lerobot_env_dynagrasp.configuration_dynagrasp_replay import DynagraspReplayConfig


def thumbnails(images: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 3, H, W) float in [0, 1] -> (B, 3 * size * size) area-averaged thumbnails."""
    return F.interpolate(images.float(), size=(size, size), mode="area").flatten(1)


class DynagraspReplayPolicy(PreTrainedPolicy):
    config_class = DynagraspReplayConfig
    name = "dynagrasp_replay"

    def __init__(self, config: DynagraspReplayConfig, **kwargs):
        super().__init__(config)
        n, t = config.num_frames, config.thumbnail
        # the recorded frames, in dataset order; "weights" only in the sense that they are what the checkpoint holds
        self.register_buffer("states", torch.zeros(n, STATE_DIM))  # (N, 9)
        self.register_buffer("actions", torch.zeros(n, ACTION_DIM))  # (N, 7)
        self.register_buffer("views", torch.zeros(n, 3 * t * t))  # (N, 3*t*t) front-view thumbnails
        self.register_buffer("episode_end", torch.zeros(n, dtype=torch.long))  # (N,) index past the frame's episode
        self.reset()

    def get_optim_params(self) -> dict:
        return {}

    def reset(self) -> None:
        self._queue: deque[torch.Tensor] = deque(maxlen=self.config.n_action_steps)

    def forward(self, batch):
        raise NotImplementedError("dynagrasp_replay replays recorded actions; there is nothing to train")

    def lookup(self, state: torch.Tensor, front: torch.Tensor) -> torch.Tensor:
        """(B, 9) states, (B, 3, H, W) front views -> (B,) recorded frame indices."""
        views = thumbnails(front, self.config.thumbnail)
        out = []
        for s, v in zip(state.float(), views, strict=True):
            gap = (self.states - s).abs().amax(dim=1)  # (N,)
            same = torch.nonzero(gap <= self.config.state_tolerance).flatten()
            cand = same if len(same) else torch.nonzero(gap <= gap.min()).flatten()
            out.append(cand[((self.views[cand] - v) ** 2).sum(dim=1).argmin()])
        return torch.stack(out)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        """(B, H, 7): the recorded actions from the matched frame on, the episode's last repeated past its end."""
        idx = self.lookup(batch[OBS_STATE], batch[OBS_IMAGES["front"]])  # (B,)
        steps = idx[:, None] + torch.arange(self.config.chunk_size, device=idx.device)  # (B, H)
        steps = torch.minimum(steps, self.episode_end[idx][:, None] - 1)
        return self.actions[steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]  # (B, M, 7)
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()


__all__ = ["DynagraspReplayPolicy"]
