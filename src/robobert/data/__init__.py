"""Datasets: CALVIN's on-disk format, the fast store, training windows, language pools, augmentations.

    from robobert.data import DataConfig, build_datasets, Augmenter, convert
    convert("task_ABC_D/training", "store_abc", scenes=("A", "B", "C"))
    train_ds, val_ds = build_datasets(DataConfig(path="store_abc"), language="standard")
    stats = train_ds.action_stats
"""

from robobert.data.augment import Augmenter
from robobert.data.calvin import CalvinSource, read_annotations
from robobert.data.config import AugmentConfig, DataConfig
from robobert.data.convert import convert, plan_conversion
from robobert.data.datasets import SourceFrames, build_datasets
from robobert.data.language import LanguagePool, standard_sentence
from robobert.data.sources import (Annotation, DataError, FrameSpec, Source, detect_source, open_source,
                                   register_source, source_formats)
from robobert.data.stats import action_stats
from robobert.data.store import Store, StoredAnnotation, is_store
from robobert.data.synthetic import SyntheticSpec, make_calvin_dataset
from robobert.data.windows import WindowDataset, split_by_episode, window_index

__all__ = [
    "Annotation", "AugmentConfig", "Augmenter", "CalvinSource", "DataConfig", "DataError", "FrameSpec",
    "LanguagePool", "Source", "SourceFrames", "Store", "StoredAnnotation", "SyntheticSpec", "WindowDataset",
    "action_stats", "build_datasets", "convert", "detect_source", "is_store", "make_calvin_dataset",
    "open_source", "plan_conversion", "read_annotations", "register_source", "source_formats",
    "split_by_episode", "standard_sentence", "window_index",
]
