"""Run-time state of one rollout: the observation history and the receding-horizon action queue.

:class:`History` is the one home of the episode-start padding (the first frame repeated until To frames
exist): the policy's own :class:`Session` and the server's per-robot session (``robobert.serve.session``)
both keep their frames in one. No torch is imported here, so the server's session stays torch-free.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import TYPE_CHECKING, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch

F = TypeVar("F")


class History(deque):
    """The last ``n_obs_steps`` (To) frames of an episode, oldest first; always To long once a frame was pushed.

    The first frame of an episode fills the whole window (it is repeated To times, the same object), so a
    planning window ``list(history)`` exists from the first step on. ``clear()`` starts a new episode.
    """

    def __init__(self, n_obs_steps: int):
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        super().__init__(maxlen=n_obs_steps)

    def push(self, frame: F) -> None:
        """Append ``frame`` (the newest); the first one of an episode is repeated to fill the window."""
        if not self:
            self.extend([frame] * self.maxlen)
        else:
            self.append(frame)


@dataclasses.dataclass
class Frame:
    """One observation: camera frames ``{cam: (H, W, 3)}``, proprio ``(P,)`` or None, and its encoded
    image tokens ``{cam: (1, 1, N, D)}`` once computed (each frame is encoded at most once)."""

    images: dict[str, torch.Tensor]
    proprio: torch.Tensor | None
    tokens: dict[str, torch.Tensor] | None = None


class Session:
    """History of the last To frames (a :class:`History`), the queue of planned raw actions, the current
    instruction and its language-connector output (computed at the instruction's first plan, reused by the
    later ones), and counters (``plans``, ``encoded_frames``)."""

    def __init__(self, n_obs_steps: int, generator: torch.Generator | None = None):
        self.n_obs_steps = n_obs_steps
        self.generator = generator
        self.frames: History = History(n_obs_steps)
        self.queue: deque[np.ndarray] = deque()
        self.instruction: str | None = None
        self.queries: tuple[torch.Tensor, torch.Tensor] | None = None  # connector output for the instruction
        self.plans = 0
        self.encoded_frames = 0

    def reset(self) -> None:
        """Forget history, queue and instruction (call before every new subtask)."""
        self.frames.clear()
        self.queue.clear()
        self.instruction = None
        self.queries = None

    def push(self, frame: Frame) -> None:
        self.frames.push(frame)
