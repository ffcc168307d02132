"""The V-JEPA 2 wrapper on tiny from-scratch configs (nothing downloaded)."""

import dataclasses

import pytest
import torch

from dynagrasp_data.model.config import VideoEncoderConfig
from dynagrasp_data.model.video import VideoEncoder

TINY = VideoEncoderConfig(pretrained=None, hidden_size=24, num_layers=1, num_heads=2, patch_size=8, crop_size=16,
                          tubelet_size=2, num_views=3, num_frames=5)
WIDTH = 20


def make(cfg: VideoEncoderConfig = TINY, seed: int = 0) -> VideoEncoder:
    torch.manual_seed(seed)
    return VideoEncoder(cfg, WIDTH)


def clip(b: int = 2, frames: int = 5, size: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 3, frames, 3, size, size), dtype=torch.uint8, generator=g)


def test_token_shape_tubelet_2():
    enc = make()
    assert TINY.padded_frames == 6 and TINY.tokens_per_view == 3 * 2 * 2
    out = enc(clip())
    assert out.shape == (2, 3 * 12, WIDTH)
    assert torch.isfinite(out).all()


def test_token_shape_tubelet_1():
    cfg = dataclasses.replace(TINY, tubelet_size=1)
    assert make(cfg)(clip()).shape == (2, 3 * 5 * 4, WIDTH)


def test_five_frames_are_padded_with_the_fifth():
    enc5 = make()
    enc6 = VideoEncoder(dataclasses.replace(TINY, num_frames=6), WIDTH)
    enc6.load_state_dict(enc5.state_dict())
    video = clip()
    manual = torch.cat((video, video[:, :, -1:]), dim=2)  # frames 1..5, 5
    torch.testing.assert_close(enc5(video), enc6(manual), rtol=0, atol=0)
    pixels = enc5.preprocess(video)
    assert pixels.shape[1] == 6 and torch.equal(pixels[:, 5], pixels[:, 4])
    changed = video.clone()
    changed[:, :, 4] = 255 - changed[:, :, 4]  # the 5th frame matters: it is not dropped
    assert (enc5(changed) - enc5(video)).abs().max() > 1e-4


def test_uint8_and_float_inputs_agree_and_are_resized():
    from dynagrasp_data.model.video import IMAGENET_STD

    enc = make()
    same = clip(size=16)  # at the crop size nothing is resized: the two paths are the same
    torch.testing.assert_close(enc(same), enc(same.float() / 255), rtol=1e-5, atol=1e-5)
    video = clip(size=40)  # uint8 is resized in uint8, float in float: within one grey level
    a, b = enc.preprocess(video), enc.preprocess(video.float() / 255)
    assert a.shape[-2:] == (16, 16) and (a - b).abs().max().item() <= 1 / 255 / min(IMAGENET_STD) + 1e-5


