"""Rollout videos (GIF or MP4) of evaluation chains, written frame by frame with imageio.

Each frame is the static camera's image with the current instruction printed in a caption strip
below it. MP4 goes through imageio's PyAV plugin (H.264); GIF through Pillow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robobert._optional import require_module


def caption(frame: np.ndarray, text: str, lines: int = 2) -> np.ndarray:
    """``(H, W, 3) uint8`` -> ``(H + 12 * lines, W, 3) uint8``: ``text`` wrapped in a dark strip below."""
    import textwrap

    from PIL import Image, ImageDraw

    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"a video frame must be (H, W, 3), got {frame.shape}")
    h, w, _ = frame.shape
    wrapped = textwrap.wrap(text, width=max(1, w // 6))[:lines]
    canvas = Image.new("RGB", (w, h + 12 * lines + 2), (20, 20, 20))
    canvas.paste(Image.fromarray(frame.astype(np.uint8)), (0, 0))
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(wrapped):
        draw.text((2, h + 1 + 12 * i), line, fill=(235, 235, 235))
    return np.asarray(canvas)


class VideoRecorder:
    """A frame sink for :func:`robobert.evaluate.rollout.run_chain` that streams to a video file.

    Args:
        path: ``.gif`` or ``.mp4`` file to write.
        fps: playback rate of the kept frames.
        stride: keep one frame in ``stride`` (the simulator runs at 30 Hz; GIFs get large).
    """

    def __init__(self, path: str | Path, fps: int = 15, stride: int = 2) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".gif", ".mp4"):
            raise ValueError(f"video must be .gif or .mp4, got {self.path.name}")
        if stride < 1 or fps < 1:
            raise ValueError("fps and stride must be positive")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps, self.stride, self.frames = fps, stride, 0
        self._seen = 0
        self._writer = None
        self._suffix = suffix

    def _open(self):
        if self._suffix == ".gif":
            iio2 = require_module("imageio.v2", "video", "writing rollout videos")
            return iio2.get_writer(self.path, mode="I", duration=1.0 / self.fps, loop=0)
        iio3 = require_module("imageio.v3", "video", "writing rollout videos")
        writer = iio3.imopen(self.path, "w", plugin="pyav")
        writer.init_video_stream("libx264", fps=self.fps)
        return writer

    def __call__(self, frame: np.ndarray, sentence: str) -> None:
        self._seen += 1
        if (self._seen - 1) % self.stride:
            return
        image = caption(frame, sentence)
        if self._suffix == ".mp4":  # H.264 wants even sizes
            image = image[: image.shape[0] // 2 * 2, : image.shape[1] // 2 * 2]
        if self._writer is None:
            self._writer = self._open()
        if self._suffix == ".gif":
            self._writer.append_data(image)
        else:
            self._writer.write_frame(np.ascontiguousarray(image))
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
