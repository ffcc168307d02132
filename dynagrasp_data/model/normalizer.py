"""Per-dimension normalisation: x_bar = (x - mean) / std over the last dim, std floored at ``eps``.

DynaWM keeps two: one for the 7-D actions, fitted on the cached base chunks together with the demonstrated chunks
(the paper's "statistics from cached base action chunks and demonstrations"; both the condition and the flow's
data use it), and one for the 9-D state. Statistics are buffers, so they are saved and loaded with the model.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class Normalizer(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6, name: str = "normalizer"):
        super().__init__()
        self.dim, self.eps, self.name = dim, eps, name
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit(self, *samples: torch.Tensor | np.ndarray) -> Normalizer:
        """Fit mean / std over all rows of ``samples`` (each (..., dim)) taken together; returns self."""
        rows = [torch.as_tensor(s).reshape(-1, self.dim).to(torch.float64) for s in samples]
        data = torch.cat(rows)
        if len(data) < 2:
            raise ValueError(f"{self.name}: need at least 2 rows to fit, got {len(data)}")
        if not torch.isfinite(data).all():
            raise ValueError(f"{self.name}: fitting data contains NaN or inf")
        self.mean.copy_(data.mean(0))
        self.std.copy_(data.std(0, correction=0).clamp_min(self.eps))
        self.fitted.fill_(True)
        return self

    def _check(self, x: torch.Tensor) -> None:
        if not bool(self.fitted):
            raise RuntimeError(f"{self.name} is not fitted: call fit() (or load a checkpoint) first")
        if x.shape[-1] != self.dim:
            raise ValueError(f"{self.name}: last dim must be {self.dim}, got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return x * self.std.to(x.dtype) + self.mean.to(x.dtype)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, eps={self.eps}, fitted={bool(self.fitted)}"
