"""Write the three views of a rollout as a PNG (one frame) or an MP4 (a short rollout)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynagrasp_data.features import FPS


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
