"""Rollout videos (GIF or MP4) of evaluation chains, written frame by frame with imageio.

Each frame shows, side by side:

- the scene as a person would see it: the environment's ``render()`` (on the play table a separate
  render camera, 480x360 by default, that the policy never sees; ``--env calvin``: the static camera
  scaled up), scaled up without smoothing when it is smaller than :data:`MIN_VIEW_HEIGHT`;
- the policy's own cameras at their native size, scaled up by a whole factor without smoothing
  (nearest neighbour), so each of their pixels stays a sharp square;
- below, a caption: the chain and subtask index, the task, the step, the outcome once the subtask
  ends, the instruction wrapped in full, and the chain's tasks (green: done, red: failed, outlined:
  running, grey: not reached).

A frame's size is fixed per chain (GIF and MP4 need one size): the caption is as tall as the longest
of the chain's instructions needs. MP4 goes through imageio's PyAV plugin (H.264), streamed frame by
frame; a GIF through Pillow, which writes it at the end from frames kept as 256-colour palette images
(about 0.3 MB each at 676x444: a chain's worth is held in memory).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from robobert._optional import require_module

MIN_VIEW_HEIGHT = 300   # a smaller scene view (e.g. CALVIN's 200x200 static camera) is scaled up to at least this
FONT_SIZE = 14
SMALL_FONT_SIZE = 11
PAD = 6
GAP = 4
BACKGROUND = (24, 24, 24)
TEXT = (235, 235, 235)
DIM = (150, 150, 150)
GREEN = (60, 170, 90)
RED = (205, 65, 60)
HOLD_SECONDS = 0.8      # the last frame of a subtask, with its outcome, stays this long


@functools.lru_cache(maxsize=4)
def font(size: int = FONT_SIZE):
    """Pillow's default font at ``size`` px (FreeType), or its fixed bitmap font where FreeType is missing."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):  # Pillow < 10.1 or no FreeType
        return ImageFont.load_default()


def text_width(text: str, fnt: Any) -> float:
    return float(fnt.getlength(text))


def wrap_text(text: str, width: int, fnt: Any = None) -> list[str]:
    """``text`` split into lines no wider than ``width`` pixels, every word kept (a word wider than a line is
    broken into pieces): ``" ".join(lines)`` gives back the text with its runs of whitespace collapsed."""
    fnt = fnt or font()
    lines: list[str] = []
    line = ""
    for word in text.split():
        while text_width(word, fnt) > width and len(word) > 1:  # break an over-long word
            cut = max(1, max(i for i in range(1, len(word) + 1) if text_width(word[:i], fnt) <= width or i == 1))
            if line:
                lines.append(line)
                line = ""
            lines.append(word[:cut])
            word = word[cut:]
        candidate = f"{line} {word}" if line else word
        if line and text_width(candidate, fnt) > width:
            lines.append(line)
            line = word
        else:
            line = candidate
    if line:
        lines.append(line)
    return lines


def upscale_nearest(image: np.ndarray, factor: int) -> np.ndarray:
    """``(H, W, 3)`` -> ``(factor * H, factor * W, 3)``: every pixel repeated, no smoothing."""
    if factor < 1:
        raise ValueError(f"scale factor must be >= 1, got {factor}")
    image = np.asarray(image)
    return image if factor == 1 else np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def _check_image(name: str, image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"video frame {name!r} must be (H, W, 3), got {image.shape}")
    return image.astype(np.uint8, copy=False)


@dataclass
class Caption:
    """What the caption says: chain ``chain`` with ``tasks``; subtask ``index`` (0-based) with ``sentence``
    at ``step``; ``outcomes`` of the finished subtasks (True: success); ``ended`` once subtask ``index``
    has its outcome."""

    chain: int
    tasks: Sequence[str]
    index: int = 0
    sentence: str = ""
    step: int = 0
    max_steps: int | None = None
    outcomes: list[bool] = field(default_factory=list)

    @property
    def ended(self) -> bool:
        return len(self.outcomes) > self.index

    def status(self) -> tuple[str, tuple[int, int, int]]:
        """The headline and its colour."""
        n = len(self.tasks)
        task = self.tasks[self.index] if self.index < n else ""
        limit = f"/{self.max_steps}" if self.max_steps else ""
        head = f"chain {self.chain}  ·  subtask {self.index + 1}/{n}: {task}  ·  step {self.step}{limit}"
        if not self.ended:
            return head, TEXT
        if self.outcomes[self.index]:
            return f"{head}  ·  SUCCESS", GREEN
        return f"{head}  ·  FAILED", RED

    def instruction(self) -> str:
        return f"\u201c{self.sentence}\u201d"


