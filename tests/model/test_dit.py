"""Flow DiT shapes and the adaLN-Zero initialisation."""

import torch

from dynagrasp_data.model.config import DiTConfig
from dynagrasp_data.model.dit import FlowDiT

CFG = DiTConfig(depth=2, width=32, heads=4, freq_dim=16)


def inputs(b: int = 3, m: int = 7):
    g = torch.Generator().manual_seed(0)
    return (torch.randn(b, 10, 7, generator=g), torch.rand(b, generator=g), torch.randn(b, 24, generator=g),
            torch.randn(b, m, 32, generator=g))


def test_shapes():
    dit = FlowDiT(CFG, horizon=10, action_dim=7, cond_dim=24)
    x, tau, c0, tokens = inputs()
    ctx = dit.encode_context(tokens)
    assert len(ctx) == 2 and ctx[0][0].shape == (3, 4, 7, 8) and ctx[0][1].shape == (3, 4, 7, 8)
    assert dit(x, tau, c0, ctx).shape == (3, 10, 7)


def test_adaln_zero_init_gives_exactly_zero_output_and_still_learns():
    torch.manual_seed(0)
    dit = FlowDiT(CFG, horizon=10, action_dim=7, cond_dim=24)
    x, tau, c0, tokens = inputs()
    out = dit(x, tau, c0, dit.encode_context(tokens))
    assert torch.equal(out, torch.zeros_like(out))
    target = torch.randn_like(out)
    (out - target).square().mean().backward()
    assert dit.final_layer.linear.weight.grad.abs().sum() > 0  # the zero layer still gets a gradient
    opt = torch.optim.SGD(dit.parameters(), lr=0.1)
    opt.step()
    out = dit(x, tau, c0, dit.encode_context(tokens))
    assert out.abs().max() > 0


def test_output_depends_on_time_condition_and_context():
    torch.manual_seed(0)
    dit = FlowDiT(CFG, horizon=10, action_dim=7, cond_dim=24)
    with torch.no_grad():  # leave the zero init so every input path is live
        for p in dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x, tau, c0, tokens = inputs()
    ref = dit(x, tau, c0, dit.encode_context(tokens))
    assert (dit(x, 1 - tau, c0, dit.encode_context(tokens)) - ref).abs().max() > 1e-4
    assert (dit(x, tau, -c0, dit.encode_context(tokens)) - ref).abs().max() > 1e-4
    assert (dit(x, tau, c0, dit.encode_context(tokens.flip(0))) - ref).abs().max() > 1e-4
