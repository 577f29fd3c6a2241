"""Run-time state of one rollout: the observation history and the receding-horizon action queue."""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np
import torch


@dataclasses.dataclass
class Frame:
    """One observation: camera frames ``{cam: (H, W, 3)}``, proprio ``(P,)`` or None, and its encoded
    image tokens ``{cam: (1, 1, N, D)}`` once computed (each frame is encoded at most once)."""

    images: dict[str, torch.Tensor]
    proprio: torch.Tensor | None
    tokens: dict[str, torch.Tensor] | None = None


class Session:
    """History of the last To frames (padded at the start by repeating the first frame), the queue of
    planned raw actions, the current instruction and its language-connector output (computed at the
    instruction's first plan, reused by the later ones), and counters (``plans``, ``encoded_frames``)."""

    def __init__(self, n_obs_steps: int, generator: torch.Generator | None = None):
        self.n_obs_steps = n_obs_steps
        self.generator = generator
        self.frames: deque[Frame] = deque(maxlen=n_obs_steps)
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
        if not self.frames:
            self.frames.extend([frame] * self.n_obs_steps)
        else:
            self.frames.append(frame)
