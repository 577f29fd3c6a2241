"""``build_datasets``: the training and validation datasets of a store, and a raw-source backend.

``build_datasets(cfg, policy, language=...)`` opens the store at ``cfg.path``, keeps the annotations of
``cfg.scenes``, holds out episodes for validation, builds the language pool from the *training*
annotations (minus the exclusion list) and returns two :class:`WindowDataset` whose windows are the
policy's (its cameras, To and T: :meth:`WindowShape.of`).
:class:`SourceFrames` serves the same samples straight from a source's per-frame files (as the
official code reads CALVIN), which is slow and exists for comparison and small datasets.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from robobert.data.config import DataConfig, LanguageMode, WindowShape
from robobert.data.convert import plan_conversion
from robobert.data.language import LanguagePool
from robobert.data.sources import DataError, Source, match_scenes
from robobert.data.stats import action_stats, proprio_stats
from robobert.data.store import Store, StoredAnnotation, is_store
from robobert.data.windows import WindowDataset, split_by_episode, window_index


class SourceFrames:
    """A :class:`~robobert.data.windows.FrameTable` over a source, reading one file per frame.

    Rows are the source frames inside annotated windows, in the order the store would hold them.
    The last ``cache_frames`` decoded frames are kept, so one sample decodes each frame once.
    """

    def __init__(self, source: Source, scenes: tuple[str, ...] = (), cache_frames: int = 64) -> None:
        self.source = source
        self.cameras = tuple(source.cameras)
        self.objects = tuple(source.label_objects() or ())
        self.frame_ids, records = plan_conversion(source, scenes)
        self.annotations = [StoredAnnotation(**r) for r in records]
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cache_frames = cache_frames

    def _frame(self, row: int) -> dict[str, np.ndarray]:
        frame = self._cache.get(row)
        if frame is None:
            frame = self.source.read_frame(int(self.frame_ids[row]))
            self._cache[row] = frame
            if len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
        return frame

    def get(self, key: str, start: int, stop: int) -> np.ndarray:
        return np.stack([self._frame(r)[key] for r in range(start, stop)])

    @functools.cached_property
    def action_stats(self) -> dict[str, np.ndarray]:
        """Computed on first use by reading every frame (the store computes them at conversion)."""
        return action_stats(self.get("actions", 0, len(self.frame_ids)))

    @functools.cached_property
    def proprio_stats(self) -> dict[str, np.ndarray]:
        """``proprio_mean``/``proprio_std`` of ``robot_obs``, computed on first use by reading every frame."""
        return proprio_stats(self.get("robot_obs", 0, len(self.frame_ids)))


def _select_scenes(store: Store, annotations: list[StoredAnnotation], scenes: tuple[str, ...]
                   ) -> list[StoredAnnotation]:
    if not scenes:
        return annotations
    chosen = match_scenes(store.manifest.get("scenes") or None, scenes, str(store.path))
    kept = [a for a in annotations if a.scene in chosen]
    if not kept:
        raise DataError(f"{store.path}: no annotations in scenes {list(scenes)}")
    return kept


def make_pool(annotations: Iterable[StoredAnnotation], language: LanguageMode, exclude: Iterable[str]) -> LanguagePool:
    """The language pool of ``annotations`` (their ``(task, sentence)`` pairs)."""
    return LanguagePool([(a.task, a.sentence) for a in annotations], language, exclude)


def _open_store(path: str | Path) -> Store:
    path = Path(path)
    if path.exists() and not is_store(path) and not (path / "manifest.json").exists():
        raise DataError(f"{path} is not a converted store; run `robobert convert {path} STORE` first")
    return Store(path)


def _split(cfg: DataConfig) -> tuple[Store, list[StoredAnnotation], Store, list[StoredAnnotation]]:
    """``(store, training annotations, validation store, validation annotations)`` of ``cfg``."""
    if not cfg.path:
        raise DataError("DataConfig.path is empty: point it to a store written by `robobert convert`")
    store = _open_store(cfg.path)
    anns = _select_scenes(store, store.annotations, tuple(cfg.scenes))
    if cfg.val_path:
        # a separate validation store (e.g. CALVIN's validation/ split of scene D) is used whole:
        # ``scenes`` selects the training scenes only
        val_store = _open_store(cfg.val_path)
        return store, anns, val_store, list(val_store.annotations)
    tr, va = split_by_episode(anns, cfg.val_fraction, cfg.seed)
    return store, [anns[i] for i in tr], store, [anns[i] for i in va]


def _frames(annotations: Iterable[StoredAnnotation]) -> int:
    """Distinct store rows covered by the annotation windows (overlapping windows counted once)."""
    covered, end = 0, -1
    for a in sorted(annotations, key=lambda a: a.start):
        if a.end > end:
            covered += a.end - max(a.start, end + 1) + 1
            end = a.end
    return covered


def describe_data(cfg: DataConfig, policy: WindowShape | Any) -> str:
    """Two lines naming where training and validation samples come from: annotated frames,
    annotations and windows of each (what ``robobert train`` prints before it starts); ``policy``: the
    PolicyConfig (or :class:`WindowShape`) whose windows are counted."""
    shape = WindowShape.of(policy)
    store, train_anns, val_store, val_anns = _split(cfg)

    def part(anns: list[StoredAnnotation]) -> str:
        windows = len(window_index(anns, shape.n_obs_steps, shape.horizon, cfg.window_end))
        return f"{_frames(anns):,} frames ({len(anns):,} annotations, {windows:,} windows)"

    lines = [f"training data: {part(train_anns)} of {store.path}"
             + (f", scenes {list(cfg.scenes)}" if cfg.scenes else "")]
    calvin = (store.manifest.get("source") or {}).get("format") == "calvin"
    if cfg.val_path:
        lines.append(f"validation data: {part(val_anns)} of {val_store.path}")
    elif val_anns:
        lines.append(f"validation data: {part(val_anns)} held out of the training store (val_fraction "
                     f"{cfg.val_fraction})" + ("; for CALVIN the documented choice is the dataset's own "
                                               "validation/ folder, converted and passed as --val-data"
                                               if calvin else ""))
    else:
        lines.append("validation data: none" + (" (for CALVIN: convert the dataset's validation/ folder and "
                                                 "pass it as --val-data)" if calvin else ""))
    return "\n".join(lines)


def build_datasets(cfg: DataConfig, policy: WindowShape | Any, language: LanguageMode = "standard",
                   exclude: Iterable[str] = ()) -> tuple[WindowDataset, WindowDataset | None]:
    """``(train, val)`` datasets of the store at ``cfg.path`` (``val`` is None when nothing is held out),
    cut for ``policy``: a :class:`robobert.policy.PolicyConfig` (its cameras, To and T) or a :class:`WindowShape`.

    ``exclude`` adds sentences (e.g. evaluation sentences) to ``cfg.exclude_sentences``; excluded
    sentences never appear as instructions, in training or validation.
    """
    shape = WindowShape.of(policy)
    store, train_anns, val_store, val_anns = _split(cfg)
    excluded = tuple(cfg.exclude_sentences) + tuple(exclude)
    common = dict(cameras=shape.cameras, n_obs_steps=shape.n_obs_steps, horizon=shape.horizon,
                  window_end=cfg.window_end, use_proprio=cfg.use_proprio, proprio_indices=cfg.proprio_indices,
                  image_sizes=cfg.image_sizes)
    if cfg.use_proprio and "robot_obs" not in store.keys:
        raise DataError(f"{store.path}: has no robot_obs; set DataConfig.use_proprio=False")
    mirror = dict(mirror_prob=cfg.augment.mirror_prob if cfg.augment.mirror else 0.0,
                  mirror_signs=cfg.augment.mirror_action_signs)
    train = WindowDataset(store, train_anns, make_pool(train_anns, language, excluded), **common, **mirror,
                          boundary_frames=cfg.boundary_frames, boundary_repeats=cfg.boundary_repeats)
    if len(train) == 0:
        raise DataError(f"{store.path}: no training window fits n_obs_steps={shape.n_obs_steps}, "
                        f"horizon={shape.horizon}, window_end='{cfg.window_end}'")
    val = None
    if val_anns:
        val = WindowDataset(val_store, val_anns, make_pool(val_anns, language, excluded), **common)
    return train, val
