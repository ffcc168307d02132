"""Mamba-3 against a naive step-by-step reference of the same equations, the l = 1 (exponential-Euler) limit, padding."""

import math

import pytest
import torch
import torch.nn.functional as F

from dynagrasp_data.model.config import ActionEncoderConfig
from dynagrasp_data.model.mamba3 import ActionEncoder, Mamba3, trapezoid_scan


def reference(mixer: Mamba3, u: torch.Tensor, euler: bool = False) -> torch.Tensor:
    """Mamba-3 one step at a time, straight from the equations, from the mixer's parameters.

    Rotations are done as complex multiplications (the module uses real 2x2 rotations). ``euler``: the
    exponential-Euler update h_t = a_t h_{t-1} + Delta_t x_t B_t^T (no trapezoid gate at all).
    """
    b, T, _ = u.shape
    H, P, N, R = mixer.nheads, mixer.headdim, mixer.d_state, mixer.num_angles
    E = H * P
    z, x, Bp, Cp, dtp, ap, lp, thp = torch.split(u @ mixer.in_proj.weight.T, [E, E, N, N, H, H, H, R], dim=-1)

    def rms(v, w):
        return v / torch.sqrt(v.pow(2).mean(-1, keepdim=True) + 1e-5) * w

    def rotate(v, phi):  # v (b, H, N), phi (b, H, R): multiply pairs (v[2i] + i v[2i+1]) by exp(i phi_i)
        c = torch.view_as_complex(v[..., : 2 * R].reshape(b, H, R, 2).contiguous()) * torch.polar(torch.ones_like(phi), phi)
        return torch.cat((torch.view_as_real(c).reshape(b, H, 2 * R), v[..., 2 * R :]), dim=-1)

    h = torch.zeros(b, H, P, N, dtype=u.dtype)
    prev = torch.zeros(b, H, P, N, dtype=u.dtype)  # x_{t-1} B_{t-1}^T
    phi = torch.zeros(b, H, R, dtype=u.dtype)
    ys = []
    for t in range(T):
        xt, zt = x[:, t].reshape(b, H, P), z[:, t].reshape(b, H, P)
        delta = F.softplus(dtp[:, t] + mixer.dt_bias)  # (b, H)
        araw = ap[:, t]
        A = -torch.clamp(torch.where(araw >= 0, 1 + araw, 1 / (1 - araw)), min=mixer.a_floor)
        lam = torch.sigmoid(lp[:, t])
        phi = phi + delta[..., None] * (math.pi * torch.tanh(thp[:, t]))[:, None]
        Bt = rotate(rms(Bp[:, t], mixer.B_norm.weight)[:, None] + mixer.B_bias, phi)  # (b, H, N)
        Ct = rotate(rms(Cp[:, t], mixer.C_norm.weight)[:, None] + mixer.C_bias, phi)
        a = torch.exp(delta * A)[..., None, None]
        cur = xt[..., :, None] * Bt[..., None, :]  # (b, H, P, N)
        if euler:
            h = a * h + delta[..., None, None] * cur
        else:
            beta = ((1 - lam) * delta)[..., None, None] * a
            gamma = (lam * delta)[..., None, None]
            h = a * h + beta * prev + gamma * cur
        prev = cur
        y = torch.einsum("bhpn,bhn->bhp", h, Ct) + mixer.D[:, None] * xt
        ys.append((y * zt * torch.sigmoid(zt)).reshape(b, E))
    return torch.stack(ys, dim=1) @ mixer.out_proj.weight.T


def make_mixer(trapezoidal: bool = True, seed: int = 0) -> Mamba3:
    torch.manual_seed(seed)
    m = Mamba3(d_model=12, d_state=10, expand=2, headdim=6, trapezoidal=trapezoidal, dt_min=0.05, dt_max=0.8).double()
    with torch.no_grad():  # move every parameter off its initial value so biases, norms and D all matter
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return m


