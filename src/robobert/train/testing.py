"""A micro training setup for tests of every area: a synthetic store, a tiny BERT, a RunConfig.

    from robobert.train.testing import micro_setup, micro_run_config
    setup = micro_setup(tmp_path)                       # store + tiny BERT folders (a few seconds)
    cfg = micro_run_config(setup, tmp_path / "run", steps=6)
    result = train(cfg, progress=False)                 # seconds on a CPU
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from robobert.data import DataConfig, SyntheticSpec, convert, make_calvin_dataset
from robobert.policy.testing import make_tiny_bert, make_tiny_clip, micro_config
from robobert.train.config import RunConfig, StageConfig, TrainConfig
from robobert.train.recipe import align_data_with_policy


@dataclasses.dataclass
class MicroSetup:
    store: Path
    bert: Path
    clip: Path


def micro_setup(folder: str | Path, n_episodes: int = 4, frames_per_episode: int = 40, static_size: int = 32,
                gripper_size: int = 24) -> MicroSetup:
    """Write a small synthetic CALVIN-format dataset (square cameras of ``static_size`` / ``gripper_size``
    pixels), convert it to a store, save a tiny random BERT and a tiny random CLIP ViT (for
    ``micro_run_config(..., vision="clip")``)."""
    folder = Path(folder)
    src = make_calvin_dataset(folder / "calvin", SyntheticSpec(n_episodes=n_episodes,
                                                               frames_per_episode=frames_per_episode,
                                                               static_size=static_size, gripper_size=gripper_size,
                                                               full_keys=False))
    convert(src, folder / "store", progress=False, workers=1)
    return MicroSetup(store=folder / "store", bert=make_tiny_bert(folder / "bert"),
                      clip=make_tiny_clip(folder / "clip"))


def micro_run_config(setup: MicroSetup, out: str | Path, *, recipe: str = "two-stage", steps: int = 6,
                     batch_size: int = 4, checkpoint_every: int = 3, vision: str = "conv",
                     **train_overrides) -> RunConfig:
    """A RunConfig over ``setup`` with the policy area's micro policy (``vision`` "conv" or "clip", the
    latter a tiny ViT whose leading block stage 1 freezes); every stage gets the same TrainConfig
    (``steps`` optimizer steps, short warm-up, no TensorBoard, CSV every step)."""
    tc = TrainConfig(**{"steps": steps, "batch_size": batch_size, "warmup_steps": 2, "lr": 1e-3,
                        "checkpoint_every": checkpoint_every, "log_every": 1, "val_batches": 1,
                        "tensorboard": False, **train_overrides})
    cfg = RunConfig(out=str(out), recipe=recipe, policy=micro_config(text_encoder_path=setup.bert, vision=vision,
                                                                    vision_path=setup.clip),
                    data=DataConfig(path=str(setup.store)),
                    stage1=StageConfig(freeze="stage1", language="standard", train=tc),
                    stage2=StageConfig(freeze="stage2", language="natural", train=tc),
                    direct=StageConfig(freeze="direct", language="natural", train=tc))
    return align_data_with_policy(cfg)
