"""The one resize of the package, for every consumer of rendered or recorded frames.

The video encoder (:mod:`dynagrasp_data.model.video`), the frame cache (``dynagrasp cache-frames``) and the perceived
base's perception net all resize through :func:`resize_uint8`, so a cached frame is bit for bit what the encoder makes
of the rendered one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: the identity of :func:`resize_uint8`'s algorithm, which frame caches record and check
RESIZE = "resize_uint8/1: torch bilinear antialias on uint8, channels-last, to S x S"
#: earlier names of the same algorithm, read as :data:`RESIZE`
RESIZE_ALIASES = ("dynagrasp_data.model.video.resize_uint8: torch bilinear antialias on uint8, channels-last, to S x S",)


def resize_uint8(frames: torch.Tensor, size: int) -> torch.Tensor:
    """(N, 3, H, W) uint8 -> (N, 3, size, size) uint8: bilinear with antialiasing on the uint8 values (torch's
    vectorised uint8 kernel, channels-last)."""
    if frames.shape[-2:] == (size, size):
        return frames
    x = frames.contiguous(memory_format=torch.channels_last)
    return F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False).contiguous()
