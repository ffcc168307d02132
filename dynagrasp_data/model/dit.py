"""The flow DiT v_theta(x_tau, tau | c0, Z_v) over the H action tokens.

Sections: embedders, attention, blocks, model, weight init. Each block: self-attention over the action tokens,
cross-attention to the visual tokens, MLP, each modulated by adaLN-Zero from c = proj(c0) + time_embed(tau).
The cross-attention keys/values depend only on the visual tokens, so ``encode_context`` computes them once per
chunk and the Euler steps reuse them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dynagrasp_data.model.config import DiTConfig

Context = list[tuple[torch.Tensor, torch.Tensor]]  # per block: cross-attention keys and values, (N, heads, M, D/heads)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]  # (N, T, D)


# ----------------------------------------------------------------------------------------------- embedders


class TimeEmbedder(nn.Module):
    """Flow time tau in [0, 1] -> (N, D): sinusoidal features of 1000 * tau (DiT's timestep scale), then an MLP."""

    def __init__(self, width: int, freq_dim: int = 256, scale: float = 1000.0):
        super().__init__()
        self.freq_dim, self.scale = freq_dim, scale
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def features(self, tau: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=tau.dtype, device=tau.device) / half)  # (F/2,)
        args = self.scale * tau[:, None] * freqs[None]  # (N, F/2)
        return torch.cat((args.cos(), args.sin()), dim=-1)  # (N, F)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.features(tau))  # (N, D)


# ----------------------------------------------------------------------------------------------- attention


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.qkv(x).unflatten(-1, (3, self.heads, -1)).permute(2, 0, 3, 1, 4)  # 3 x (N, h, T, d)
        x = F.scaled_dot_product_attention(q, k, v)  # (N, h, T, d)
        return self.proj(x.transpose(1, 2).flatten(2))  # (N, T, D)


class CrossAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.proj = nn.Linear(width, width)

    def keys_values(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, v = self.kv(ctx).unflatten(-1, (2, self.heads, -1)).permute(2, 0, 3, 1, 4)  # 2 x (N, h, M, d)
        return k, v

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        q = self.q(x).unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (N, h, T, d)
        x = F.scaled_dot_product_attention(q, *kv)  # (N, h, T, d)
        return self.proj(x.transpose(1, 2).flatten(2))  # (N, T, D)


# ----------------------------------------------------------------------------------------------- blocks


class DiTBlock(nn.Module):
    """Self-attention, cross-attention and MLP, each with adaLN-Zero (shift, scale, gate) from c."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross = CrossAttention(width, heads)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = self.adaLN_modulation(c).chunk(9, dim=-1)  # 9 x (N, D)
        x = x + g1[:, None] * self.attn(modulate(self.norm1(x), sh1, sc1))  # (N, T, D)
        x = x + g2[:, None] * self.cross(modulate(self.norm2(x), sh2, sc2), kv)  # (N, T, D)
        x = x + g3[:, None] * self.mlp(modulate(self.norm3(x), sh3, sc3))  # (N, T, D)
        return x  # (N, T, D)


class FinalLayer(nn.Module):
    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(width, out_dim)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)  # 2 x (N, D)
        x = modulate(self.norm_final(x), shift, scale)  # (N, T, D)
        return self.linear(x)  # (N, T, A)


# ----------------------------------------------------------------------------------------------- model


class FlowDiT(nn.Module):
    """Velocity field over (N, horizon, action_dim) action tokens, conditioned on c0 (N, cond_dim) and a context."""

    def __init__(self, cfg: DiTConfig, horizon: int, action_dim: int, cond_dim: int):
        super().__init__()
        D = cfg.width
        self.x_embedder = nn.Linear(action_dim, D)
        self.pos_embed = nn.Parameter(torch.zeros(1, horizon, D))  # learned, one per action token
        self.t_embedder = TimeEmbedder(D, cfg.freq_dim)
        self.c_embedder = nn.Linear(cond_dim, D)
        self.blocks = nn.ModuleList(DiTBlock(D, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.final_layer = FinalLayer(D, action_dim)
        self.initialize_weights()

    def encode_context(self, tokens: torch.Tensor) -> Context:
        """Visual tokens (N, M, D) -> per-block cross-attention keys and values, reused across Euler steps."""
        return [block.cross.keys_values(tokens) for block in self.blocks]  # depth x 2 x (N, h, M, d)

    def forward(self, x: torch.Tensor, tau: torch.Tensor, c0: torch.Tensor, context: Context) -> torch.Tensor:
        """x (N, T, A) at flow time tau (N,), condition c0 (N, C), ``encode_context`` output -> velocity (N, T, A)."""
        x = self.x_embedder(x) + self.pos_embed  # (N, T, D)
        c = self.c_embedder(c0) + self.t_embedder(tau)  # (N, D)
        for block, kv in zip(self.blocks, context, strict=True):
            x = block(x, c, kv)  # (N, T, D)
        return self.final_layer(x, c)  # (N, T, A)

    # ------------------------------------------------------------------------------------------- weight init

    def initialize_weights(self) -> None:
        # Xavier-uniform linear layers with zero biases (as in DiT)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        # learned action-token positions
        nn.init.normal_(self.pos_embed, std=0.02)
        # time-embedding MLP
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        # zero-out adaLN modulation layers: every block starts as the identity
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        # zero-out the output layer: the initial velocity is exactly zero
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.linear.weight)
        nn.init.zeros_(self.final_layer.linear.bias)
