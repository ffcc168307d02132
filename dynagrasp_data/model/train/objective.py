"""What ``dynagrasp train`` optimises: the flow objective (with the optional target head), its optimiser, schedule and
per-step noise seeds."""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import torch
from torch import nn

from dynagrasp_data.features import ACTION, OBS_STATE
from dynagrasp_data.model.data import (
    ACTION_IS_PAD,
    BASE_CHUNK,
    TARGET_STATE,
    VIDEO,
)
from dynagrasp_data.model.dynawm import DynaWM
from dynagrasp_data.model.train.config import TrainConfig


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """LR multiplier of optimizer step ``step`` (0-based): linear warm-up to 1 over ``warmup`` steps, then cosine
    decay to ``min_ratio`` at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def static_history(video: torch.Tensor) -> torch.Tensor:
    """(b, K, L, 3, H, W) -> the same shape with every frame the newest: the history without its motion."""
    return video[:, :, -1:].expand_as(video).contiguous()


def noise_seed(seed: int, step: int, rank: int, stream: int = 0) -> int:
    """The seed of the flow noise of one step on one rank (stream 1: validation batch ``step``)."""
    return int(np.random.SeedSequence([seed, stream, step, rank]).generate_state(1, np.uint64)[0] >> 1)


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over ``model``'s parameters (the objective's: DynaWM's, then the target head's if any)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    rest = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    # fused: one kernel for all parameters (several times cheaper a step for size cpu; docs/results.md), same update rule
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}],
                             lr=cfg.lr, betas=(0.9, 0.95), fused=True)


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, partial(lr_factor, warmup=cfg.warmup_steps, total=cfg.schedule_steps or cfg.steps,
                           min_ratio=cfg.min_lr_ratio))


class TargetHead(nn.Module):
    """The auxiliary readout of ``aux_target``: video tokens (b, K*T'*P, D) -> pooled per view and time slice
    (b, K*T'*D) -> linear -> the target's standardised x, y, vx, vy (b, 4). ``mean`` / ``std`` (4,): the labels'
    statistics over the training rows."""

    def __init__(self, num_views: int, slices: int, width: int, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.num_views, self.slices = num_views, slices
        self.proj = nn.Linear(num_views * slices * width, 4)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-6).clone())

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, D = tokens.shape[0], tokens.shape[-1]
        pooled = tokens.reshape(b, self.num_views, self.slices, -1, D).mean(dim=3)  # (b, K, T', D)
        return self.proj(pooled.reshape(b, -1))  # (b, 4) standardised

    def standardise(self, target: torch.Tensor) -> torch.Tensor:
        return (target - self.mean) / self.std  # (b, 4)


class FlowObjective(nn.Module):
    """The training forward pass (what DDP wraps): a batch of samples -> DynaWM's flow-matching loss, plus
    ``aux_weight`` times the target head's MSE when there is a head (``last_flow`` / ``last_aux``: the two terms of
    the last call, detached)."""

    def __init__(self, model: DynaWM, head: TargetHead | None = None, aux_weight: float = 0.0):
        super().__init__()
        self.model, self.head, self.aux_weight = model, head, aux_weight
        self.last_flow: torch.Tensor | None = None
        self.last_aux: torch.Tensor | None = None

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        args = (batch[BASE_CHUNK], batch.get(VIDEO), batch[OBS_STATE], batch[ACTION])
        if self.head is None:
            return self.model.loss(*args, action_is_pad=batch[ACTION_IS_PAD], generator=generator)
        loss, tokens = self.model.loss(*args, action_is_pad=batch[ACTION_IS_PAD], generator=generator,
                                       return_tokens=True)
        aux = (self.head(tokens) - self.head.standardise(batch[TARGET_STATE])).pow(2).mean()
        self.last_flow, self.last_aux = loss.detach(), aux.detach()
        return loss + self.aux_weight * aux


