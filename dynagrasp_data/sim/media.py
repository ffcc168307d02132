"""Write the three views of a rollout as a PNG (one frame) or an MP4 (a short rollout, or an evaluation episode
frame by frame: :class:`RolloutVideo`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynagrasp_data.features import CAMERAS, FPS


def save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)


def save_mp4(path: Path, frames: list[np.ndarray], fps: int = FPS) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264", plugin="pyav")


def render_preview(task: str, seed: int, out: Path, steps: int = 90, quality: bool = False, settle: int = 15) -> Path:
    """Render ``task`` at ``seed``: ``.png`` -> the tiled views after ``settle`` steps of the target's motion;
    ``.mp4`` -> ``steps`` control steps with the arm holding still (the target moves on its own)."""
    from dynagrasp_data.sim.env import make_env

    suffix = out.suffix.lower()
    if suffix not in (".png", ".mp4"):
        raise ValueError(f"--out must end in .png or .mp4, got {out.name!r}")
    env = make_env(task, quality=quality, render_images=False)
    try:
        env.reset(seed=seed)
        hold = np.zeros(7)
        if suffix == ".png":
            for _ in range(settle):
                env.step(hold)
            save_png(out, env.render())
        else:
            frames = [env.render()]
            for _ in range(steps):
                env.step(hold)
                frames.append(env.render())
            save_mp4(out, frames)
    finally:
        env.close()
    return out


def tile(obs: dict) -> np.ndarray:
    """The three views of an observation side by side."""
    return np.concatenate([obs["pixels"][c] for c in CAMERAS], axis=1)  # (256, 768, 3)


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45) -> None:
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


class RolloutVideo:
    """An H.264 MP4 written frame by frame (nothing buffered), finished with an end card marking the outcome."""

    END_FRAMES = 20
    BORDER = 8

    def __init__(self, path: Path, title: str):
        import av

        self.final_stem = path.with_suffix("")
        self.path = path.with_name(path.stem + "-running.mp4")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.title = title
        self.container = av.open(str(self.path), "w", format="mp4")
        self.stream = self.container.add_stream("libx264", rate=FPS)
        self.stream.pix_fmt = "yuv420p"
        self.stream.options = {"preset": "veryfast", "crf": "23"}
        self.last: np.ndarray | None = None
        self.n = 0

    def _write(self, img: np.ndarray) -> None:
        import av

        if self.n == 0:
            self.stream.height, self.stream.width = img.shape[:2]
        for packet in self.stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            self.container.mux(packet)
        self.n += 1

    def add(self, obs: dict, info: dict) -> None:
        img = tile(obs).copy()
        _text(img, f"{self.title}  step {info['step']}", (6, 16))
        self.last = img
        self._write(img)

    def finish(self, success: bool) -> Path:
        card = self.last.copy()
        color = (0, 200, 0) if success else (220, 0, 0)
        b = self.BORDER
        card[:b], card[-b:], card[:, :b], card[:, -b:] = color, color, color, color
        _text(card, "SUCCESS" if success else "FAILURE", (card.shape[1] // 2 - 60, card.shape[0] // 2), 1.0)
        for _ in range(self.END_FRAMES):
            self._write(card)
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        final = self.final_stem.with_name(self.final_stem.name + ("-success.mp4" if success else "-failure.mp4"))
        self.path.replace(final)
        return final

    def abort(self) -> None:
        self.container.close()
        self.path.unlink(missing_ok=True)
