"""Mamba-3 (Lahoti et al., 2026) in plain PyTorch, and the DynaWM action encoder built from it.

One Mamba-3 mixer (the SISO form; the official kernels in state-spaces/mamba are Triton/CUDA only) computes,
per head (P channels x_t, state N) and step t, from data-dependent projections of the input u_t:

    Delta_t = softplus(dt_t + dt_bias)                          step, > 0
    A_t     = -max(f(a_t), a_floor),  f(a) = 1 + a (a >= 0), 1 / (1 - a) (a < 0)   decay rate, < 0
    l_t     = sigmoid(lam_t)                                    trapezoid gate (l_t = 1: exponential Euler)
    B_t, C_t = RMSNorm(B_t) + B_bias, RMSNorm(C_t) + C_bias     (shared projection, per-head bias)
    phi_t   = sum_{r <= t} Delta_r * pi * tanh(theta_r)         accumulated data-dependent angles
    B_t, C_t <- R(phi_t) B_t, R(phi_t) C_t                      RoPE-style rotation of pairs (2i, 2i+1);
                                                                 the complex-valued state in real form
    a_t = exp(Delta_t A_t),  b_t = (1 - l_t) Delta_t a_t,  g_t = l_t Delta_t
    h_t = a_t h_{t-1} + b_t x_{t-1} B_{t-1}^T + g_t x_t B_t^T   exponential-trapezoidal update (h_{-1} = 0,
                                                                 x_{-1} B_{-1}^T = 0)
    y_t = (h_t C_t + D x_t) * silu(z_t)                         readout, D skip, SiLU output gate

``trapezoid_scan`` evaluates the recurrence in its parallel (quadratic, attention-like) form: unrolled,
h_t = sum_{s <= t} M[t, s] x_s B_s^T with M[t, s] = g_s prod_{r=s+1..t} a_r + b_{s+1} prod_{r=s+2..t} a_r, so
y_t = sum_s (C_t . B_s) M[t, s] x_s. For a 10-step chunk this is a few small batched matmuls; the step-by-step
recurrence is the reference in ``tests/model/test_mamba3.py``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dynagrasp_data.model.config import ActionEncoderConfig


def heavy_tail(a: torch.Tensor) -> torch.Tensor:
    """1 + a for a >= 0, 1 / (1 - a) for a < 0: positive, continuous and smooth at 0 (Mamba-3's A activation)."""
    return a.clamp_min(0) + 1.0 / (1.0 - a.clamp_max(0))


def rotate_pairs(v: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """Rotate consecutive pairs (v[2i], v[2i+1]) of the last dim by phase[..., i]; dims past 2 * R stay as they are."""
    r = phase.shape[-1]
    v0, v1 = v[..., : 2 * r].unflatten(-1, (r, 2)).unbind(-1)  # (..., R) each
    cos, sin = phase.cos(), phase.sin()  # (..., R)
    rotated = torch.stack((v0 * cos - v1 * sin, v0 * sin + v1 * cos), dim=-1).flatten(-2)  # (..., 2R)
    return torch.cat((rotated, v[..., 2 * r :]), dim=-1)  # (..., N)


def trapezoid_scan(
    x: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, lam: torch.Tensor, B: torch.Tensor, C: torch.Tensor
) -> torch.Tensor:
    """y_t = C_t^T h_t for the exponential-trapezoidal recurrence, all steps at once.

    x (b, T, H, P), dt / A / lam (b, T, H), B / C (b, T, H, N) already normalised and rotated -> y (b, T, H, P).
    """
    T = x.shape[1]
    log_a = dt * A  # (b, T, H)  log a_t
    cum = log_a.cumsum(dim=1)  # (b, T, H)
    causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()  # (T, T)  t >= s
    seg = cum[:, :, None] - cum[:, None, :]  # (b, T, T, H)  sum_{r=s+1..t} log a_r
    decay = seg.masked_fill(~causal[None, :, :, None], -math.inf).exp()  # (b, T, T, H)  zero above the diagonal
    gamma = lam * dt  # (b, T, H)  g_s
    beta = (1 - lam) * dt * log_a.exp()  # (b, T, H)  b_t
    beta_next = F.pad(beta[:, 1:], (0, 0, 0, 1))  # (b, T, H)  b_{s+1}, none after the last step
    decay_next = F.pad(decay[:, :, 1:], (0, 0, 0, 1))  # (b, T, T, H)  prod_{r=s+2..t} a_r, zero unless s + 1 <= t
    M = gamma[:, None] * decay + beta_next[:, None] * decay_next  # (b, T, T, H)
    scores = torch.einsum("bthn,bshn->btsh", C, B)  # (b, T, T, H)  C_t . B_s
    return torch.einsum("btsh,bshp->bthp", scores * M, x)  # (b, T, H, P)


class Mamba3(nn.Module):
    """One Mamba-3 mixer (SISO, one B/C group shared by the heads): (b, T, d_model) -> (b, T, d_model)."""

    def __init__(self, d_model: int, d_state: int = 128, expand: int = 2, headdim: int = 64, rope_fraction: float = 0.5,
                 trapezoidal: bool = True, dt_min: float = 1e-3, dt_max: float = 1e-1, a_floor: float = 1e-4):
        super().__init__()
        self.d_inner = expand * d_model
        self.d_state, self.headdim = d_state, headdim
        self.nheads = self.d_inner // headdim
        self.num_angles = int(d_state * rope_fraction) // 2
        self.trapezoidal, self.a_floor = trapezoidal, a_floor
        # in_proj order: [z, x, B, C, dt, A, lam, theta]
        self.split = [self.d_inner, self.d_inner, d_state, d_state, self.nheads, self.nheads, self.nheads, self.num_angles]
        self.in_proj = nn.Linear(d_model, sum(self.split), bias=False)
        # dt_bias = softplus^-1(dt0) with dt0 log-uniform in [dt_min, dt_max] (Mamba's initialisation)
        dt0 = torch.exp(torch.rand(self.nheads) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp_min(1e-4)
        self.dt_bias = nn.Parameter(dt0 + torch.log(-torch.expm1(-dt0)))
        self.B_norm = nn.RMSNorm(d_state, eps=1e-5)
        self.C_norm = nn.RMSNorm(d_state, eps=1e-5)
        self.B_bias = nn.Parameter(torch.ones(self.nheads, d_state))
        self.C_bias = nn.Parameter(torch.ones(self.nheads, d_state))
        self.D = nn.Parameter(torch.ones(self.nheads))
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        b, T, _ = u.shape
        H, P = self.nheads, self.headdim
        z, x, B, C, dt, a, lam, theta = self.in_proj(u).split(self.split, dim=-1)  # (b, T, *)
        z, x = z.view(b, T, H, P), x.view(b, T, H, P)  # (b, T, H, P)
        dt = F.softplus(dt + self.dt_bias)  # (b, T, H)  Delta_t
        A = -heavy_tail(a).clamp_min(self.a_floor)  # (b, T, H)  A_t < 0
        lam = torch.sigmoid(lam) if self.trapezoidal else torch.ones_like(dt)  # (b, T, H)  l_t
        phase = (dt[..., None] * (torch.tanh(theta) * math.pi)[:, :, None]).cumsum(dim=1)  # (b, T, H, R)  phi_t
        B = rotate_pairs(self.B_norm(B)[:, :, None] + self.B_bias, phase)  # (b, T, H, N)
        C = rotate_pairs(self.C_norm(C)[:, :, None] + self.C_bias, phase)  # (b, T, H, N)
        y = trapezoid_scan(x, dt, A, lam, B, C)  # (b, T, H, P)
        y = (y + self.D[:, None] * x) * F.silu(z)  # (b, T, H, P)
        return self.out_proj(y.reshape(b, T, self.d_inner))  # (b, T, d_model)


class Mamba3Layer(nn.Module):
    """Pre-norm residual layer: u + Mamba3(RMSNorm(u))."""

    def __init__(self, cfg: ActionEncoderConfig):
        super().__init__()
        self.norm = nn.RMSNorm(cfg.d_model, eps=1e-5)
        self.mixer = Mamba3(cfg.d_model, cfg.d_state, cfg.expand, cfg.headdim, cfg.rope_fraction, cfg.trapezoidal,
                            cfg.dt_min, cfg.dt_max, cfg.a_floor)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return u + self.mixer(self.norm(u))  # (b, T, d_model)


def last_valid_index(is_pad: torch.Tensor) -> torch.Tensor:
    """Index of the last valid step per row of a (b, T) padding mask (True = padded; padding must be a suffix)."""
    valid = ~is_pad
    if not valid[:, 0].all():
        raise ValueError("every sequence needs at least one valid (unpadded) first step")
    if (valid[:, 1:] & ~valid[:, :-1]).any():
        raise ValueError("padding must be a suffix of the sequence (True only after the last valid step)")
    return valid.sum(dim=1) - 1


class ActionEncoder(nn.Module):
    """E_a: normalised base chunk (b, H, 7) in trajectory order -> z_a (b, out_dim), read at the last valid step.

    7 -> d_model input projection, ``n_layers`` Mamba-3 layers, RMSNorm, the output at the last valid step, a
    d_model -> out_dim projection. The scan is causal, so steps after the last valid one cannot change z_a;
    padded steps are also zeroed before the projection.
    """

    def __init__(self, cfg: ActionEncoderConfig, action_dim: int):
        super().__init__()
        self.embed = nn.Linear(action_dim, cfg.d_model)
        self.layers = nn.ModuleList(Mamba3Layer(cfg) for _ in range(cfg.n_layers))
        self.norm = nn.RMSNorm(cfg.d_model, eps=1e-5)
        self.out = nn.Linear(cfg.d_model, cfg.out_dim)

    def forward(self, chunk: torch.Tensor, is_pad: torch.Tensor | None = None) -> torch.Tensor:
        b, T, _ = chunk.shape
        if is_pad is None:
            last = torch.full((b,), T - 1, dtype=torch.long, device=chunk.device)  # (b,)
        else:
            last = last_valid_index(is_pad)  # (b,)
            chunk = chunk.masked_fill(is_pad[..., None], 0.0)  # (b, T, A)
        x = self.embed(chunk)  # (b, T, d_model)
        for layer in self.layers:
            x = layer(x)  # (b, T, d_model)
        x = self.norm(x)  # (b, T, d_model)
        x = x[torch.arange(b, device=x.device), last]  # (b, d_model)
        return self.out(x)  # (b, out_dim)
