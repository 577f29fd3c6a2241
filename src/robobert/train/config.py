"""Typed configs of a training run: the optimisation of one stage, the stages, the recipe.

``TrainConfig``  how one stage optimises (AdamW, learning rates, cosine warm-up, batch, clipping,
                 precision, EMA, checkpoint / validation / log cadence, seed).
``StageConfig``  one stage of the recipe: which parameters train (``freeze`` names the stage whose
                 :data:`STAGE_FREEZING` applies), which language pool feeds it, where its weights start
                 from, and its ``TrainConfig``.
``RunConfig``    everything a run needs: policy, data (with its augmentation config), the three stage
                 definitions and the recipe that picks among them. Saved as ``run_config.json`` in the run folder;
                 ``robobert train --resume --out RUN`` needs nothing else.

The paper's recipe: stage 1 trains on the "standard" language with the vision encoder frozen but for
its last block; stage 2 starts from stage 1's weights with a fresh optimiser and warm-up, unfreezes
everything the policy config unfreezes and trains on the standard *and* the natural sentences (the
paper's L in {standard, natural}; the authors' code samples both too). ``direct`` is the "NL.
directly" ablation: one stage on natural language from the start, everything unfrozen.
:func:`paper_recipe` is the whole ``--preset paper`` run: the paper where it speaks, the authors' code
where it is silent (every difference: docs/train.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from robobert.config import STAGES, Config, require
from robobert.data.config import AugmentConfig, DataConfig
from robobert.policy.configuration import PolicyConfig, make_preset
from robobert.policy.freezing import Freezing
from robobert.train.ema import EMAConfig

RECIPES = ("stage1", "stage2", "two-stage", "direct")

#: What each stage keeps frozen (the policy's own terms, :class:`robobert.policy.freezing.Freezing`):
#: stage 1 the vision encoder but for its last block (``vision.freeze_blocks``); stage 2 and ``direct``
#: nothing the policy config lets train (the text encoder stays frozen unless ``text.trainable``).
STAGE_FREEZING: dict[str, Freezing] = {"stage1": Freezing(vision="leading"), "stage2": Freezing(),
                                       "direct": Freezing()}


def recipe_stages(recipe: str) -> list[str]:
    """The stages recipe ``recipe`` runs, in order."""
    return {"stage1": ["stage1"], "stage2": ["stage2"], "two-stage": ["stage1", "stage2"], "direct": ["direct"]}[recipe]


def stage_freezing(stage: str) -> Freezing:
    """The :class:`Freezing` of training stage ``stage`` (ConfigError for a name that is not a stage)."""
    require(stage in STAGE_FREEZING, f"unknown training stage {stage!r}; known: {list(STAGES)}")
    return STAGE_FREEZING[stage]


@dataclasses.dataclass
class TrainConfig(Config):
    """Optimisation of one stage. ``steps`` counts optimizer steps (each of ``grad_accum`` micro-batches)."""

    steps: int = 1000
    epochs: float | None = None              # when set, steps = ceil(epochs * batches per epoch / grad_accum)
    max_steps: int | None = None             # cap on the (resolved) steps, e.g. for a dry run of a long recipe
    batch_size: int = 32                     # per process and micro-batch
    grad_accum: int = 1
    lr: float = 1e-4
    encoder_lr: float | None = None          # pretrained encoders (text, vision); None: same as lr
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    fused: Literal["auto", "on", "off"] = "auto"   # fused AdamW kernel (CUDA / recent CPU builds)
    schedule: Literal["cosine", "constant"] = "cosine"
    warmup_steps: int = 500
    min_lr_ratio: float = 0.0                # cosine floor, as a fraction of each group's lr
    grad_clip: float | None = 1.0            # max global grad norm; None: no clipping
    precision: Literal["auto", "fp32", "bf16"] = "auto"   # autocast; auto: bf16 on GPUs, fp32 on CPU
    ema: EMAConfig = dataclasses.field(default_factory=EMAConfig)
    checkpoint_every: int = 500              # optimizer steps; a checkpoint is always written at the end
    keep_checkpoints: int = 2                # most recent step checkpoints kept (the last good one always)
    val_every: int = 0                       # 0: validate only at the end
    val_batches: int = 4                     # held-out batches per validation pass
    log_every: int = 10
    num_workers: int = 0                     # DataLoader worker processes
    seed: int = 0
    tensorboard: bool = True
    wandb: bool = False
    find_unused_parameters: bool = False     # DDP option, for policies with conditionally used parts
    grounding_weight: float = 0.0            # weight of the object-grounding loss beside the action loss (policy
                                             # with a grounding head, store with object labels; else ignored)
    grounding_only_steps: int = 0            # the stage's first optimizer steps train the grounding loss alone
    grounding_frames: int = 0                # labelled still frames (data.grounding_frames) per micro-batch for the
                                             # grounding loss beside the batch's own labels (0: none)
    grounding_frames_mirror: float = 0.5     # probability that a grounding frame is shown left <-> right flipped
                                             # (valid for the play table's symmetric cameras; 0: never)
    condition_dropout: float = 0.0           # dropout on the fused features of the action head's condition (not
                                             # on the grounding positions beside them) in action steps (0: none)
    proprio_dropout: float = 0.0             # probability that a training sample's robot state is replaced by its
                                             # mean (0 once standardised), so the head also acts from the images
    diffusion_samples: int = 1               # noisy copies of each sample's action chunk (own noise and diffusion
                                             # step each) the head denoises per step, after one pass of the encoders
    instruction_contrast: float = 0.0        # weight of the instruction contrast (policy.instruction_contrast): the
                                             # connector keeps the pool's tasks apart (0: off)
    instruction_contrast_sentences: int = 32    # sentences of the stage's pool per micro-batch (all when fewer)
    instruction_contrast_temperature: float = 0.1

    def validate(self) -> None:
        require(self.steps >= 1, f"train.steps must be >= 1, got {self.steps}")
        require(self.epochs is None or self.epochs > 0, f"train.epochs must be positive, got {self.epochs}")
        require(self.max_steps is None or self.max_steps >= 1, f"train.max_steps must be >= 1, got {self.max_steps}")
        require(self.batch_size >= 1, f"train.batch_size must be >= 1, got {self.batch_size}")
        require(self.grad_accum >= 1, f"train.grad_accum must be >= 1, got {self.grad_accum}")
        require(self.lr > 0, f"train.lr must be positive, got {self.lr}")
        require(self.encoder_lr is None or self.encoder_lr >= 0, "train.encoder_lr must be >= 0")
        require(self.weight_decay >= 0, "train.weight_decay must be >= 0")
        require(all(0 <= b < 1 for b in self.betas), f"train.betas must lie in [0, 1), got {self.betas}")
        require(self.eps > 0, "train.eps must be positive")
        require(self.warmup_steps >= 0, "train.warmup_steps must be >= 0")
        require(0.0 <= self.min_lr_ratio <= 1.0, "train.min_lr_ratio must lie in [0, 1]")
        require(self.grad_clip is None or self.grad_clip > 0, "train.grad_clip must be positive or null")
        require(self.checkpoint_every >= 1, "train.checkpoint_every must be >= 1")
        require(self.keep_checkpoints >= 1, "train.keep_checkpoints must be >= 1")
        require(self.val_every >= 0 and self.val_batches >= 0, "train.val_every / val_batches must be >= 0")
        require(self.log_every >= 1, "train.log_every must be >= 1")
        require(self.num_workers >= 0, "train.num_workers must be >= 0")
        require(self.grounding_weight >= 0, f"train.grounding_weight must be >= 0, got {self.grounding_weight}")
        require(0 <= self.grounding_only_steps <= self.steps or self.epochs is not None,
                f"train.grounding_only_steps must be in [0, steps={self.steps}], got {self.grounding_only_steps}")
        require(self.grounding_only_steps == 0 or self.grounding_weight > 0,
                "train.grounding_only_steps needs train.grounding_weight > 0")
        require(self.grounding_frames >= 0, f"train.grounding_frames must be >= 0, got {self.grounding_frames}")
        require(0.0 <= self.grounding_frames_mirror <= 1.0,
                f"train.grounding_frames_mirror is a probability in [0, 1], got {self.grounding_frames_mirror}")
        require(self.grounding_frames == 0 or self.grounding_weight > 0,
                "train.grounding_frames needs train.grounding_weight > 0")
        require(0.0 <= self.proprio_dropout <= 1.0,
                f"train.proprio_dropout is a probability in [0, 1], got {self.proprio_dropout}")
        require(0.0 <= self.condition_dropout < 1.0,
                f"train.condition_dropout is a probability in [0, 1), got {self.condition_dropout}")
        require(self.diffusion_samples >= 1, f"train.diffusion_samples must be >= 1, got {self.diffusion_samples}")
        require(self.instruction_contrast >= 0, f"train.instruction_contrast must be >= 0, got {self.instruction_contrast}")
        require(self.instruction_contrast_sentences >= 2,
                f"train.instruction_contrast_sentences must be >= 2, got {self.instruction_contrast_sentences}")
        require(self.instruction_contrast_temperature > 0,
                f"train.instruction_contrast_temperature must be positive, got {self.instruction_contrast_temperature}")

    def resolve_steps(self, num_samples: int, world_size: int = 1) -> "TrainConfig":
        """This config with ``steps`` derived from ``epochs`` for a dataset of ``num_samples`` windows
        (kept when ``epochs`` is None), then capped at ``max_steps``. An epoch is
        ``num_samples // (batch_size * world_size)`` micro-batches."""
        steps = self.steps
        if self.epochs is not None:
            per_epoch = max(1, num_samples // (self.batch_size * world_size))
            steps = max(1, math.ceil(self.epochs * per_epoch / self.grad_accum))
        if self.max_steps is not None:
            steps = min(steps, self.max_steps)
        return self if steps == self.steps else self.replace(steps=steps)

    @property
    def samples_per_step(self) -> int:
        """Samples per optimizer step and process."""
        return self.batch_size * self.grad_accum


@dataclasses.dataclass
class StageConfig(Config):
    """One stage: ``freeze`` names the stage whose freezing it trains with (:data:`STAGE_FREEZING`, the
    policy's :class:`~robobert.policy.freezing.Freezing` in :attr:`freezing`); ``language`` the pool."""

    freeze: Literal["stage1", "stage2", "direct"] = "stage1"
    language: Literal["standard", "natural", "natural+standard"] = "standard"
    init_from: str | None = None             # a policy folder (weights only); None: fresh / previous stage
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    @property
    def freezing(self) -> Freezing:
        """What this stage keeps frozen (the argument of ``policy.freeze``)."""
        return stage_freezing(self.freeze)


def data_for_policy(data: DataConfig, policy: PolicyConfig) -> DataConfig:
    """A copy of ``data`` that loads what ``policy`` consumes: proprioception when it takes some, images
    shrunk to its input sizes as samples are made (``DataConfig.image_sizes``). The windows themselves
    (cameras, To, T) are not copied: ``build_datasets`` reads them from the policy config."""
    sizes = {c: policy.vision.size_for(c) for c in policy.cameras if policy.vision.size_for(c) is not None}
    return data.replace(use_proprio=policy.proprio_dim > 0, proprio_indices=policy.proprio_selection(),
                        image_sizes=sizes)


def _default_stage1() -> StageConfig:
    return StageConfig(freeze="stage1", language="standard")


def _default_stage2() -> StageConfig:
    return StageConfig(freeze="stage2", language="natural+standard")


def _default_direct() -> StageConfig:
    return StageConfig(freeze="direct", language="natural")


PaperSplit = Literal["ABCD", "ABC"]
#: The authors' stage-2 length per CALVIN split (epochs): 5 for ABCD->D, 15 for ABC->D.
PAPER_STAGE2_EPOCHS = {"ABCD": 5.0, "ABC": 15.0}


def paper_stages(split: PaperSplit = "ABCD") -> dict[str, StageConfig]:
    """The official RoboBERT optimisation: AdamW lr 2e-5, weight decay 1e-6, cosine schedule with 500
    warm-up steps, batch 64 per process, fp32, no gradient clipping, no EMA (the authors create one
    and never step it, so their checkpoints hold the raw weights); stage 1 for 10 epochs on the
    standard sentences, stage 2 for 5 (ABCD->D) or 15 (ABC->D) on the standard and natural ones.
    ``direct`` gets stage 1 + stage 2's epochs on natural sentences. Keys: stage1, stage2, direct."""
    require(split in PAPER_STAGE2_EPOCHS, f"unknown CALVIN split {split!r}; known: {list(PAPER_STAGE2_EPOCHS)}")
    stage2_epochs = PAPER_STAGE2_EPOCHS[split]

    def tc(epochs: float) -> TrainConfig:
        return TrainConfig(epochs=epochs, batch_size=64, lr=2e-5, weight_decay=1e-6, warmup_steps=500,
                           grad_clip=None, precision="fp32", ema=EMAConfig(enabled=False))

    return {"stage1": StageConfig(freeze="stage1", language="standard", train=tc(10.0)),
            "stage2": StageConfig(freeze="stage2", language="natural+standard", train=tc(stage2_epochs)),
            "direct": StageConfig(freeze="direct", language="natural", train=tc(10.0 + stage2_epochs))}


def paper_augment(split: PaperSplit = "ABCD") -> AugmentConfig:
    """The authors' augmentation scope per split. Every stage: colour jitter. ABCD: stage 1 adds a
    random resized crop (area 0.85-1, p 0.9), a rotation (up to 15 degrees, p 0.9) and salt-and-pepper;
    stage 2 salt-and-pepper; no mixup. ABC: stage 1 only the crop; stage 2 salt-and-pepper and robotic
    mixup (which the paper credits on ABC and the authors' code means to apply there, although as
    written it returns the batch unchanged). ``direct`` gets what either stage gets."""
    require(split in PAPER_STAGE2_EPOCHS, f"unknown CALVIN split {split!r}; known: {list(PAPER_STAGE2_EPOCHS)}")
    everywhere = ("stage1", "stage2", "direct")
    if split == "ABCD":
        scope = {"resized_crop": ("stage1", "direct"), "rotate": ("stage1", "direct"), "salt_pepper": everywhere}
    else:
        scope = {"resized_crop": ("stage1", "direct"), "salt_pepper": ("stage2", "direct"),
                 "mixup": ("stage2", "direct")}
    return AugmentConfig(salt_pepper=True, translate=False, color_jitter=True, resized_crop=True,
                         rotate=split == "ABCD", mixup=split == "ABC", scope=scope)


def paper_recipe(split: PaperSplit = "ABCD", **run_fields) -> "RunConfig":
    """The whole ``--preset paper`` run: the ``paper`` policy, :func:`paper_stages`, and the data as the
    authors cut it: windows whose 16 actions all lie inside the annotation (``window_end="drop"``),
    :func:`paper_augment`, and the whole training split for training (``val_fraction=0``: validation
    comes from ``data.val_path``, CALVIN's own ``validation/`` folder converted to a store)."""
    data = DataConfig(window_end="drop", val_fraction=0.0, augment=paper_augment(split))
    return RunConfig(policy=make_preset("paper"), data=data, **paper_stages(split), **run_fields)


@dataclasses.dataclass
class RunConfig(Config):
    """A whole training run, written to ``<out>/run_config.json``.

    ``recipe`` picks the stages: ``stage1`` -> [stage1]; ``stage2`` -> [stage2] (needs
    ``stage2.init_from``); ``two-stage`` -> [stage1, stage2] with stage 2 starting from stage 1's
    exported policy; ``direct`` -> [direct].
    """

    out: str = "runs/robobert"
    recipe: Literal["stage1", "stage2", "two-stage", "direct"] = "two-stage"
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    stage1: StageConfig = dataclasses.field(default_factory=_default_stage1)
    stage2: StageConfig = dataclasses.field(default_factory=_default_stage2)
    direct: StageConfig = dataclasses.field(default_factory=_default_direct)

    def validate(self) -> None:
        require(bool(self.out), "run.out (the run folder) must be set")
        if self.recipe == "stage2":
            require(self.stage2.init_from is not None,
                    "recipe 'stage2' needs stage2.init_from (a stage-1 policy folder): pass --init-from")
        require(self.stage1.freeze == "stage1", "stage1.freeze must be 'stage1'")
        require(self.stage2.freeze == "stage2", "stage2.freeze must be 'stage2'")
        require(self.direct.freeze == "direct", "direct.freeze must be 'direct'")

    def stage_names(self) -> list[str]:
        """The stages this recipe runs, in order."""
        return recipe_stages(self.recipe)

    def stage(self, name: str) -> StageConfig:
        require(name in STAGES, f"unknown stage {name!r}; known: {list(STAGES)}")
        return getattr(self, name)
