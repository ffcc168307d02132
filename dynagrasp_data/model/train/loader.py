"""How ``dynagrasp train`` feeds its steps: batches of :class:`~dynagrasp_data.model.data.WindowDataset` by step, in
the training process or in spawned DataLoader workers."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from dynagrasp_data.model.data import (
    WindowDataset,
)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # a decoding worker does not need torch's thread pool


def _collate(items: list[dict[str, torch.Tensor]] | dict[str, Any]) -> dict[str, Any]:
    """A batch from a list of samples, or one already built by :class:`_Batches` as it is (runs in the worker)."""
    return items if isinstance(items, dict) else torch.utils.data.default_collate(items)


def _tensors(batch: dict[str, Any]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


class BatchLoader:
    """The training DataLoader, yielding batches of tensors (the workers send the small arrays as numpy)."""

    def __init__(self, loader: torch.utils.data.DataLoader):
        self.loader = loader
        self.dataset: WindowDataset = loader.dataset.data

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return map(_tensors, self.loader)


class _Batches(torch.utils.data.Dataset):
    """A :class:`WindowDataset` whose DataLoader fetches build whole batches (:meth:`WindowDataset.batch`)."""

    def __init__(self, data: WindowDataset):
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def __getitems__(self, indices: list[int]) -> dict[str, Any]:
        """The batch, its small arrays as numpy: a worker pickles those by value, while each tensor would travel
        as its own shared-memory segment, file descriptor and socket round trip; the video (built in shared memory)
        stays a tensor."""
        return {k: v if v.nbytes > 1 << 16 else v.numpy() for k, v in self.data.batch(indices).items()}


