"""E_v: the V-JEPA 2 video encoder (transformers' ``VJEPA2Model``) over K views x L frames -> visual tokens Z_v.

The paper uses V-JEPA 2.1. V-JEPA 2.1 checkpoints are not in transformers and are NOT supported here: this wrapper
loads V-JEPA 2 checkpoints (``facebook/vjepa2-*``) by hub id or local path, or trains a V-JEPA 2 architecture from
scratch (the CPU default). Only the encoder is kept; the JEPA predictor of ``VJEPA2Model`` is dropped.

Preprocessing, in ``VideoEncoder.preprocess``:
  1. uint8 frames are resized (step 2) then divided by 255; float frames must already be in [0, 1];
  2. every frame is resized (bilinear, antialiased; uint8 frames in uint8, :func:`resize_uint8`) to crop_size x
     crop_size. Our renders are square, so this keeps the whole field of view (V-JEPA 2's own processor resizes the
     short side to crop * 256 / 224 and centre-crops, which would cut the image borders where a fast object enters);
  3. normalised with the ImageNet mean and std, as V-JEPA 2 was trained;
  4. with ``motion="diff"`` (from-scratch encoders only) each frame also carries its difference from the oldest
     frame, in the same normalised units (channels 3-5; the oldest frame's is zero), so the target's displacement
     over the window is a signed image at the patch embedding rather than a change the encoder must find;
  5. the clip is padded to a multiple of the tubelet by repeating its LAST frame: with tubelet 2 the 5-frame clip
     becomes frames (1, 2, 3, 4, 5, 5), so the newest frame forms the last tubelet with itself instead of being
     dropped (V-JEPA's 3-D patch convolution silently drops a trailing incomplete tubelet).
Tokens: the dense last hidden state of each view (T' x (S/p)^2 tokens), projected to the DiT width, plus a learned
embedding of the token's index in the view (V-JEPA uses RoPE, so its outputs carry no absolute position) and a
learned view embedding, LayerNorm-ed and concatenated over views.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dynagrasp_data.hub import MissingWeightsError, require
from dynagrasp_data.images import resize_uint8
from dynagrasp_data.model.config import VideoEncoderConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# the JEPA predictor is dropped, so a from-scratch model builds the smallest one (the default, 12 x 384, takes seconds)
_NO_PREDICTOR = {"pred_hidden_size": 12, "pred_num_attention_heads": 2, "pred_num_hidden_layers": 1, "pred_num_mask_tokens": 1}
# VJEPA2Config fields that the DynaWM config states for a pretrained checkpoint (checked on load)
_ARCH_FIELDS = {"hidden_size": "hidden_size", "num_hidden_layers": "num_layers", "num_attention_heads": "num_heads",
                "mlp_ratio": "mlp_ratio", "patch_size": "patch_size", "crop_size": "crop_size", "tubelet_size": "tubelet_size",
                "in_chans": "in_channels"}


#: the video encoder's pretrained weights were not to be had (see :mod:`dynagrasp_data.hub`)
MissingPretrainedError = MissingWeightsError


def pretrained_source(name: str) -> str:
    """A local directory for the V-JEPA 2 checkpoint ``name``, or the hub id where the Hub may be reached."""
    return require(name, "the video encoder's pretrained weights",
                   "--video-weights <local directory> (a V-JEPA 2 checkpoint of this architecture) or --video-weights "
                   "random (the architecture with random weights)")


def _build_backbone(cfg: VideoEncoderConfig, backbone_config: dict[str, Any] | None) -> tuple[nn.Module, Any]:
    """(the V-JEPA 2 encoder, its VJEPA2Config). transformers is imported only here."""
    from transformers import VJEPA2Config, VJEPA2Model

    if backbone_config is not None:  # rebuilding a saved DynaWM: weights come from its own checkpoint
        model = VJEPA2Model(VJEPA2Config.from_dict(backbone_config))
    elif cfg.pretrained is not None:
        try:
            model = VJEPA2Model.from_pretrained(pretrained_source(cfg.pretrained))
        except OSError as e:
            if isinstance(e, MissingPretrainedError):
                raise
            raise MissingPretrainedError(f"the video encoder's pretrained weights {cfg.pretrained!r} could not be "
                                         f"loaded ({str(e).splitlines()[0]}); pass --video-weights <local directory> "
                                         "or --video-weights random (the architecture with random weights)") from None
    else:
        model = VJEPA2Model(VJEPA2Config(
            hidden_size=cfg.hidden_size, num_hidden_layers=cfg.num_layers, num_attention_heads=cfg.num_heads,
            mlp_ratio=cfg.mlp_ratio, patch_size=cfg.patch_size, crop_size=cfg.crop_size, tubelet_size=cfg.tubelet_size,
            frames_per_clip=cfg.padded_frames, in_chans=cfg.in_channels, **_NO_PREDICTOR,
        ))
    mismatch = {ours: (getattr(model.config, theirs), getattr(cfg, ours)) for theirs, ours in _ARCH_FIELDS.items()
                if getattr(model.config, theirs) != getattr(cfg, ours)}
    if mismatch:
        raise ValueError(f"V-JEPA 2 checkpoint {cfg.pretrained!r} does not match the video config: "
                         + ", ".join(f"{k}: checkpoint {a!r} vs config {b!r}" for k, (a, b) in mismatch.items()))
    for layer in model.encoder.layer:
        TabledRope.install(layer.attention)
    return model.encoder, model.config


class TabledRope:
    """V-JEPA 2's 3-D rotary embedding with its tables computed once: the same numbers as transformers'
    ``VJEPA2RopeAttention.apply_rotary_embeddings``, in 7 tensor ops instead of ~40 a call.

    transformers rebuilds the position ids (frame, row, column of each token) and their sines and cosines at every
    call, and rotates the three head-dimension segments one by one before concatenating them: ~40 small kernels per
    query or key tensor, a visible share of the ``cpu`` size's training step (docs/results.md). Here the per-token cosines and
    sines of the whole head dimension are tabled once per token count (1 and 0 on the dimensions past the three
    segments, which transformers leaves unrotated), and the rotation is ``x * cos + swap(x) * sin`` with ``swap`` the
    pairwise (-x2, x1) of transformers' ``rotate_queries_or_keys``, whose element-wise arithmetic this repeats in the
    same order (the same values, not only close ones: tested). Installed on the attention modules of every backbone
    the video encoder builds (``_build_backbone``); masked calls (the JEPA predictor's) go to transformers' own.
    """

    def __init__(self, attention: nn.Module):
        self.attention = attention
        self.original = attention.apply_rotary_embeddings  # the bound transformers method, for masked calls
        self.tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    @classmethod
    def install(cls, attention: nn.Module) -> None:
        if attention.attention_head_size % 2:  # the pairwise swap needs an even head dimension
            return
        rope = cls(attention)
        attention.get_position_ids = rope.position_ids
        attention.apply_rotary_embeddings = rope

    def position_ids(self, x: torch.Tensor, masks: torch.Tensor | None = None):
        if masks is not None:
            return type(self.attention).get_position_ids(self.attention, x, masks)
        return ("tokens", x.size(1))  # resolved to a table in __call__

    def table(self, n: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        key = (n, dtype, device)
        if key not in self.tables:
            a = self.attention
            ids = type(a).get_position_ids(a, torch.empty(1, n, 0, device=device))  # (frame, row, column) ids, (n,) each
            cos = torch.ones(n, a.attention_head_size, dtype=dtype, device=device)  # (n, D)
            sin = torch.zeros(n, a.attention_head_size, dtype=dtype, device=device)
            s = 0
            for pos, d in zip(ids, (a.d_dim, a.h_dim, a.w_dim), strict=True):
                omega = torch.arange(d // 2, dtype=dtype, device=device)
                omega /= d / 2.0
                omega = 1.0 / 10000**omega  # (d/2,)
                freq = pos.unsqueeze(-1) * omega  # (n, d/2)
                cos[:, s:s + d] = freq.cos().repeat(1, 2)  # transformers' repeat: [f_0..f_{d/2-1}, f_0..f_{d/2-1}]
                sin[:, s:s + d] = freq.sin().repeat(1, 2)
                s += d
            self.tables[key] = (cos, sin)
        return self.tables[key]

    def __call__(self, qk: torch.Tensor, pos_ids) -> torch.Tensor:
        """qk (B, heads, n, D) -> rotated (B, heads, n, D)."""
        if not (isinstance(pos_ids, tuple) and pos_ids[:1] == ("tokens",)):
            return self.original(qk, pos_ids)
        cos, sin = self.table(qk.shape[-2], qk.dtype, qk.device)  # (n, D) each
        x1, x2 = qk.unflatten(-1, (-1, 2)).unbind(-1)  # (B, heads, n, D/2) each
        swapped = torch.stack((-x2, x1), dim=-1).flatten(-2)  # (B, heads, n, D)
        return qk * cos + swapped * sin


class VideoEncoder(nn.Module):
    """(b, K, L, 3, H, W) uint8 or float in [0, 1] -> visual tokens (b, K * tokens_per_view, width)."""

    def __init__(self, cfg: VideoEncoderConfig, width: int, backbone_config: dict[str, Any] | None = None):
        super().__init__()
        self.cfg = cfg
        self.backbone, vjepa_config = _build_backbone(cfg, backbone_config)
        self.backbone_config: dict[str, Any] = vjepa_config.to_dict()  # saved with DynaWM checkpoints
        self.proj = nn.Linear(cfg.hidden_size, width)
        self.pos_embed = nn.Parameter(torch.randn(cfg.tokens_per_view, width) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(cfg.num_views, width) * 0.02)
        self.norm = nn.LayerNorm(width)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if cfg.frozen:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    def train(self, mode: bool = True) -> VideoEncoder:
        super().train(mode)
        if self.cfg.frozen:
            self.backbone.eval()  # a frozen backbone stays in eval mode
        return self

    def preprocess(self, video: torch.Tensor) -> torch.Tensor:
        """(b, K, L, 3, H, W) -> normalised, resized, tubelet-padded pixels (b * K, F, C, S, S) for V-JEPA 2 (C = 3,
        or 6 with ``motion="diff"``: RGB then the difference from the oldest frame)."""
        cfg = self.cfg
        if video.ndim != 6 or video.shape[1] != cfg.num_views or video.shape[2] != cfg.num_frames or video.shape[3] != 3:
            raise ValueError(f"video must be (batch, {cfg.num_views} views, {cfg.num_frames} frames, 3, H, W), "
                             f"got {tuple(video.shape)}")
        b, K, L, _, H, W = video.shape
        S, Fp = cfg.crop_size, cfg.padded_frames
        if Fp % cfg.tubelet_size:
            raise ValueError(f"{Fp} frames are not a multiple of the tubelet {cfg.tubelet_size}: "
                             "V-JEPA would drop the trailing frames")
        dtype = self.proj.weight.dtype
        mean, std = self.mean.to(dtype).view(1, 3, 1, 1, 1), self.std.to(dtype).view(1, 3, 1, 1, 1)
        # written in the (b*K, C, F, S, S) layout V-JEPA 2's patch embedding (a Conv3d) permutes its input to, and
        # returned as the (b*K, F, C, S, S) view of it: the backbone's permute then costs no copy
        out = torch.empty(b * K, cfg.in_channels, Fp, S, S, dtype=dtype, device=video.device)
        head = out[:, :3, :L]  # (b*K, 3, L, S, S)
        if video.dtype == torch.uint8:
            x = video.flatten(0, 2)  # (b*K*L, 3, H, W)
            if (H, W) != (S, S):  # resized in uint8 (much faster on a CPU than in float)
                x = resize_uint8(x, S)  # (b*K*L, 3, S, S)
            x = x.unflatten(0, (b * K, L)).transpose(1, 2)  # (b*K, 3, L, S, S)
            torch.addcmul(-mean / std, x, 1.0 / (255.0 * std), out=head)  # (x / 255 - mean) / std, one pass
        elif video.is_floating_point():
            if not torch.isfinite(video).all():
                raise ValueError("video contains NaN or inf")
            if video.min() < 0 or video.max() > 1:
                raise ValueError(f"float video must be in [0, 1], got [{video.min().item():.3g}, {video.max().item():.3g}]")
            x = video.to(dtype).flatten(0, 2)  # (b*K*L, 3, H, W)
            if (H, W) != (S, S):
                x = F.interpolate(x, size=(S, S), mode="bilinear", antialias=True, align_corners=False)
            head.copy_(x.unflatten(0, (b * K, L)).transpose(1, 2)).sub_(mean).div_(std)
        else:
            raise ValueError(f"video must be uint8 or floating point, got {video.dtype}")
        if cfg.motion == "diff":  # (x_l - x_0) / (255 std): the normalisation's offset cancels
            torch.sub(head, head[:, :, :1], out=out[:, 3:, :L])
        if Fp > L:
            out[:, :, L:] = out[:, :, L - 1:L]  # repeat the last frame up to a whole number of tubelets
        return out.transpose(1, 2)  # (b*K, F, C, S, S)

    def forward(self, video: torch.Tensor) -> torch.Tensor:
        b = video.shape[0]
        pixels = self.preprocess(video)  # (b*K, F, C, S, S)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.frozen):
            h = self.backbone(pixel_values_videos=pixels).last_hidden_state  # (b*K, N, Dv)
        tokens = self.proj(h) + self.pos_embed  # (b*K, N, D)
        tokens = tokens.unflatten(0, (b, self.cfg.num_views)) + self.view_embed[:, None]  # (b, K, N, D)
        return self.norm(tokens.flatten(1, 2))  # (b, K*N, D)