def test_mamba3_matches_naive_reference():
    m = make_mixer()
    u = torch.randn(3, 10, 12, dtype=torch.float64)
    torch.testing.assert_close(m(u), reference(m, u), rtol=1e-10, atol=1e-12)


def test_trapezoid_differs_from_euler():
    """Guards the two tests above against being the same test: the gate l really changes the output."""
    m = make_mixer()
    u = torch.randn(2, 10, 12, dtype=torch.float64)
    assert (reference(m, u) - reference(m, u, euler=True)).abs().max() > 1e-3


def test_gate_one_is_exponential_euler():
    m = make_mixer(trapezoidal=False)
    u = torch.randn(3, 10, 12, dtype=torch.float64)
    torch.testing.assert_close(m(u), reference(m, u, euler=True), rtol=1e-10, atol=1e-12)


def test_scan_with_gate_one_is_exponential_euler_recurrence():
    g = torch.Generator().manual_seed(1)
    b, T, H, P, N = 2, 10, 3, 4, 5
    x = torch.randn(b, T, H, P, generator=g, dtype=torch.float64)
    dt = torch.rand(b, T, H, generator=g, dtype=torch.float64) + 0.1
    A = -torch.rand(b, T, H, generator=g, dtype=torch.float64) - 0.1
    B = torch.randn(b, T, H, N, generator=g, dtype=torch.float64)
    C = torch.randn(b, T, H, N, generator=g, dtype=torch.float64)
    y = trapezoid_scan(x, dt, A, torch.ones_like(dt), B, C)
    h = torch.zeros(b, H, P, N, dtype=torch.float64)
    for t in range(T):
        h = torch.exp(dt[:, t] * A[:, t])[..., None, None] * h + dt[:, t, :, None, None] * x[:, t, ..., None] * B[:, t, :, None]
        torch.testing.assert_close(y[:, t], torch.einsum("bhpn,bhn->bhp", h, C[:, t]), rtol=1e-12, atol=1e-12)


def test_mamba3_gradients_finite():
    m = make_mixer()
    u = torch.randn(2, 10, 12, dtype=torch.float64, requires_grad=True)
    m(u).square().sum().backward()
    assert torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in m.parameters())


def encoder() -> ActionEncoder:
    torch.manual_seed(0)
    cfg = ActionEncoderConfig(d_model=16, d_state=8, headdim=8, n_layers=2, out_dim=12)
    return ActionEncoder(cfg, action_dim=7).double()


def test_action_encoder_padding_ignores_padded_steps():
    enc = encoder()
    chunk = torch.randn(3, 10, 7, dtype=torch.float64)
    lengths = torch.tensor([10, 6, 1])
    is_pad = torch.arange(10)[None] >= lengths[:, None]  # (3, 10) True after each length
    z = enc(chunk, is_pad)
    garbage = chunk.clone()
    garbage[is_pad] = 1e3 * torch.randn(int(is_pad.sum()), 7, dtype=torch.float64)
    torch.testing.assert_close(enc(garbage, is_pad), z, rtol=0, atol=1e-12)
    for i, n in enumerate(lengths.tolist()):  # same as encoding the unpadded prefix alone
        torch.testing.assert_close(enc(chunk[i : i + 1, :n]), z[i : i + 1], rtol=1e-10, atol=1e-12)
    assert not torch.allclose(z[1], enc(chunk)[1])  # without the mask the tail would count


def test_action_encoder_rejects_bad_padding():
    enc = encoder()
    chunk = torch.randn(2, 10, 7, dtype=torch.float64)
    holes = torch.zeros(2, 10, dtype=torch.bool)
    holes[0, 3] = True
    with pytest.raises(ValueError, match="suffix"):
        enc(chunk, holes)
    with pytest.raises(ValueError, match="at least one valid"):
        enc(chunk, torch.ones(2, 10, dtype=torch.bool))
