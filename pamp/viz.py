"""Rendering helpers: frames from a physics, mp4 writing."""

from __future__ import annotations

import pathlib
from typing import Iterable

import numpy as np


def render_frame(physics, camera: str | int = "robot/follow", height: int = 480, width: int = 640) -> np.ndarray:
    """An RGB frame (needs ``MUJOCO_GL=egl`` on headless machines)."""
    return physics.render(height=height, width=width, camera_id=camera)


def write_video(path: str | pathlib.Path, frames: Iterable[np.ndarray], fps: int = 30) -> pathlib.Path:
    """Writes RGB frames to an mp4 (H.264 through imageio-ffmpeg)."""
    import imageio.v2 as imageio

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as writer:
        for frame in frames:
            writer.append_data(np.asarray(frame))
    return path
