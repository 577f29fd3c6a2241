"""Datasets: CALVIN's on-disk format, the fast store, training windows, language pools, augmentations.

    from robobert.data import DataConfig, build_datasets, Augmenter, convert
    from robobert.policy import make_preset
    convert("task_ABC_D/training", "store_abc", scenes=("A", "B", "C"))
    train_ds, val_ds = build_datasets(DataConfig(path="store_abc"), make_preset("tiny"), language="standard")
    stats = train_ds.action_stats
"""

from robobert._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    ".augment": ["Augmenter"],
    ".calvin": ["CalvinSource", "read_annotations"],
    ".config": ["AugmentConfig", "DataConfig", "WindowShape"],
    ".convert": ["convert", "plan_conversion"],
    ".datasets": ["SourceFrames", "build_datasets"],
    ".language": ["LanguagePool", "standard_sentence"],
    ".sources": ["Annotation", "DataError", "FrameSpec", "Source", "register_source"],
    ".formats": ["detect_source", "open_source", "source_formats"],
    ".stats": ["action_stats"],
    ".store": ["Store", "StoredAnnotation", "is_store"],
    ".synthetic": ["SyntheticSpec", "make_calvin_dataset"],
    ".windows": ["WindowDataset", "split_by_episode", "window_index"],
})
