"""Camera frames resized to the resolution the policy consumes, on uint8, where the samples are made.

A policy that takes 96x96 images from a 200x200 store would otherwise receive, collate, augment and
mix 4.3x the pixels it uses, and resize them in float in the training step, in the main process.
:func:`resize_frames` does it once per sample instead (in the DataLoader's workers when
``num_workers > 0``), with the filter of the policy's :class:`~robobert.policy.vision.ImagePreprocessor`
(bilinear, antialiased when shrinking) on uint8: about a hundred times faster on a CPU than the float
path, and within one grey level of it.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def resize_frames(frames: np.ndarray, size: int | None) -> np.ndarray:
    """``(To, H, W, 3) uint8`` -> ``(To, size, size, 3) uint8``; unchanged when ``size`` is None or H = W = size."""
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (To, H, W, 3), got shape {frames.shape}")
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
    y = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False,
                      antialias=size < max(frames.shape[1:3]))
    return np.ascontiguousarray(y.permute(0, 2, 3, 1).numpy())


def resize_labels(labels: np.ndarray, hw: tuple[int, int], size: int | None) -> np.ndarray:
    """Object labels ``(To, K, 3)`` rows ``(x, y, state)`` in pixel coordinates of ``hw`` = (H, W) images ->
    the same rows for the images :func:`resize_frames` makes at ``size`` (x, y scaled; state kept)."""
    if size is None or tuple(hw) == (size, size):
        return labels
    out = np.array(labels, dtype=np.float32, copy=True)
    out[..., 0] *= size / hw[1]
    out[..., 1] *= size / hw[0]
    return out
