"""Training: the paper's two-stage behaviour-cloning recipe on Hugging Face Accelerate.

    from robobert.train import RunConfig, train
    from robobert.policy import make_preset
    from robobert.data import DataConfig
    cfg = RunConfig(out="runs/tiny", recipe="two-stage", policy=make_preset("tiny"),
                    data=DataConfig(path="store"))
    result = train(align_data_with_policy(cfg))      # -> TrainResult; result.policy_dir is loadable
    result = train(load_run_config("runs/tiny"), resume=True)   # continue a stopped run

Stage 1: standard language, vision frozen but for its last block; stage 2: starts from stage 1's EMA
weights with a fresh optimizer and warm-up, everything unfrozen, natural language; ``direct``: one
natural-language stage with everything unfrozen. See docs/train.md.
"""

from robobert._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    ".checkpoint": ["CheckpointError", "latest_checkpoint"],
    ".config": ["RunConfig", "StageConfig", "TrainConfig"],
    ".ema": ["EMA", "EMAConfig", "ema_decay"],
    ".recipe": ["RUN_CONFIG", "TrainResult", "align_data_with_policy", "check_run_config", "load_run_config",
        "train"],
    ".trainer": ["NonFiniteLossError", "StageResult", "run_stage"],
})