class FrameLayout:
    """Where everything goes in one chain's frames (fixed size for the whole video).

    Args:
        view_shape: ``(H, W)`` of the environment's ``render()``.
        cameras: camera name -> ``(H, W)`` of the policy's images, top to bottom in the side column.
        sentences: every instruction of the chain (the caption is as tall as the longest needs).
        tasks: the chain's tasks.
    """

    def __init__(self, view_shape: tuple[int, int], cameras: Mapping[str, tuple[int, int]],
                 sentences: Sequence[str], tasks: Sequence[str]) -> None:
        vh, vw = int(view_shape[0]), int(view_shape[1])
        self.view_scale = max(1, -(-MIN_VIEW_HEIGHT // vh))  # ceil
        vh, vw = vh * self.view_scale, vw * self.view_scale
        self.view_box = (0, 0, vw, vh)  # x, y, w, h
        self.cameras = {k: (int(h), int(w)) for k, (h, w) in cameras.items()}
        native = sum(h for h, _ in self.cameras.values())
        # one whole factor for all cameras (their relative sizes stay true), as large as the view's height allows
        self.camera_scale = max(1, vh // native) if native else 1
        self.camera_boxes: dict[str, tuple[int, int, int, int]] = {}
        y = 0
        col_w = max((w * self.camera_scale for _, w in self.cameras.values()), default=0)
        for name, (h, w) in self.cameras.items():
            self.camera_boxes[name] = (vw + GAP, y, w * self.camera_scale, h * self.camera_scale)
            y += h * self.camera_scale + GAP
        self.width = vw + (GAP + col_w if self.cameras else 0)
        self.images_height = max(vh, y - GAP if self.cameras else 0)
        self.text_width = self.width - 2 * PAD
        fnt = font()
        self.line_height = FONT_SIZE + 5
        self.instruction_lines = max((len(wrap_text(f"\u201c{s}\u201d", self.text_width, fnt)) for s in sentences),
                                     default=1)
        self.chip_rows = len(self.chips(tasks))
        chip_h = self.line_height + 2
        self.caption_top = self.images_height
        self.height = (self.images_height + PAD + self.line_height * (1 + self.instruction_lines) + PAD
                       + self.chip_rows * (chip_h + 3) + PAD)
        self.height += self.height % 2  # H.264 wants even sizes
        self.width += self.width % 2

    def chips(self, tasks: Sequence[str]) -> list[list[tuple[str, int]]]:
        """The chain's tasks as labelled chips flowed into rows: ``[[(label, width), ...], ...]``."""
        fnt = font(SMALL_FONT_SIZE + 1)
        rows: list[list[tuple[str, int]]] = [[]]
        x = 0
        for i, task in enumerate(tasks):
            label = f"{i + 1} {task}"
            w = int(text_width(label, fnt)) + 12
            if rows[-1] and x + w > self.text_width:
                rows.append([])
                x = 0
            rows[-1].append((label, w))
            x += w + 6
        return rows


def compose_frame(layout: FrameLayout, view: np.ndarray, cameras: Mapping[str, np.ndarray],
                  caption: Caption) -> np.ndarray:
    """One video frame ``(layout.height, layout.width, 3) uint8`` (see the module docstring)."""
    from PIL import Image, ImageDraw

    canvas = Image.new("RGB", (layout.width, layout.height), BACKGROUND)
    view = upscale_nearest(_check_image("view", view), layout.view_scale)
    x, y, w, h = layout.view_box
    if view.shape[:2] != (h, w):
        raise ValueError(f"the scene view is {view.shape[:2]} this chain, {(h, w)} before")
    canvas.paste(Image.fromarray(view), (x, y))
    draw = ImageDraw.Draw(canvas)
    small = font(SMALL_FONT_SIZE)
    for name, (x, y, w, h) in layout.camera_boxes.items():
        if name not in cameras:
            continue
        img = _check_image(name, cameras[name])
        if img.shape[:2] != layout.cameras[name]:
            raise ValueError(f"camera {name!r} is {img.shape[:2]} this step, {layout.cameras[name]} before")
        canvas.paste(Image.fromarray(upscale_nearest(img, layout.camera_scale)), (x, y))
        scale = f" (x{layout.camera_scale})" if layout.camera_scale > 1 else ""
        label = f"{name} {img.shape[0]}x{img.shape[1]}{scale}"
        draw.rectangle((x, y, x + int(text_width(label, small)) + 6, y + SMALL_FONT_SIZE + 4), fill=(0, 0, 0))
        draw.text((x + 3, y + 1), label, fill=TEXT, font=small)
    fnt = font()
    ty = layout.caption_top + PAD
    head, colour = caption.status()
    draw.text((PAD, ty), head, fill=colour, font=fnt)
    ty += layout.line_height
    for line in wrap_text(caption.instruction(), layout.text_width, fnt):
        draw.text((PAD, ty), line, fill=TEXT, font=fnt)
        ty += layout.line_height
    ty = layout.caption_top + PAD + layout.line_height * (1 + layout.instruction_lines) + PAD
    chip_font = font(SMALL_FONT_SIZE + 1)
    i = 0
    for row in layout.chips(caption.tasks):
        cx = PAD
        for label, w in row:
            if i < len(caption.outcomes):
                fill, outline, ink = (GREEN if caption.outcomes[i] else RED), None, (255, 255, 255)
            elif i == caption.index:
                fill, outline, ink = (60, 60, 60), TEXT, TEXT
            else:
                fill, outline, ink = (45, 45, 45), None, DIM
            draw.rounded_rectangle((cx, ty, cx + w, ty + layout.line_height + 2), radius=5, fill=fill,
                                   outline=outline, width=1)
            draw.text((cx + 6, ty + 3), label, fill=ink, font=chip_font)
            cx += w + 6
            i += 1
        ty += layout.line_height + 5
    return np.asarray(canvas)


class VideoRecorder:
    """A :class:`robobert.evaluate.rollout.FrameSink` that streams one chain's video to a file.

    Args:
        path: ``.gif`` or ``.mp4`` file to write.
        fps: playback rate of the kept frames.
        stride: keep one simulator step in ``stride`` (the simulator runs at 30 Hz: 3 at 10 fps plays in real
            time, and a GIF stores exactly 1/10 s per frame).
        max_steps: the step limit per subtask, shown beside the step.
    """

    def __init__(self, path: str | Path, fps: int = 10, stride: int = 3, max_steps: int | None = None) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".gif", ".mp4"):
            raise ValueError(f"video must be .gif or .mp4, got {self.path.name}")
        if stride < 1 or fps < 1:
            raise ValueError("fps and stride must be positive")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps, self.stride, self.max_steps = fps, stride, max_steps
        self.frames = 0
        self.caption: Caption | None = None
        self.layout: FrameLayout | None = None
        self._sentences: list[str] = []
        self._last: tuple[np.ndarray, dict[str, np.ndarray]] | None = None
        self._writer = None
        self._gif: list[Any] = []  # a GIF is written at close (Pillow writes all its frames at once)
        self._suffix = suffix

    # -- FrameSink -------------------------------------------------------------------------
    def begin_chain(self, index: int, tasks: Sequence[str], sentences: Sequence[str]) -> None:
        self.caption = Caption(index, tuple(tasks), max_steps=self.max_steps)
        self._sentences = list(sentences)
        self.layout = None

    def begin_subtask(self, index: int, task: str, sentence: str) -> None:
        cap = self._require_caption()
        cap.index, cap.sentence, cap.step = index, sentence, 0

    def frame(self, view: np.ndarray, obs: Mapping[str, Any], step: int) -> None:
        cap = self._require_caption()
        cap.step = step
        cameras = {k: np.asarray(v) for k, v in (obs.get("rgb_obs") or {}).items()}
        self._last = (view, cameras)
        if step % self.stride == 0:
            self._write(view, cameras)

    def end_subtask(self, success: bool, steps: int) -> None:
        cap = self._require_caption()
        cap.step = steps
        cap.outcomes.append(bool(success))
        if self._last is not None:
            for _ in range(max(1, round(HOLD_SECONDS * self.fps))):
                self._write(*self._last)

    # -- output ----------------------------------------------------------------------------
    def _require_caption(self) -> Caption:
        if self.caption is None:
            raise RuntimeError("VideoRecorder: begin_chain() must come first")
        return self.caption

    def _write(self, view: np.ndarray, cameras: Mapping[str, np.ndarray]) -> None:
        cap = self._require_caption()
        if self.layout is None:
            self.layout = FrameLayout(np.asarray(view).shape[:2], {k: v.shape[:2] for k, v in cameras.items()},
                                      self._sentences or [cap.sentence], cap.tasks)
        image = compose_frame(self.layout, view, cameras, cap)
        if self._suffix == ".gif":
            self._gif.append(_palette_frame(image))
        else:
            if self._writer is None:
                iio3 = require_module("imageio.v3", "video", "writing rollout videos")
                self._writer = iio3.imopen(self.path, "w", plugin="pyav")
                self._writer.init_video_stream("libx264", fps=self.fps)
            self._writer.write_frame(np.ascontiguousarray(image))
        self.frames += 1

    def close(self) -> None:
        """Finish the file (a GIF is written here, from its palette frames; an MP4 is streamed as it goes)."""
        if self._gif:
            # a GIF stores hundredths of a second; Pillow merges repeated frames into longer ones
            self._gif[0].save(self.path, format="GIF", save_all=True, append_images=self._gif[1:],
                              duration=10 * round(100 / self.fps), loop=0)
            self._gif = []
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _palette_frame(image: np.ndarray):
    """An RGB frame as a 256-colour palette image, as the GIF stores it (a third of the RGB frame's memory)."""
    from PIL import Image

    return Image.fromarray(image).quantize(colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
