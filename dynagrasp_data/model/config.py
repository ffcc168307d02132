"""DynaWM configuration: one dataclass per component, the size table and the ablation-variant table.

Sizes (``SIZES``) and variants (``VARIANTS``) are registries, so an unknown name fails with a did-you-mean
error. ``make_config("small", "no-vision")`` gives a validated :class:`DynaWMConfig`.

| size  | action encoder (Mamba-3)         | video encoder (V-JEPA 2)                         | DiT (blocks x width x heads) |
| ----- | -------------------------------- | ------------------------------------------------ | ---------------------------- |
| paper | 2 layers, d_model 256, state 128 | pretrained ViT-L facebook/vjepa2-vitl-fpc64-256  | 8 x 512 x 8                  |
| small | 2 layers, d_model 128, state 128 | from scratch, 4 layers x 192, 128 px, tubelet 1  | 4 x 256 x 4                  |
| cpu   | 1 layer, d_model 64, state 64    | from scratch, 2 layers x 64, 128 px, tubelet 2   | 2 x 128 x 4                  |
| debug | 1 layer, d_model 16, state 16    | from scratch, 1 layer x 32, 16 px, tubelet 2     | 2 x 32 x 2                   |

Parameters (``size_parameter_counts``, variant ``full``): paper 359.6 M (ViT-L 303.9 M, DiT 53.7 M, Mamba-3 1.02 M,
video tokens 0.92 M, state 0.07 M); small 9.34 M (DiT 6.94 M, V-JEPA 1.93 M); debug 0.09 M.

The paper fixes the Mamba state (128), z_a (256), the DiT (8 x 512 x 8), H = 10, L = 5 and K = 3; the action
encoder's depth and width, z_s and the state-MLP width are our choices (the paper does not give them).
``small`` is the CPU default: at 128 px each 16 px patch covers 32 x 32 px of the 256 px renders (an 8 x 8 grid per
frame, 960 visual tokens over 3 views x 5 frames), tubelet 1 keeps all five frames as separate token slices, and one
chunk (vision + 10 Euler steps, batch 1) takes well under the chunk's own 333 ms on one CPU core
(``bench/bench_model.py`` measures it); 64 px would leave a 4 x 4 grid, too coarse to localise a small moving object.
``cpu`` is the recipe that trains for many epochs on two cores: the same structure (Mamba-3, V-JEPA 2,
state MLP, adaLN + cross-attention DiT) at the same 128 px input as ``small``, with tubelet 2 (each token's patch
embedding sees two consecutive frames, so a frame-to-frame change is one convolution away; 192 tokens per view),
narrow layers and a 2-block DiT; ``bench/bench_train.py`` measures its speed against ``small`` side by side.
``debug`` uses tubelet 2 on purpose, so the tests exercise the 5 -> 6 frame padding.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from dynagrasp_data.features import ACTION_DIM, CAMERAS, HISTORY, HORIZON, STATE_DIM
from dynagrasp_data.registry import Registry, UnknownNameError

#: the video encoder's per-frame inputs (``VideoEncoderConfig.motion``)
MOTIONS = ("none", "diff")


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class ActionEncoderConfig:
    """Mamba-3 encoder of the normalised base chunk (see ``mamba3.py``)."""

    d_model: int = 256
    d_state: int = 128  # N, the Mamba state size (the paper's 128)
    expand: int = 2  # d_inner = expand * d_model
    headdim: int = 64  # P; heads = d_inner / headdim
    n_layers: int = 2
    out_dim: int = 256  # z_a
    rope_fraction: float = 0.5  # fraction of the state dimensions that rotate (the complex-valued part)
    trapezoidal: bool = True  # False: l_t = 1, the exponential-Euler (Mamba-2-style) update
    dt_min: float = 1e-3
    dt_max: float = 1e-1
    a_floor: float = 1e-4  # -A >= a_floor

    def __post_init__(self) -> None:
        _positive("action", d_model=self.d_model, d_state=self.d_state, expand=self.expand, headdim=self.headdim,
                  n_layers=self.n_layers, out_dim=self.out_dim, dt_min=self.dt_min, a_floor=self.a_floor)
        if (self.expand * self.d_model) % self.headdim:
            raise ValueError(f"action: expand * d_model = {self.expand * self.d_model} is not a multiple of "
                             f"headdim {self.headdim}")
        if not 0 < self.rope_fraction <= 1 or self.num_angles < 1:
            raise ValueError(f"action.rope_fraction must be in (0, 1] and rotate >= 1 pair of the {self.d_state} "
                             f"state dims, got {self.rope_fraction!r}")
        if not self.dt_min < self.dt_max:
            raise ValueError(f"action: dt_min {self.dt_min!r} must be < dt_max {self.dt_max!r}")

    @property
    def num_angles(self) -> int:
        """Rotation angles per step: each rotates one pair of state dimensions."""
        return int(self.d_state * self.rope_fraction) // 2


@dataclass(frozen=True)
class StateEncoderConfig:
    """MLP on the 9-D normalised robot state: 9 -> hidden -> SiLU -> out_dim (z_s)."""

    hidden: int = 256
    out_dim: int = 256

    def __post_init__(self) -> None:
        _positive("state", hidden=self.hidden, out_dim=self.out_dim)


@dataclass(frozen=True)
class VideoEncoderConfig:
    """V-JEPA 2 video encoder (transformers' ``VJEPA2Model``; see ``video.py``).

    ``pretrained``: a hub id or local path for ``VJEPA2Model.from_pretrained``; then the architecture fields below
    must describe that checkpoint (checked on load), which also lets the parameter count run on the meta device
    without the checkpoint. ``pretrained=None``: a model of that architecture is trained from scratch.
    """

    pretrained: str | None = None
    hidden_size: int = 1024
    num_layers: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 16
    crop_size: int = 256
    tubelet_size: int = 2
    num_views: int = len(CAMERAS)  # K
    num_frames: int = HISTORY  # L
    #: control steps between consecutive history frames: frames t - (L-1) * stride, ..., t - stride, t. The paper's
    #: history is the last L frames (stride 1, 133 ms); over that window a 0.06-0.11 m/s ball moves 0.8-1.5 px at
    #: 128 px, so a larger stride (a deviation from the paper) widens the motion the encoder can see.
    frame_stride: int = 1
    #: what each frame gives the encoder: ``none``, its RGB (the paper); ``diff``, its RGB and its difference from the
    #: oldest frame of the history (6 channels; a deviation from the paper for from-scratch encoders): the target's
    #: displacement over the window as a signed image, which an encoder that reads only RGB was measured to ignore
    motion: str = "none"
    frozen: bool = False  # True: no gradients into the V-JEPA backbone, kept in eval mode

    def __post_init__(self) -> None:
        _positive("video", hidden_size=self.hidden_size, num_layers=self.num_layers, num_heads=self.num_heads,
                  mlp_ratio=self.mlp_ratio, patch_size=self.patch_size, crop_size=self.crop_size,
                  tubelet_size=self.tubelet_size, num_views=self.num_views, num_frames=self.num_frames,
                  frame_stride=self.frame_stride)
        if self.crop_size % self.patch_size:
            raise ValueError(f"video.crop_size {self.crop_size} is not a multiple of patch_size {self.patch_size}")
        if self.motion not in MOTIONS:
            raise ValueError(f"video.motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.motion != "none" and self.pretrained is not None:
            raise ValueError(f"video.motion {self.motion!r} needs a from-scratch encoder: the pretrained V-JEPA 2 "
                             f"{self.pretrained!r} reads 3-channel RGB; use --motion none with it")
        if self.motion == "diff" and self.num_frames < 2:
            raise ValueError("video.motion 'diff' needs a history of at least 2 frames")
        if self.hidden_size % self.num_heads or self.hidden_size // self.num_heads < 6:
            raise ValueError(f"video: hidden_size {self.hidden_size} / num_heads {self.num_heads} must be a whole "
                             "head size >= 6 (V-JEPA's 3-D RoPE splits each head in three)")

    @property
    def in_channels(self) -> int:
        """Channels per frame at the patch embedding: 3 (RGB), 6 with ``motion="diff"``."""
        return 6 if self.motion == "diff" else 3

    @property
    def padded_frames(self) -> int:
        """Frames after padding the clip to a multiple of the tubelet by repeating its last frame."""
        return -(-self.num_frames // self.tubelet_size) * self.tubelet_size

    @property
    def window(self) -> int:
        """Control steps the history spans, newest frame included: (L - 1) * stride + 1."""
        return (self.num_frames - 1) * self.frame_stride + 1

    @property
    def tokens_per_view(self) -> int:
        return (self.padded_frames // self.tubelet_size) * (self.crop_size // self.patch_size) ** 2


@dataclass(frozen=True)
class DiTConfig:
    """Flow DiT over the H action tokens (see ``dit.py``)."""

    depth: int = 8
    width: int = 512
    heads: int = 8
    mlp_ratio: float = 4.0
    freq_dim: int = 256  # sinusoidal flow-time features before the time MLP

    def __post_init__(self) -> None:
        _positive("dit", depth=self.depth, width=self.width, heads=self.heads, mlp_ratio=self.mlp_ratio)
        if self.width % self.heads:
            raise ValueError(f"dit.width {self.width} is not a multiple of heads {self.heads}")
        if self.freq_dim < 2 or self.freq_dim % 2:
            raise ValueError(f"dit.freq_dim must be even and >= 2, got {self.freq_dim!r}")


@dataclass(frozen=True)
class Variant:
    """An ablation of DynaWM. ``start``: where the flow starts, Gaussian noise or the normalised base chunk.

    With ``start="base"`` and the DiT's zero-initialised output layer, the velocity at step 0 of training is exactly
    zero, so an untrained model returns the base chunk unchanged (do-no-harm by construction), and sampling is
    deterministic (no noise is drawn)."""

    name: str
    description: str
    vision: bool = True  # video tokens in cross-attention (else a learned null token)
    action_encoder: bool = True  # z_a from Mamba-3 (else a learned token)
    start: Literal["noise", "base"] = "noise"


VARIANTS: Registry[Variant] = Registry("DynaWM variant")
for _v in (
    Variant("residual", "base chunk (Mamba-3) + video (V-JEPA 2) + state; the flow starts at the base chunk, so step 0 "
            "of training returns the base (do-no-harm)", start="base"),
    Variant("full", "base chunk (Mamba-3) + video (V-JEPA 2) + state; flow from noise (the paper's regeneration)"),
    Variant("no-vision", "no video: cross-attention to one learned null token", vision=False),
    Variant("direct-start", "video (V-JEPA 2) + state, no action encoder; the flow starts from the normalised base "
            "chunk (paper Table 4b; do-no-harm like residual); the default: measured best here (docs/results.md)",
            action_encoder=False, start="base"),
    Variant("no-base-chunk", "vision + state only: z_a is a learned token", action_encoder=False),
):
    VARIANTS.add(_v.name, _v)

#: The variant ``train`` builds unless told otherwise: the one that raised its base most in closed loop here, chosen
#: on validation seeds (docs/results.md), against the paper's Table 4b.
DEFAULT_VARIANT = "direct-start"


@dataclass(frozen=True)
class DynaWMConfig:
    size: str = "custom"  # the SIZES name it came from (provenance only)
    variant: str = DEFAULT_VARIANT
    horizon: int = HORIZON
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM
    action: ActionEncoderConfig = field(default_factory=ActionEncoderConfig)
    state: StateEncoderConfig = field(default_factory=StateEncoderConfig)
    video: VideoEncoderConfig = field(default_factory=VideoEncoderConfig)
    dit: DiTConfig = field(default_factory=DiTConfig)
    flow_steps: int = 10  # Euler steps at inference
    norm_eps: float = 1e-6  # floor of the normaliser's std

    def __post_init__(self) -> None:
        try:
            VARIANTS.get(self.variant)
        except UnknownNameError as e:
            raise ValueError(str(e)) from None
        _positive("config", horizon=self.horizon, action_dim=self.action_dim, state_dim=self.state_dim,
                  flow_steps=self.flow_steps, norm_eps=self.norm_eps)
        for name, cls in (("action", ActionEncoderConfig), ("state", StateEncoderConfig), ("video", VideoEncoderConfig),
                          ("dit", DiTConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"config.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")

    @property
    def variant_spec(self) -> Variant:
        return VARIANTS.get(self.variant)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DynaWMConfig:
        d = dict(d)
        parts = {"action": ActionEncoderConfig, "state": StateEncoderConfig, "video": VideoEncoderConfig, "dit": DiTConfig}
        for name, part in parts.items():
            if name in d:
                d[name] = part(**d[name])
        return cls(**d)


SIZES: Registry[DynaWMConfig] = Registry("DynaWM size")
SIZES.add("paper", DynaWMConfig(
    size="paper",
    action=ActionEncoderConfig(d_model=256, d_state=128, headdim=64, n_layers=2, out_dim=256),
    state=StateEncoderConfig(hidden=256, out_dim=256),
    video=VideoEncoderConfig(pretrained="facebook/vjepa2-vitl-fpc64-256", hidden_size=1024, num_layers=24, num_heads=16,
                             patch_size=16, crop_size=256, tubelet_size=2),
    dit=DiTConfig(depth=8, width=512, heads=8),
))
SIZES.add("small", DynaWMConfig(
    size="small",
    action=ActionEncoderConfig(d_model=128, d_state=128, headdim=32, n_layers=2, out_dim=256),
    state=StateEncoderConfig(hidden=128, out_dim=128),
    video=VideoEncoderConfig(pretrained=None, hidden_size=192, num_layers=4, num_heads=3, patch_size=16, crop_size=128,
                             tubelet_size=1),
    dit=DiTConfig(depth=4, width=256, heads=4),
))
SIZES.add("cpu", DynaWMConfig(
    size="cpu",
    action=ActionEncoderConfig(d_model=64, d_state=64, headdim=32, n_layers=1, out_dim=128),
    state=StateEncoderConfig(hidden=64, out_dim=64),
    video=VideoEncoderConfig(pretrained=None, hidden_size=64, num_layers=2, num_heads=2, mlp_ratio=2.0, patch_size=16,
                             crop_size=128, tubelet_size=2),
    dit=DiTConfig(depth=2, width=128, heads=4),
))
SIZES.add("debug", DynaWMConfig(
    size="debug",
    action=ActionEncoderConfig(d_model=16, d_state=16, headdim=8, n_layers=1, out_dim=16),
    state=StateEncoderConfig(hidden=16, out_dim=16),
    video=VideoEncoderConfig(pretrained=None, hidden_size=32, num_layers=1, num_heads=2, patch_size=8, crop_size=16,
                             tubelet_size=2),
    dit=DiTConfig(depth=2, width=32, heads=2, freq_dim=32),
))


def make_config(size: str = "small", variant: str = DEFAULT_VARIANT, frame_stride: int | None = None,
                motion: str | None = None, video_weights: str | None = None, **overrides: Any) -> DynaWMConfig:
    """The ``size`` config with ``variant``, the video history's ``frame_stride`` and ``motion`` input (None: the
    size's), its video encoder's starting weights (``video_weights``: None, the size's; ``"random"``, its architecture
    with random weights; else a local path or hub id of a V-JEPA 2 checkpoint of that architecture) and any top-level
    field overrides (validated)."""
    cfg = SIZES.get(size)
    video = {k: v for k, v in (("frame_stride", frame_stride), ("motion", motion)) if v is not None}
    if video_weights is not None:
        video["pretrained"] = None if video_weights == "random" else str(video_weights)
    if video:
        overrides["video"] = dataclasses.replace(cfg.video, **video)
    return dataclasses.replace(cfg, variant=VARIANTS.get(variant).name, **overrides)
