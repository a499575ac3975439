"""Optional episode videos (the ``video`` extra: ``pip install 'aegis_gym[video]'``)."""

from __future__ import annotations

import importlib.util
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from aegis_gym.checks import count

MISSING_IMAGEIO = (
    "output.video=true needs imageio and imageio-ffmpeg (pip install 'aegis_gym[video]'); "
    "the run goes on without videos"
)


def video_support() -> str | None:
    """``None`` when videos can be written, else the message saying what to install."""
    if importlib.util.find_spec("imageio") is None:
        return MISSING_IMAGEIO
    return None


class VideoRecorder:
    """Stream RGB frames into an MP4 file.

    A writer failure (a missing codec, a full disk) never ends the episode: the recorder stops,
    keeps the error in :attr:`error` and warns once.

    Args:
        path: the ``.mp4`` file to write.
        fps: frames per second (SafeLIBERO's control rate is 20 Hz).
    """

    def __init__(self, path: str | os.PathLike, fps: int = 20) -> None:
        self.path = Path(path)
        self.fps = count("fps", fps)
        self.frames = 0
        self.error = ""
        self._writer: Any = None

    def add(self, frame: np.ndarray | None) -> None:
        """Append one (H, W, 3) uint8 frame; ``None`` (an env without ``render_mode``) is ignored."""
        if frame is None or self.error:
            return
        try:
            if self._writer is None:
                import imageio.v2 as imageio

                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._writer = imageio.get_writer(self.path, fps=self.fps, macro_block_size=1)
            self._writer.append_data(np.asarray(frame, dtype=np.uint8))
            self.frames += 1
        except Exception as error:  # noqa: BLE001 - a video is a by-product, never the episode's failure
            self.error = f"{type(error).__name__}: {error}"
            warnings.warn(f"video {self.path} stopped: {self.error}", stacklevel=2)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
