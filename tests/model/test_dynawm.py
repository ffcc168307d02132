"""DynaWM end to end on the ``debug`` size: flow matching, variants, normalisation, checkpoints, errors."""

import pytest
import torch

from dynagrasp_data.model import VARIANTS, DynaWM, DynaWMConfig, Normalizer, make_config


def batch(b: int = 8, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(b, 10, 7, generator=g) * 0.02
    action = (torch.randn(b, 10, 7, generator=g) * 0.01).cumsum(1) + 0.01  # demonstrations, not the base chunk
    state = torch.randn(b, 9, generator=g)
    video = torch.randint(0, 256, (b, 3, 5, 3, 16, 16), dtype=torch.uint8, generator=g)
    return base, video, state, action


def model(variant: str = "full", seed: int = 0) -> DynaWM:
    torch.manual_seed(seed)
    m = DynaWM(make_config("debug", variant))
    base, _, state, action = batch(64, seed=99)
    m.fit_normalizers(base, action, state)
    return m


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture
def one_thread():
    """Tiny matmuls run faster on one thread, and a busy 2-core machine makes two threads much slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_flow_matching_overfits_a_tiny_batch(one_thread):
    m = model()
    base, video, state, action = batch()
    m.fit_normalizers(base, action, state)
    data = [t.repeat(4, *([1] * (t.ndim - 1))) for t in (base, video, state, action)]  # 4 noise draws per sample

    def eval_loss() -> float:
        g = gen(1)
        with torch.no_grad():
            return sum(m.loss(*data, generator=g).item() for _ in range(10)) / 10

    before = eval_loss()
    steps, g = 300, gen(0)
    opt = torch.optim.AdamW(m.parameters(), lr=5e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        loss = m.loss(*data, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    after = eval_loss()
    assert after < before / 10, (before, after)
    out = m.generate(base, video, state, generator=gen(3))
    assert out.shape == (8, 10, 7)
    err_generated = (out - action).square().mean()
    err_base = (base - action).square().mean()
    assert err_generated < err_base / 10, (err_generated, err_base)


@pytest.mark.parametrize("variant", VARIANTS.names())
def test_variant_forward_backward_generate(variant):
    m = model(variant)
    base, video, state, action = batch(4)
    if variant == "no-vision":
        video = None
        assert m.video_encoder is None
    loss = m.loss(base, video, state, action, generator=gen(0))
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is None or torch.isfinite(p.grad).all() for p in m.parameters())
    # off the adaLN-Zero init (which starves everything but the output layer at step one), every parameter is live
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    m.zero_grad()
    m.loss(base, video, state, action, generator=gen(0)).backward()
    dead = [n for n, p in m.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, dead
    out = m.generate(base, video, state, generator=gen(0))
    assert out.shape == (4, 10, 7) and torch.isfinite(out).all()


def test_direct_start_with_zero_velocity_returns_the_base_chunk():
    m = model("direct-start")  # fresh: adaLN-Zero makes the velocity exactly zero
    base, video, state, _ = batch(4)
    c0, ctx, x = m.condition(base, video, state)
    v = m.dit(x, torch.zeros(4), c0, ctx)
    assert torch.equal(v, torch.zeros_like(v))
    torch.testing.assert_close(m.generate(base, video, state), base, rtol=1e-5, atol=1e-7)
    full = model("full")  # the full model starts from noise instead: zero velocity gives de-normalised noise
    assert (full.generate(base, video, state, generator=gen(0)) - base).abs().max() > 1e-3


@pytest.mark.parametrize("variant", ["direct-start", "residual"])
def test_base_start_is_the_base_at_initialisation_and_learns_away_from_it(one_thread, variant):
    """Do-no-harm by construction: the default variant (and residual) returns the base chunk bit for bit before
    training, draws no noise, and training moves it towards the demonstrations."""
    m = model(variant)
    assert make_config("debug").variant == "direct-start" and m.config.variant == variant
    base, video, state, action = batch(8)
    assert torch.equal(m.generate(base, video, state), base)
    assert torch.equal(m.generate(base, video, state, generator=gen(0)), m.generate(base, video, state, generator=gen(1)))
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    for _ in range(60):
        opt.zero_grad()
        m.loss(base, video, state, action, generator=gen(0)).backward()
        opt.step()
    out = m.generate(base, video, state)
    assert (out - action).abs().mean() < 0.6 * (base - action).abs().mean()


def test_direct_start_trains_from_the_base_chunk():
    """x0 = normalised base chunk: with zero velocity the loss is exactly |x1 - x0|^2, independent of the seed."""
    m = model("direct-start")
    base, video, state, action = batch(4)
    expected = (m.action_norm.normalize(action) - m.action_norm.normalize(base)).square().mean()
    for seed in (0, 1):
        torch.testing.assert_close(m.loss(base, video, state, action, generator=gen(seed)), expected)


def test_loss_ignores_padded_action_steps():
    m = model()
    base, video, state, action = batch(4)
    is_pad = torch.zeros(4, 10, dtype=torch.bool)
    is_pad[1, 6:] = True
    is_pad[3, 2:] = True
    other = action.clone()
    other[is_pad] = 5.0
    a = m.loss(base, video, state, action, action_is_pad=is_pad, generator=gen(0))
    b = m.loss(base, video, state, other, action_is_pad=is_pad, generator=gen(0))
    torch.testing.assert_close(a, b)
    assert m.loss(base, video, state, other, generator=gen(0)) > 2 * a  # unmasked, the junk counts


def test_seeded_generation_repeats():
    m = model()
    base, video, state, _ = batch(2)
    a = m.generate(base, video, state, generator=gen(7))
    assert torch.equal(a, m.generate(base, video, state, generator=gen(7)))
    # move off the zero init so the output depends on more than the noise
    torch.optim.SGD(m.parameters(), lr=0.1).step()
    assert not torch.equal(m.generate(base, video, state, generator=gen(7)), m.generate(base, video, state, generator=gen(8)))


def trained(variant: str) -> DynaWM:
    m = model(variant)
    base, video, state, action = batch(4)
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    for i in range(3):
        opt.zero_grad()
        m.loss(base, video, state, action, generator=gen(i)).backward()
        opt.step()
    return m


@pytest.mark.parametrize("variant", ["full", "no-vision"])
def test_checkpoint_round_trip(tmp_path, variant):
    m = trained(variant)
    m.save_pretrained(tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} == {"config.json", "model.safetensors", "manifest.json"}
    loaded = DynaWM.from_pretrained(tmp_path / "ckpt")
    assert loaded.config == m.config
    for k, v in m.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert bool(loaded.action_norm.fitted) and torch.equal(loaded.action_norm.std, m.action_norm.std)
    base, video, state, _ = batch(3)
    video = video if variant == "full" else None
    assert torch.equal(loaded.generate(base, video, state, generator=gen(5)), m.generate(base, video, state, generator=gen(5)))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        DynaWM.from_pretrained(tmp_path)


def _flip(path, at: int = -100) -> None:  # same length, other bytes
    data = bytearray(path.read_bytes())
    for i in range(8):
        data[at + i] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_damaged_checkpoint_is_refused_naming_the_file_never_loaded(tmp_path):
    """Flipped weight bytes (same length), a truncated weights file, a junk config: each is an error naming the file;
    a run whose ``checkpoints/last`` is damaged is not passed over for another of its checkpoints."""
    from dynagrasp_data.model.dynawm import find_dynawm_dir
    from dynagrasp_data.policies import DamagedCheckpointError

    for case in ("flip", "truncate", "config"):
        d = trained("no-vision").save_pretrained(tmp_path / case)
        DynaWM.from_pretrained(d)  # intact
        weights = d / "model.safetensors"
        if case == "flip":
            _flip(weights)
        elif case == "truncate":
            weights.write_bytes(weights.read_bytes()[:-500])
        else:
            (d / "config.json").write_text("{not json")
        with pytest.raises(DamagedCheckpointError, match="config.json" if case == "config" else "model.safetensors"):
            DynaWM.from_pretrained(d)
    (tmp_path / "manifest-less").mkdir()
    d = trained("no-vision").save_pretrained(tmp_path / "manifest-less")
    (d / "manifest.json").unlink()  # a checkpoint saved before manifests: loaded unchecked
    (d / "model.safetensors").write_bytes((d / "model.safetensors").read_bytes()[:-500])
    with pytest.raises(DamagedCheckpointError, match="unreadable"):  # safetensors' own error, as one line
        DynaWM.from_pretrained(d)
    run = tmp_path / "run" / "checkpoints"
    for sub in ("step-0000004", "last"):
        trained("no-vision").save_pretrained(run / sub)
    (run / "last" / "config.json").write_text("{not json")
    with pytest.raises(DamagedCheckpointError, match="last/config.json"):
        find_dynawm_dir(tmp_path / "run")


def test_nan_inputs_and_outputs_raise():
    m = model()
    base, video, state, action = batch(2)
    for name, t in (("base_chunk", base), ("state", state)):
        bad = t.clone()
        bad.view(-1)[3] = float("nan")
        args = {"base_chunk": base, "video": video, "state": state, name: bad}
        with pytest.raises(ValueError, match=f"{name} contains NaN"):
            m.generate(**args)
    bad = action.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="action contains NaN"):
        m.loss(base, video, state, bad)
    with pytest.raises(ValueError, match="needs video"):
        m.generate(base, None, state)
    with torch.no_grad():
        m.dit.final_layer.linear.bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError):
        m.generate(base, video, state)


def test_unfitted_normalizer_raises():
    torch.manual_seed(0)
    m = DynaWM(make_config("debug", "no-vision"))
    base, _, state, _ = batch(2)
    with pytest.raises(RuntimeError, match="not fitted"):
        m.generate(base, None, state)


def test_normalizer():
    g = gen(0)
    base = torch.randn(50, 10, 7, generator=g) * 3 + 1
    demo = torch.randn(40, 10, 7, generator=g) - 2
    demo[..., 6] = 1.0  # a constant column
    base[..., 6] = 1.0
    norm = Normalizer(7).fit(base, demo)
    rows = torch.cat((base.reshape(-1, 7), demo.reshape(-1, 7))).double()
    torch.testing.assert_close(norm.mean, rows.mean(0).float())
    torch.testing.assert_close(norm.std[:6], rows.std(0, correction=0)[:6].float())
    assert norm.std[6] == pytest.approx(1e-6)  # floored, not zero
    x = norm.normalize(demo)
    torch.testing.assert_close(norm.unnormalize(x), demo)
    assert torch.isfinite(x).all()
    with pytest.raises(ValueError, match="last dim"):
        norm.normalize(torch.zeros(3, 9))


def test_motion_diff_checkpoint_round_trip_and_old_configs_read_as_rgb(tmp_path):
    import json

    torch.manual_seed(0)
    m = DynaWM(make_config("debug", "residual", motion="diff"))
    base, video, state, action = batch(16)
    m.fit_normalizers(base, action, state)
    with torch.no_grad():  # weights away from the do-no-harm initialisation, so the output depends on all of them
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    assert not torch.equal(m.generate(base, video, state), base)
    m.save_pretrained(tmp_path / "ckpt")
    loaded = DynaWM.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.video.motion == "diff" and loaded.config == m.config
    assert torch.equal(loaded.generate(base, video, state), m.generate(base, video, state))
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert meta["config"]["video"]["motion"] == "diff" and meta["video_backbone_config"]["in_chans"] == 6
    # a checkpoint written before the field existed has no "motion": it loads as an RGB model
    del meta["config"]["video"]["motion"]
    assert DynaWMConfig.from_dict(meta["config"]).video.motion == "none"