def test_bad_video_raises():
    enc = make()
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        enc(clip().float())  # 0..255 floats
    bad = clip().float() / 255
    bad[0, 0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        enc(bad)
    with pytest.raises(ValueError, match="frames"):
        enc(clip(frames=4))


def test_frozen_mode_has_no_backbone_grads():
    enc = make(dataclasses.replace(TINY, frozen=True))
    enc.train()
    assert not enc.backbone.training and enc.proj.training
    enc(clip()).square().mean().backward()
    assert all(p.grad is None and not p.requires_grad for p in enc.backbone.parameters())
    assert enc.proj.weight.grad is not None and enc.proj.weight.grad.abs().sum() > 0
    trainable = make()
    trainable(clip()).square().mean().backward()
    assert all(p.grad is not None for p in trainable.backbone.parameters())


def test_loads_a_local_pretrained_checkpoint(tmp_path):
    from transformers import VJEPA2Config, VJEPA2Model

    torch.manual_seed(3)
    ckpt = VJEPA2Model(VJEPA2Config(hidden_size=24, num_hidden_layers=1, num_attention_heads=2, patch_size=8,
                                    crop_size=16, tubelet_size=2, frames_per_clip=6, pred_hidden_size=12,
                                    pred_num_attention_heads=2, pred_num_hidden_layers=1))
    ckpt.save_pretrained(tmp_path / "vjepa")
    enc = VideoEncoder(dataclasses.replace(TINY, pretrained=str(tmp_path / "vjepa")), WIDTH)
    for k, v in ckpt.encoder.state_dict().items():
        torch.testing.assert_close(enc.backbone.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="does not match"):
        VideoEncoder(dataclasses.replace(TINY, pretrained=str(tmp_path / "vjepa"), crop_size=32), WIDTH)


@pytest.mark.parametrize("hidden,heads", [(24, 2), (64, 2)])  # head dims 12 (all rotated) and 32 (2 left unrotated)
def test_tabled_rope_gives_transformers_numbers(hidden, heads):
    """The tabled rotary embedding equals transformers' own, output and gradients, bit for bit; a masked call (the
    JEPA predictor's) goes to transformers'."""
    from transformers import VJEPA2Config, VJEPA2Model

    from dynagrasp_data.model.video import TabledRope

    torch.manual_seed(0)
    cfg = VJEPA2Config(hidden_size=hidden, num_hidden_layers=2, num_attention_heads=heads, patch_size=8, crop_size=32,
                       tubelet_size=2, frames_per_clip=6, pred_hidden_size=12, pred_num_attention_heads=2,
                       pred_num_hidden_layers=1)
    theirs, ours = VJEPA2Model(cfg).encoder, VJEPA2Model(cfg).encoder
    ours.load_state_dict(theirs.state_dict())
    for layer in ours.layer:
        TabledRope.install(layer.attention)
        assert isinstance(layer.attention.apply_rotary_embeddings, TabledRope)
    x = torch.randn(3, 6, 3, 32, 32)
    a, b = theirs(pixel_values_videos=x).last_hidden_state, ours(pixel_values_videos=x).last_hidden_state
    assert torch.equal(a, b)
    ga = torch.autograd.grad(a.square().sum(), list(theirs.parameters()))
    gb = torch.autograd.grad(b.square().sum(), list(ours.parameters()))
    assert all(torch.equal(p, q) for p, q in zip(ga, gb, strict=True))
    att, ref = ours.layer[0].attention, theirs.layer[0].attention
    qk, masks = torch.randn(3, heads, 5, hidden // heads), torch.tensor([[0, 3, 7, 20, 40]] * 3)
    torch.testing.assert_close(att.apply_rotary_embeddings(qk, att.get_position_ids(qk, masks)),
                               ref.apply_rotary_embeddings(qk, ref.get_position_ids(qk, masks)), rtol=0, atol=0)


def test_the_encoder_uses_the_tabled_rope():
    from dynagrasp_data.model.video import TabledRope

    enc = make()
    assert all(isinstance(layer.attention.apply_rotary_embeddings, TabledRope) for layer in enc.backbone.layer)


def test_motion_diff_adds_the_difference_from_the_oldest_frame():
    cfg = dataclasses.replace(TINY, motion="diff")
    assert cfg.in_channels == 6 and TINY.in_channels == 3
    enc, rgb = make(cfg), make()
    video = clip(size=16)
    pixels, plain = enc.preprocess(video), rgb.preprocess(video)  # (b*K, F, C, S, S)
    assert pixels.shape[2] == 6 and torch.equal(pixels[:, :, :3], plain)
    torch.testing.assert_close(pixels[:, :5, 3:], plain[:, :5] - plain[:, :1], rtol=0, atol=1e-6)
    assert torch.equal(pixels[:, 0, 3:], torch.zeros_like(pixels[:, 0, 3:]))
    assert torch.equal(pixels[:, 5], pixels[:, 4])  # the tubelet pad repeats the last frame, difference included
    assert enc.backbone.embeddings.patch_embeddings.proj.in_channels == 6
    # the difference channels reach the tokens: zeroing their patch-embedding weights changes a moving clip's tokens
    # and leaves a static clip's (whose differences are zero) as they were
    static = video[:, :, -1:].expand_as(video).contiguous()
    assert enc.preprocess(static)[:, :, 3:].abs().max() == 0
    blind = make(cfg)
    with torch.no_grad():
        blind.backbone.embeddings.patch_embeddings.proj.weight[:, 3:] = 0
    assert (enc(video) - blind(video)).abs().max() > 1e-4
    torch.testing.assert_close(enc(static), blind(static), rtol=0, atol=0)


def test_motion_needs_a_from_scratch_encoder_and_known_names():
    with pytest.raises(ValueError, match="from-scratch"):
        dataclasses.replace(TINY, pretrained="facebook/vjepa2-vitl-fpc64-256", motion="diff")
    with pytest.raises(ValueError, match="motion must be one of none, diff"):
        dataclasses.replace(TINY, motion="flow")
    with pytest.raises(ValueError, match="at least 2 frames"):
        dataclasses.replace(TINY, motion="diff", num_frames=1)
