"""The size and variant tables, config validation, and parameter counts against closed forms."""

import dataclasses

import pytest

from dynagrasp_data.model.config import (
    DEFAULT_VARIANT,
    SIZES,
    VARIANTS,
    ActionEncoderConfig,
    DiTConfig,
    DynaWMConfig,
    VideoEncoderConfig,
    make_config,
)
from dynagrasp_data.model.dynawm import size_parameter_counts
from dynagrasp_data.registry import UnknownNameError


def test_tables():
    assert SIZES.names() == ["paper", "small", "cpu", "debug"]
    assert VARIANTS.names() == ["residual", "full", "no-vision", "direct-start", "no-base-chunk"]
    assert DynaWMConfig().variant == DEFAULT_VARIANT == "direct-start"
    assert VARIANTS.get("direct-start").start == VARIANTS.get("residual").start == "base"
    paper = SIZES.get("paper")
    assert (paper.dit.depth, paper.dit.width, paper.dit.heads) == (8, 512, 8)
    assert (paper.action.d_state, paper.action.out_dim, paper.horizon, paper.video.num_frames) == (128, 256, 10, 5)
    assert paper.video.pretrained == "facebook/vjepa2-vitl-fpc64-256"
    assert SIZES.get("small").video.pretrained is None and SIZES.get("small").video.tubelet_size == 1


def test_unknown_names_suggest():
    with pytest.raises(UnknownNameError, match="did you mean 'small'"):
        make_config("smal")
    with pytest.raises(UnknownNameError, match="did you mean 'no-vision'"):
        make_config("small", "no-visoin")
    with pytest.raises(ValueError, match="did you mean 'direct-start'"):
        DynaWMConfig(variant="direct_start")


@pytest.mark.parametrize("bad", [
    lambda: ActionEncoderConfig(d_model=0),
    lambda: ActionEncoderConfig(d_model=10, expand=2, headdim=8),
    lambda: ActionEncoderConfig(rope_fraction=1.5),
    lambda: ActionEncoderConfig(dt_min=0.1, dt_max=0.01),
    lambda: VideoEncoderConfig(crop_size=100, patch_size=16),
    lambda: VideoEncoderConfig(hidden_size=100, num_heads=16),
    lambda: DiTConfig(width=100, heads=8),
    lambda: DiTConfig(freq_dim=3),
    lambda: DynaWMConfig(flow_steps=0),
    lambda: VideoEncoderConfig(frame_stride=0),
    lambda: DynaWMConfig(dit={"width": 8}),
])
def test_bad_values_raise(bad):
    with pytest.raises(ValueError):
        bad()


def test_frame_stride_widens_the_history_window():
    cfg = make_config("cpu", frame_stride=3)
    assert cfg.video.frame_stride == 3 and cfg.video.window == 13 and SIZES.get("cpu").video.frame_stride == 1
    assert DynaWMConfig.from_dict(cfg.to_dict()) == cfg


def test_dict_round_trip():
    for size in SIZES:
        cfg = make_config(size, "no-vision")
        assert DynaWMConfig.from_dict(cfg.to_dict()) == cfg


def mamba3_mixer(m, e, p, n, f):
    E, H, R = e * m, e * m // p, int(n * f) // 2
    return m * (2 * E + 2 * n + 3 * H + R) + H + 2 * n + 2 * H * n + H + E * m  # in_proj, dt_bias, norms, biases, D, out


def test_paper_parameter_count_matches_closed_form():
    """paper: Mamba-3 2 x (d 256, state 128, 8 heads of 64) -> z_a 256; state MLP 9-256-256; ViT-L V-JEPA 2 tokens
    (3 x 16 x 16 per view) -> 512; DiT 8 blocks x 512 x 8 heads over 10 tokens; c0 = 512."""
    m, D, A, S, T = 256, 512, 7, 9, 10
    action = A * m + m + 2 * (m + mamba3_mixer(m, 2, 64, 128, 0.5)) + m + (m * 256 + 256)
    state = S * 256 + 256 + 256 * 256 + 256
    tokens_per_view = (6 // 2) * (256 // 16) ** 2
    video_tokens = 1024 * D + D + tokens_per_view * D + 3 * D + 2 * D  # proj, positions, views, LayerNorm
    attn = 3 * D * D + 3 * D + D * D + D
    cross = D * D + D + 2 * D * D + 2 * D + D * D + D
    mlp = D * 4 * D + 4 * D + 4 * D * D + D
    block = attn + cross + mlp + D * 9 * D + 9 * D
    dit = (A * D + D) + T * D + (256 * D + D + D * D + D) + (512 * D + D) + 8 * block + (D * 2 * D + 2 * D) + (D * A + A)
    vit_layer = 2 * 2 * 1024 + 3 * (1024 * 1024 + 1024) + 1024 * 1024 + 1024 + 1024 * 4096 + 4096 + 4096 * 1024 + 1024
    vit = 3 * 2 * 16 * 16 * 1024 + 1024 + 24 * vit_layer + 2 * 1024
    counts = size_parameter_counts("paper")
    assert counts["action_encoder"] == action == 1_019_424
    assert counts["state_encoder"] == state
    assert counts["video_tokens"] == video_tokens
    assert counts["dit"] == dit
    assert counts["video_backbone"] == vit  # ViT-L, ~304 M
    assert counts["total"] == action + state + video_tokens + dit + vit
    blind = size_parameter_counts("paper", "no-vision")
    assert blind["video_backbone"] == 0 and blind["null_tokens"] == D
    assert size_parameter_counts("paper", "direct-start")["null_tokens"] == 256


def test_frozen_backbone_is_not_trainable():
    cfg = SIZES.get("small")
    frozen = dataclasses.replace(cfg, video=dataclasses.replace(cfg.video, frozen=True))
    from dynagrasp_data.model.dynawm import DynaWM, parameter_counts

    counts = parameter_counts(DynaWM(frozen))
    assert counts["trainable"] == counts["total"] - counts["video_backbone"] > 0


def test_the_paper_size_builds_with_random_video_weights_and_fails_at_once_offline(monkeypatch):
    """``video_weights="random"`` keeps the paper size's ViT-L architecture and drops only the hub id; offline, the
    pretrained default is refused at once (no download retries), naming the options."""
    import dataclasses
    import time

    from dynagrasp_data.model import make_config
    from dynagrasp_data.model.video import MissingPretrainedError, _build_backbone

    paper, random = make_config("paper"), make_config("paper", video_weights="random")
    assert paper.video.pretrained == "facebook/vjepa2-vitl-fpc64-256" and random.video.pretrained is None
    assert dataclasses.replace(random.video, pretrained=paper.video.pretrained) == paper.video
    assert make_config("paper", video_weights="/models/vjepa2").video.pretrained == "/models/vjepa2"
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", "/nonexistent-hf-home")
    t0 = time.perf_counter()
    with pytest.raises(MissingPretrainedError, match=r"offline.*--video-weights random"):
        _build_backbone(paper.video, None)
    assert time.perf_counter() - t0 < 5
