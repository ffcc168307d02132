"""DynaWM: A_hat = g(A_base, V, s), a conditional flow over the H x 7 action chunk.

Flow-matching convention (the paper's, used everywhere in this package): flow time tau in [0, 1], tau = 1 is data.
    x_tau = tau * x1 + (1 - tau) * x0,   target velocity u = x1 - x0,
x1 the normalised demonstrated chunk, x0 ~ N(0, I) (or, for ``direct-start``, the normalised base chunk). Inference
integrates dx/dtau = v(x, tau) with Euler steps from tau = 0 to tau = 1. (lerobot's pi0 / SmolVLA use the opposite
convention, t = 1 is noise, and integrate from t = 1 down to 0.)

Normalisation convention: ``Normalizer`` (x - mean) / std per dimension; actions (the base chunk, the demonstrated
chunk and the flow's samples) share one action normaliser, the state has its own. ``generate`` returns action units.

Pipeline of one chunk:
    z_a = E_a(norm(A_base))   Mamba-3 at the last valid step         (b, 256)
    z_s = E_s(norm(s))        MLP                                     (b, d_s)
    Z_v = E_v(V)              V-JEPA 2 tokens of K views              (b, K * N, D)
    c0  = [z_a; z_s]          -> adaLN-Zero of every DiT block (with the flow-time embedding)
    v_theta(x_tau, tau | c0, Z_v)  the flow DiT; Z_v enters through cross-attention
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from dynagrasp_data.files import file_sha256
from dynagrasp_data.model.config import SIZES, VARIANTS, DynaWMConfig, StateEncoderConfig
from dynagrasp_data.model.dit import Context, FlowDiT
from dynagrasp_data.model.mamba3 import ActionEncoder
from dynagrasp_data.model.normalizer import Normalizer
from dynagrasp_data.policies.base import DamagedCheckpointError

CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"
#: beside them: each file's size and sha256, checked whenever the checkpoint is loaded
MANIFEST_FILE, MANIFEST_FORMAT = "manifest.json", "dynawm-manifest/1"
CHECKPOINT_FORMAT = "dynawm/1"


class StateEncoder(nn.Module):
    """E_s: normalised state (b, 9) -> z_s (b, out_dim)."""

    def __init__(self, cfg: StateEncoderConfig, state_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(state_dim, cfg.hidden), nn.SiLU(), nn.Linear(cfg.hidden, cfg.out_dim))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(state)  # (b, out_dim)


def _check_finite(name: str, x: torch.Tensor) -> None:
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")


class DynaWM(nn.Module):
    def __init__(self, config: DynaWMConfig, video_backbone_config: dict[str, Any] | None = None):
        super().__init__()
        self.config = config
        self.variant = VARIANTS.get(config.variant)
        cfg, width = config, config.dit.width
        self.action_norm = Normalizer(cfg.action_dim, cfg.norm_eps, "action normalizer")
        self.state_norm = Normalizer(cfg.state_dim, cfg.norm_eps, "state normalizer")
        if self.variant.action_encoder:
            self.action_encoder: ActionEncoder | None = ActionEncoder(cfg.action, cfg.action_dim)
            self.null_action = None
        else:  # z_a replaced by one learned token
            self.action_encoder = None
            self.null_action = nn.Parameter(torch.zeros(cfg.action.out_dim))
        self.state_encoder = StateEncoder(cfg.state, cfg.state_dim)
        if self.variant.vision:
            from dynagrasp_data.model.video import VideoEncoder

            self.video_encoder = VideoEncoder(cfg.video, width, video_backbone_config)
            self.null_video = None
        else:  # cross-attention to one learned null token
            self.video_encoder = None
            self.null_video = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.dit = FlowDiT(cfg.dit, cfg.horizon, cfg.action_dim, cfg.action.out_dim + cfg.state.out_dim)

    # ------------------------------------------------------------------------------------------- normalisation

    def fit_normalizers(self, base_chunks: torch.Tensor, actions: torch.Tensor, states: torch.Tensor) -> None:
        """Action stats from the cached base chunks and the demonstrated chunks together; state stats from states."""
        self.action_norm.fit(base_chunks, actions)
        self.state_norm.fit(states)

    # ------------------------------------------------------------------------------------------- conditioning

    @property
    def dtype(self) -> torch.dtype:
        return self.dit.x_embedder.weight.dtype

    def _check_inputs(self, base_chunk: torch.Tensor, video: torch.Tensor | None, state: torch.Tensor) -> None:
        cfg = self.config
        if base_chunk.ndim != 3 or base_chunk.shape[1:] != (cfg.horizon, cfg.action_dim):
            raise ValueError(f"base_chunk must be (batch, {cfg.horizon}, {cfg.action_dim}), got {tuple(base_chunk.shape)}")
        if state.shape != (base_chunk.shape[0], cfg.state_dim):
            raise ValueError(f"state must be ({base_chunk.shape[0]}, {cfg.state_dim}), got {tuple(state.shape)}")
        _check_finite("base_chunk", base_chunk)
        _check_finite("state", state)
        if self.variant.vision:
            if video is None:
                raise ValueError(f"variant {self.variant.name!r} needs video")
            if video.shape[0] != base_chunk.shape[0]:
                raise ValueError(f"video batch {video.shape[0]} != base_chunk batch {base_chunk.shape[0]}")

    def condition(
        self, base_chunk: torch.Tensor, video: torch.Tensor | None, state: torch.Tensor, base_is_pad: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, Context, torch.Tensor]:
        """(c0 (b, C), cross-attention context, normalised base chunk (b, H, A)) for one batch of chunks.

        ``base_chunk`` (b, H, A) in action units, ``video`` (b, K, L, 3, H, W) (None for ``no-vision``), ``state``
        (b, 9); ``base_is_pad`` (b, H), True = padded (a suffix), only for the Mamba-3 readout step.
        """
        c0, context, base, _ = self._condition(base_chunk, video, state, base_is_pad)
        return c0, context, base

    def _condition(self, base_chunk: torch.Tensor, video: torch.Tensor | None, state: torch.Tensor,
                   base_is_pad: torch.Tensor | None) -> tuple[torch.Tensor, Context, torch.Tensor, torch.Tensor | None]:
        """:meth:`condition` and the video encoder's tokens (b, K*N, D) (None without vision)."""
        self._check_inputs(base_chunk, video, state)
        b = base_chunk.shape[0]
        base = self.action_norm.normalize(base_chunk.to(self.dtype))  # (b, H, A)
        if self.action_encoder is not None:
            z_a = self.action_encoder(base, base_is_pad)  # (b, d_a)
        else:
            z_a = self.null_action.expand(b, -1)  # (b, d_a)
        z_s = self.state_encoder(self.state_norm.normalize(state.to(self.dtype)))  # (b, d_s)
        c0 = torch.cat((z_a, z_s), dim=-1)  # (b, d_a + d_s)
        if self.video_encoder is not None:
            tokens = self.video_encoder(video)  # (b, K*N, D)
            seen = tokens
        else:
            tokens = self.null_video.expand(b, -1, -1)  # (b, 1, D)
            seen = None
        return c0, self.dit.encode_context(tokens), base, seen

    # ------------------------------------------------------------------------------------------- training

    def loss(
        self,
        base_chunk: torch.Tensor,
        video: torch.Tensor | None,
        state: torch.Tensor,
        action: torch.Tensor,
        action_is_pad: torch.Tensor | None = None,
        base_is_pad: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        return_tokens: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        """Flow-matching MSE between predicted and target velocity, averaged over unpadded action steps.

        ``action`` (b, H, A) is the demonstrated chunk in action units; ``action_is_pad`` (b, H) is True where the
        demonstration ran past the episode end (lerobot's ``action_is_pad``); those steps carry no loss.
        ``return_tokens``: also return the video encoder's tokens (b, K*N, D) (None without vision), for an
        auxiliary loss on them (``train --aux-target``).
        """
        if action.shape != base_chunk.shape:
            raise ValueError(f"action must have the base chunk's shape {tuple(base_chunk.shape)}, got {tuple(action.shape)}")
        _check_finite("action", action)
        c0, context, base, tokens = self._condition(base_chunk, video, state, base_is_pad)  # (b, C), ctx, (b, H, A)
        x1 = self.action_norm.normalize(action.to(self.dtype))  # (b, H, A)  data, tau = 1
        if self.variant.start == "base":
            x0 = base  # (b, H, A)
        else:
            x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype, device=x1.device)  # (b, H, A)  tau = 0
        tau = torch.rand(x1.shape[0], generator=generator, dtype=x1.dtype, device=x1.device)  # (b,)
        t = tau[:, None, None]  # (b, 1, 1)
        x_tau = t * x1 + (1 - t) * x0  # (b, H, A)
        u = x1 - x0  # (b, H, A)
        v = self.dit(x_tau, tau, c0, context)  # (b, H, A)
        err = (v - u).pow(2).mean(dim=-1)  # (b, H)
        if action_is_pad is None:
            loss = err.mean()
        else:
            keep = (~action_is_pad).to(err.dtype)  # (b, H)
            loss = (err * keep).sum() / keep.sum().clamp_min(1.0)
        return (loss, tokens) if return_tokens else loss

    # ------------------------------------------------------------------------------------------- inference

    @torch.no_grad()
    def generate(
        self,
        base_chunk: torch.Tensor,
        video: torch.Tensor | None,
        state: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        base_is_pad: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The regenerated chunk (b, H, A) in action units: ``steps`` (default 10) Euler steps from tau = 0 to 1.

        Noise-start variants start from ``noise`` (broadcast to (b, H, A)) when given, else from a draw of
        ``generator``; base-start variants start from the normalised base chunk and ignore both."""
        steps = self.config.flow_steps if steps is None else steps
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps!r}")
        c0, context, base = self.condition(base_chunk, video, state, base_is_pad)  # (b, C), ctx, (b, H, A)
        if self.variant.start == "base":
            x = base  # (b, H, A)
        elif noise is not None:
            x = noise.to(base.dtype).expand_as(base)  # (b, H, A)
        else:
            x = torch.randn(base.shape, generator=generator, dtype=base.dtype, device=base.device)  # (b, H, A)
        dt = 1.0 / steps
        for i in range(steps):
            tau = torch.full((x.shape[0],), i * dt, dtype=x.dtype, device=x.device)  # (b,)
            x = x + dt * self.dit(x, tau, c0, context)  # (b, H, A)
        if self.variant.start == "base":  # the base chunk plus the de-normalised displacement: exactly the base
            out = base_chunk.to(x.dtype) + (x - base) * self.action_norm.std.to(x.dtype)  # (b, H, A)  when the flow is 0
        else:
            out = self.action_norm.unnormalize(x)  # (b, H, A)
        if not torch.isfinite(out).all():
            raise FloatingPointError("DynaWM generated NaN or inf actions")
        return out

    # ------------------------------------------------------------------------------------------- checkpoints

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` (config, V-JEPA config, format) and ``model.safetensors`` (weights + normaliser stats)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "video_backbone_config": self.video_encoder.backbone_config if self.video_encoder is not None else None,
        }
        (directory / CONFIG_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
        save_file({k: v.detach().contiguous() for k, v in self.state_dict().items()}, str(directory / WEIGHTS_FILE))
        files = {f: {"size": (directory / f).stat().st_size, "sha256": file_sha256(directory / f)}
                 for f in (CONFIG_FILE, WEIGHTS_FILE)}
        (directory / MANIFEST_FILE).write_text(json.dumps({"format": MANIFEST_FORMAT, "files": files}, indent=2))
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str | torch.device = "cpu") -> DynaWM:
        directory = Path(directory)
        if not (directory / CONFIG_FILE).is_file() or not (directory / WEIGHTS_FILE).is_file():
            raise FileNotFoundError(f"{directory} is not a DynaWM checkpoint (needs {CONFIG_FILE} and {WEIGHTS_FILE})")
        check_manifest(directory)
        meta = read_config(directory)
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{directory}: checkpoint format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
        # the V-JEPA architecture comes from the saved config, its weights from this checkpoint (nothing is downloaded)
        model = cls(DynaWMConfig.from_dict(meta["config"]), video_backbone_config=meta["video_backbone_config"])
        try:
            state = load_file(str(directory / WEIGHTS_FILE), device=str(device))
        except Exception as e:  # safetensors raises its own error type for a truncated or garbled file
            raise DamagedCheckpointError(f"{directory / WEIGHTS_FILE} is unreadable ({type(e).__name__}): restore the "
                                         "checkpoint, or train it again") from None
        model.load_state_dict(state, strict=True)
        return model.to(device)


# ----------------------------------------------------------------------------------------------- parameter counts


def parameter_counts(model: DynaWM) -> dict[str, int]:
    """Parameters per component (and total, trainable)."""

    def n(module: nn.Module | nn.Parameter | None) -> int:
        if module is None:
            return 0
        if isinstance(module, nn.Parameter):
            return module.numel()
        return sum(p.numel() for p in module.parameters())

    video = model.video_encoder
    counts = {
        "action_encoder": n(model.action_encoder),
        "state_encoder": n(model.state_encoder),
        "video_backbone": n(video.backbone) if video is not None else 0,
        "video_tokens": n(video) - n(video.backbone) if video is not None else 0,
        "null_tokens": n(model.null_action) + n(model.null_video),
        "dit": n(model.dit),
    }
    counts["total"] = n(model)
    counts["trainable"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    if counts["total"] != sum(v for k, v in counts.items() if k not in ("total", "trainable")):
        raise RuntimeError(f"parameter_counts does not cover every parameter: {counts}")
    return counts


def size_parameter_counts(size: str, variant: str = "full") -> dict[str, int]:
    """``parameter_counts`` of a size from the table, instantiated on the meta device (nothing allocated or
    downloaded: a pretrained video encoder is counted from the architecture its config states)."""
    cfg = dataclasses.replace(SIZES.get(size), variant=VARIANTS.get(variant).name)
    cfg = dataclasses.replace(cfg, video=dataclasses.replace(cfg.video, pretrained=None))
    with torch.device("meta"):
        return parameter_counts(DynaWM(cfg))


def format_parameter_counts(counts: dict[str, int]) -> str:
    return "  ".join(f"{k} {v / 1e6:.3f}M" for k, v in counts.items())


# ---------------------------------------------------------------------------------------------- finding one
class MissingDynaWMError(FileNotFoundError):
    """No DynaWM checkpoint where ``--dynawm`` points; the message says what was looked for."""


#: Where a checkpoint may sit inside a ``dynagrasp train`` run directory, in order of preference: a run's
#: ``checkpoints/best`` (chosen by closed-loop validation on the validation seeds) before its ``checkpoints/last``.
RUN_SUBDIRS = ("model", "checkpoint", "final", "best", "last", "checkpoints/best", "checkpoints/last")


def _is_dynawm_dir(d: Path) -> bool:
    """Whether ``d`` is a DynaWM checkpoint directory; one with both files whose config cannot be read is an error
    (never passed over for another checkpoint)."""
    if not ((d / CONFIG_FILE).is_file() and (d / WEIGHTS_FILE).is_file()):
        return False
    meta = read_config(d)
    return isinstance(meta, dict) and meta.get("format") == CHECKPOINT_FORMAT


def read_config(d: Path) -> dict:
    try:
        return json.loads((d / CONFIG_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DamagedCheckpointError(f"{d / CONFIG_FILE} is unreadable ({type(e).__name__}): restore the checkpoint, or "
                                     "train it again") from None


def check_manifest(d: Path) -> None:
    """The checkpoint's files against its ``manifest.json`` (size, sha256; written by :meth:`DynaWM.save_pretrained`):
    :class:`DamagedCheckpointError` naming the first that differs. A checkpoint saved without one is not checked."""
    m = d / MANIFEST_FILE
    if not m.is_file():
        return
    try:
        files = json.loads(m.read_text())["files"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
        raise DamagedCheckpointError(f"{m} is unreadable: restore the checkpoint, or train it again") from None
    for name, want in files.items():
        f = d / name
        if not f.is_file() or f.stat().st_size != want["size"] or file_sha256(f) != want["sha256"]:
            raise DamagedCheckpointError(f"{f} is not the file {MANIFEST_FILE} lists (missing, another size or another "
                                         "sha256): the checkpoint is damaged; restore it, or train it again")


def find_dynawm_dir(path: str | Path, flag: str = "--dynawm") -> Path:
    """The DynaWM checkpoint directory (``config.json`` of format ``dynawm/1`` + ``model.safetensors``) at ``path``:
    ``path`` itself, one of :data:`RUN_SUBDIRS` of a run directory, or the only checkpoint anywhere below it. Messages
    name ``flag``, the option it came from."""
    p = Path(path)
    if not p.exists():
        raise MissingDynaWMError(f"{flag} {p} does not exist; point it at a DynaWM checkpoint directory or a "
                                 "`dynagrasp train` run directory")
    if not p.is_dir():
        raise MissingDynaWMError(f"{flag} {p} is a file; point it at a directory")
    for sub in ("", *RUN_SUBDIRS):
        if _is_dynawm_dir(p / sub):
            return p / sub if sub else p
    found = sorted({c.parent for c in p.rglob("config.json") if _is_dynawm_dir(c.parent)})
    if len(found) == 1:
        return found[0]
    if found:
        shown = ", ".join(str(f) for f in found[:6])
        raise MissingDynaWMError(f"{flag} {p} holds {len(found)} DynaWM checkpoints ({shown}); point it at one")
    raise MissingDynaWMError(f"{flag} {p} holds no DynaWM checkpoint (a directory with config.json of format "
                             f"'dynawm/1' and model.safetensors, itself or in {', '.join(RUN_SUBDIRS)})")
