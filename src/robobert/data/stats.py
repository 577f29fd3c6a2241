"""Per-dimension action statistics (min, max, mean, std) for the policy's normalisation."""

from __future__ import annotations

import numpy as np

STAT_KEYS = ("min", "max", "mean", "std")


def proprio_stats(robot_obs: np.ndarray) -> dict[str, np.ndarray]:
    """``{"proprio_mean", "proprio_std"}`` (each ``(P,) float32``) of ``robot_obs`` ``(N, P)``, the
    statistics the policy standardises its proprioception with (a constant column gets std 1)."""
    from robobert.policy.normalize import safe_std

    stats = action_stats(robot_obs)
    return {"proprio_mean": stats["mean"], "proprio_std": safe_std(stats["std"]).astype(np.float32)}


def action_stats(actions: np.ndarray, chunk: int = 65536) -> dict[str, np.ndarray]:
    """Statistics of ``actions`` ``(N, A)`` over the first axis, each ``(A,) float32``.

    Accumulates in float64 chunk by chunk, so a memory-mapped array is read once without copying it
    whole. ``std`` is the population standard deviation.
    """
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise ValueError(f"action_stats needs a non-empty (N, A) array, got shape {actions.shape}")
    n, a = actions.shape
    lo = np.full(a, np.inf)
    hi = np.full(a, -np.inf)
    total = np.zeros(a)
    for i in range(0, n, chunk):
        x = np.asarray(actions[i:i + chunk], dtype=np.float64)
        if not np.isfinite(x).all():
            raise ValueError(f"actions {i}..{i + len(x) - 1} contain NaN or infinite values")
        lo = np.minimum(lo, x.min(0))
        hi = np.maximum(hi, x.max(0))
        total += x.sum(0)
    mean = total / n
    sq = np.zeros(a)
    for i in range(0, n, chunk):
        x = np.asarray(actions[i:i + chunk], dtype=np.float64)
        sq += ((x - mean) ** 2).sum(0)
    std = np.sqrt(sq / n)
    return {"min": lo.astype(np.float32), "max": hi.astype(np.float32),
            "mean": mean.astype(np.float32), "std": std.astype(np.float32)}


def stats_to_json(stats: dict[str, np.ndarray]) -> dict[str, list[float]]:
    return {k: [float(v) for v in np.asarray(stats[k]).reshape(-1)] for k in STAT_KEYS}


def stats_from_json(data: dict[str, list[float]]) -> dict[str, np.ndarray]:
    missing = [k for k in STAT_KEYS if k not in data]
    if missing:
        raise ValueError(f"action statistics lack {missing}")
    return {k: np.asarray(data[k], dtype=np.float32) for k in STAT_KEYS}
