"""What the quickstart runs: :class:`QuickstartConfig`, its defaults (each with the measurement behind it)
and the policy it trains (:func:`policy_config`)."""

from __future__ import annotations

import dataclasses

from robobert.config import Config, ConfigError, require
from robobert.policy.configuration import GROUNDING_CONDITIONS, GROUNDING_TARGETS, GroundingCondition, GroundingTarget
from robobert.sim.scenes import MAX_JITTER

QUICKSTART_CONFIG = "quickstart_config.json"
DEFAULT_BUDGET_MINUTES = 40.0
DEFAULT_GROUNDING_WEIGHT = 0.2  # the object-grounding loss beside the action loss (docs/results/2026-12-17-grounding.md)
# Moved and traded fixtures with the readout's target and gripper positions given to the action head, at the
# plan's steps: 0.43 in D against 0.26 with the positions alone and 0.24 for the plain objective
# (docs/results/2026-12-23-quickstart-both-ends.md); 0.31 once the moved fixtures were kept within the
# expert's reach, one training each (docs/results/2026-12-23-reachable-layouts.md). Grounding frames and a
# pre-stage cost the action head steps that this budget does not have (0.18 in D with every lever:
# 2026-12-22-quickstart-grounding-recipe.md).
DEFAULT_FIXTURE_SWAP = 0.5      # probability that a demonstration trades the button and the switch
DEFAULT_FIXTURE_JITTER = 0.15   # metres the drawer, button and switch move by in each demonstration
DEFAULT_RANDOM_LOOKS = 0.5      # share of the demonstrations recorded in a random table and fixture look: 0.56 in D
                                # against 0.26 and 0.24 in the scenes' own looks, at the same steps
                                # (docs/results/2026-12-24-random-looks.md)
DEFAULT_OBS_STEPS = 1          # observation frames per sample and per prediction (To): a step takes 0.73 of a
                                # two-frame one; at the plan's 2951 steps 0.88 in A (two frames: 0.42 and 0.68 over
                                # two seeds) and 0.26 in D (0.31 and 0.38), in 40 minutes
                                # (docs/results/2026-12-23-one-observation-frame.md)
DEFAULT_GROUNDING_FRAMES = 0    # labelled still frames in random layouts and looks (10,000: about 85 s on 2 workers)
DEFAULT_MIXUP = False           # robotic mixup (the paper's) blends two samples per batch: without it 0.63, 0.59 and 0.58
                                # in D and 0.75, 0.75 and 1.00 in A over three trainings, with it 0.56 and 0.53, 0.57
                                # and 0.55 (docs/results/2026-12-24-mixup-and-noise-draws.md)
LEARNING_RATE = 6e-4            # peak of both stages: at the plan's 2951 steps 0.73, 0.66 and 0.64 in D over three
                                # trainings, against 0.59 and 0.58 at 3e-4 (1e-3: 0.72 and 0.51, 2e-3: 0.39)
                                # (docs/results/2026-12-24-learning-rate.md)
DEFAULT_PRETRAINED_GROUNDING = "playtable"  # the connector, CNN and readout start from a grounding-only training
                                # shipped with the package (robobert/assets/README.md); "none": from scratch
DEFAULT_BOUNDARY_REPEATS = 1     # windows at the start of a subtask recorded after another task, drawn once: drawn 3
                                # times, two trainings gave 1.09 and 0.66 in D against 0.90-1.10 for four of this
                                # default (docs/results/2026-12-25-after-another-task.md)
DEFAULT_PROPRIO_DIM = 7          # robot state values given to the policy (robot_obs[:7]: tcp xyz, Euler angles,
                                # gripper width): 1.16 and 1.32 in D over two trainings against 0.90-1.10 for four
                                # without (docs/results/2026-12-25-proprioception.md)
DEFAULT_PROPRIO_DROPOUT = 0.5    # robot state replaced by its mean in this share of the training samples: three pairs
                                # on the same demonstrations and steps, 1.21/1.04, 1.03/0.97 and 1.06/0.89 in D; the
                                # first subtask 65-66% against 55-57% (docs/results/2026-12-25-proprioception.md)
DEFAULT_INSTRUCTION_CONTRAST = 0.1  # weight of the instruction contrast (TrainConfig.instruction_contrast): the
                                # language connector keeps the tasks apart, "left" from "right": 1.40 in D against
                                # 1.21 on the same demonstrations and steps, the pushes 23 of 28 against 12 of 33
                                # (docs/results/2026-12-25-instruction-contrast.md)
DEFAULT_UNET_WIDTHS = (32, 64, 128)  # the action head's UNet (tiny's: 64, 128, 256): on the demonstrations and in the
                                # training time of the last default run, 1.10 and 1.02 in D over two trainings against
                                # 1.15 and 0.89 (docs/results/2026-12-24-frozen-stage1.md)


@dataclasses.dataclass
class QuickstartConfig(Config):
    """What the quickstart runs; written to ``OUT/quickstart_config.json`` and checked on resume.

    Derived from a time budget by :func:`plan`; every field can be overridden from the command line.
    """

    LEGACY_FIELDS = {"chain": "follow_up_tasks"}  # saved before follow_up_tasks had its name
    # saved before these fields existed: those runs trained on two frames, on demonstrations in the scenes' own looks,
    # with robotic mixup, at a peak learning rate of 3e-4, with a CNN learnt from scratch, tiny's UNet widths and the
    # plan's steps
    LEGACY_DEFAULTS = {"obs_steps": 2, "random_looks": 0.0, "mixup": True, "lr": 3e-4,
                       "pretrained_grounding": "none", "unet_widths": [64, 128, 256], "replan": False,
                       "proprio_dim": 0, "proprio_dropout": 0.0, "instruction_contrast": 0.0}

    out: str = "runs/quickstart"
    budget_minutes: float = DEFAULT_BUDGET_MINUTES
    train_scenes: list[str] = dataclasses.field(default_factory=lambda: ["A", "B", "C"])
    eval_scene: str = "D"
    tasks: str = "all"
    episodes_per_task: int = 3
    follow_up_tasks: int = 1
    """Extra recorded tasks chained after each demonstration's task (``CollectConfig.follow_up_tasks``)."""
    boundary_repeats: int = DEFAULT_BOUNDARY_REPEATS
    """Times per epoch a training window at the start of a subtask recorded right after another task is drawn
    (``DataConfig.boundary_repeats``; its first ``DataConfig.boundary_frames`` rows; not in the paper); 1: once."""
    steps_stage1: int = 2000
    steps_stage2: int = 1000
    batch_size: int = 32
    lr: float = LEARNING_RATE
    """Peak learning rate of both stages (AdamW, after ``min(100, steps // 10)`` warm-up steps, cosine to 0)."""
    obs_steps: int = DEFAULT_OBS_STEPS
    """Observation frames per sample (the policy's ``n_obs_steps``, To; the paper takes "the last 1-2 frames")."""
    augment: bool = True
    mixup: bool = DEFAULT_MIXUP
    """Robotic mixup among the augmentations (``AugmentConfig.mixup``; the paper's, off here: the quickstart's
    underfit ``tiny`` does better without it); only with ``augment``."""
    mirror: float = 0.0
    """Probability of the mirror augmentation (``robobert.data.mirror``; not in the paper); 0: off."""
    fixture_jitter: float = DEFAULT_FIXTURE_JITTER
    """Metres each demonstration moves the drawer, button and switch by (``robobert.sim.scenes.random_layout``;
    not in CALVIN); 0: the scenes' own layouts."""
    fixture_swap: float = DEFAULT_FIXTURE_SWAP
    """Probability that a demonstration's button and switch trade places (not in CALVIN); 0: never."""
    fixture_lights_apart: bool = True
    """The LED and the lightbulb move on their own rather than with their button and switch, in the jittered
    demonstrations and in the grounding frames (``random_layout(lights_apart=True)``; not in CALVIN)."""
    random_looks: float = DEFAULT_RANDOM_LOOKS
    """Probability that a demonstration is recorded with a random table texture or tint and fixture colour
    (``robobert.sim.looks.paint``; not in CALVIN); 0: each scene's own look."""
    grounding_weight: float = DEFAULT_GROUNDING_WEIGHT
    """Weight of the object-grounding loss beside the action loss in both stages (``robobert.policy.grounding``,
    not in the paper); 0: off."""
    grounding_frames: int = DEFAULT_GROUNDING_FRAMES
    """Labelled still frames in random fixture layouts rendered after the demonstrations
    (``robobert.sim.grounding_frames``, not in the paper or CALVIN) for the grounding loss; 0: none."""
    grounding_frames_per_batch: int = 16
    """Grounding frames drawn beside every training batch (``train.grounding_frames``) when there are any."""
    grounding_condition: GroundingCondition = "target+gripper"
    """What the action head is given of the grounding readout (``GroundingConfig.condition``): "none",
    "target" (where the instruction's object is), "target+gripper" (it and where the hand is) or "all"."""
    grounding_target: GroundingTarget = "named"
    """How the readout finds the instruction's object (``GroundingConfig.target``): "map" or "named"."""
    pretrained_grounding: str = DEFAULT_PRETRAINED_GROUNDING
    """What the policy's language connector, CNN and grounding readout start from (``GroundingConfig.pretrained``):
    a shipped name ("playtable"), a file of ``robobert export-grounding``, or "none" (learnt from scratch)."""
    proprio_dim: int = DEFAULT_PROPRIO_DIM
    """How many leading values of the robot state (``robot_obs``) the policy is given (``PolicyConfig.proprio_dim``;
    7: the tcp's position and Euler angles and the gripper's width; not in the paper, which sees images and
    language alone); 0: none."""
    proprio_indices: list[int] = dataclasses.field(default_factory=list)
    """Which values of ``robot_obs`` those are instead of the first ``proprio_dim`` (``PolicyConfig.proprio_indices``;
    e.g. 2-6: the tcp's height, its Euler angles and the gripper width, not the hand's place over the table);
    empty: the first ``proprio_dim``."""
    proprio_dropout: float = DEFAULT_PROPRIO_DROPOUT
    """Probability that a training sample's robot state is replaced by its mean in both stages
    (``TrainConfig.proprio_dropout``; not in the paper): the policy cannot act from the state alone and must look;
    0: never. Without a robot state (``proprio_dim`` 0) there is nothing to drop and the stages get 0."""
    instruction_contrast: float = DEFAULT_INSTRUCTION_CONTRAST
    """Weight of the instruction contrast in both stages (``TrainConfig.instruction_contrast``; not in the paper):
    the language connector is taught to keep the instructions of different tasks apart, so that a word only the
    instruction carries (a push's or a rotation's direction) reaches the action head; 0: off."""
    unet_widths: list[int] = dataclasses.field(default_factory=lambda: list(DEFAULT_UNET_WIDTHS))
    """The action head's UNet channel widths, one per level (``UnetConfig.down_dims``; tiny's: 64, 128, 256)."""
    grounding_only_steps: int = 0
    """Steps before stage 1 that train the grounding loss alone (a pre-stage: stage 1 runs ``steps_stage1``
    more with ``train.grounding_only_steps`` of them first); their time comes out of training's share."""
    chains: int = 20
    max_steps: int = 360
    speed: float = 1.0
    """This machine's tiny training step over the reference machine's (``REFERENCE_STEP_SECONDS``), measured
    when the plan was made; every rate of the plan is multiplied by it. 1: as fast."""
    replan: bool = True
    """When training starts, size the planned training steps again for the speed the recording and the
    conversion ran at (:func:`replan`; ``speed``, a 10 s probe, is the first guess): steps given explicitly, and
    phases resumed from an interruption, leave them as they are. The steps trained are in ``OUT/phases.json``
    and ``OUT/results.json``."""
    workers: int = 2
    video_chains: int = 1
    seed: int = 0
    # cameras rendered at the sizes the tiny preset consumes (it would resize CALVIN's 200x200 to 96x96):
    # collection, augmentation, loading and evaluation then move 4x fewer pixels
    static_size: int = 96
    gripper_size: int = 84

    def validate(self) -> None:
        require(self.budget_minutes > 0, f"budget must be positive, got {self.budget_minutes}")
        require(len(self.train_scenes) >= 1, "at least one training scene")
        require(self.eval_scene not in self.train_scenes or len(self.train_scenes) == 4,
                "the evaluation scene should be unseen in training (ABC -> D); pass all four scenes for ABCD -> D")
        require(self.episodes_per_task >= 1, "episodes_per_task must be >= 1")
        require(self.follow_up_tasks >= 0, "follow_up_tasks must be >= 0")
        require(self.steps_stage1 >= 1 and self.steps_stage2 >= 1, "training steps must be >= 1")
        require(self.batch_size >= 1, "batch_size must be >= 1")
        require(0.0 < self.lr < 1.0, f"lr must be in (0, 1), got {self.lr}")
        from robobert.policy.configuration import make_preset

        tiny = make_preset("tiny")  # its own rule, n_obs_steps - 1 + n_action_steps <= horizon, checked before recording
        most = tiny.horizon - tiny.n_action_steps + 1
        require(1 <= self.obs_steps <= most, f"obs_steps must be between 1 and {most} (the tiny preset executes "
                                             f"{tiny.n_action_steps} of {tiny.horizon} actions), got {self.obs_steps}")
        require(self.boundary_repeats >= 1, f"boundary_repeats must be >= 1, got {self.boundary_repeats}")
        require(0 <= self.proprio_dim <= 15, f"proprio_dim must be between 0 and 15 (robot_obs has 15 values on the "
                                             f"play table), got {self.proprio_dim}")
        require(not self.proprio_indices or (len(self.proprio_indices) == self.proprio_dim
                                             and all(0 <= i < 15 for i in self.proprio_indices)),
                f"proprio_indices {self.proprio_indices} must name proprio_dim ({self.proprio_dim}) values of the "
                f"play table's 15 robot_obs values")
        require(0.0 <= self.proprio_dropout <= 1.0,
                f"proprio_dropout is a probability in [0, 1], got {self.proprio_dropout}")
        require(self.instruction_contrast >= 0, f"instruction_contrast must be >= 0, got {self.instruction_contrast}")
        require(0.0 <= self.mirror <= 1.0, f"mirror is a probability in [0, 1], got {self.mirror}")
        require(self.mirror == 0 or self.proprio_dim == 0,
                f"the mirror augmentation does not transform the robot state the policy is given (proprio_dim "
                f"{self.proprio_dim}): pass --proprio-dim 0 with --mirror")
        require(0.0 <= self.fixture_jitter <= MAX_JITTER,
                f"fixture_jitter must be between 0 and {MAX_JITTER} m, got {self.fixture_jitter}")
        require(0.0 <= self.fixture_swap <= 1.0, f"fixture_swap is a probability in [0, 1], got {self.fixture_swap}")
        require(0.0 <= self.random_looks <= 1.0, f"random_looks is a probability in [0, 1], got {self.random_looks}")
        require(not self.fixture_lights_apart or self.fixture_jitter > 0 or self.grounding_frames > 0,
                "fixture_lights_apart moves the lights of jittered demonstrations or of grounding frames: it needs "
                "fixture_jitter > 0 or grounding_frames > 0")
        require(self.grounding_weight >= 0.0, f"grounding_weight must be >= 0, got {self.grounding_weight}")
        require(self.grounding_frames >= 0, f"grounding_frames must be >= 0, got {self.grounding_frames}")
        require(self.grounding_frames_per_batch >= 1,
                f"grounding_frames_per_batch must be >= 1, got {self.grounding_frames_per_batch}")
        require(self.grounding_frames == 0 or self.grounding_weight > 0,
                "grounding_frames need a grounding_weight > 0")
        require(self.grounding_condition in GROUNDING_CONDITIONS,
                f"grounding_condition must be one of {', '.join(GROUNDING_CONDITIONS)}, "
                f"got {self.grounding_condition!r}")
        require(self.grounding_target in GROUNDING_TARGETS,
                f"grounding_target must be map or named, got {self.grounding_target!r}")
        require(bool(self.pretrained_grounding.strip()),
                "pretrained_grounding must name shipped weights, a file, or 'none'")
        require(self.pretrained_grounding == "none" or self.grounding_weight > 0 or self.grounding_condition != "none",
                "pretrained_grounding loads a grounding readout that neither trains (grounding_weight 0) nor "
                "conditions the action head (grounding_condition none): pass --pretrained-grounding none")
        try:  # the policy config's own rules for the widths (the group norms, the horizon's down-sampling)
            tiny.replace(unet=tiny.unet.replace(down_dims=tuple(self.unet_widths)))
        except ConfigError as e:
            raise ConfigError(f"unet_widths {self.unet_widths}: {e}") from e
        require(self.grounding_only_steps >= 0, f"grounding_only_steps must be >= 0, got {self.grounding_only_steps}")
        require(self.grounding_only_steps == 0 or self.grounding_weight > 0,
                "grounding_only_steps need a grounding_weight > 0")
        require(self.chains >= 1, "chains must be >= 1")
        require(self.max_steps >= 1, "max_steps must be >= 1")
        require(0.0 < self.speed < 100.0, f"speed is a ratio of step times in (0, 100), got {self.speed}")
        require(self.workers >= 1, "workers must be >= 1")
        require(self.video_chains >= 0, "video_chains must be >= 0")
        require(16 <= self.static_size <= 400 and 16 <= self.gripper_size <= 400,
                f"camera sizes must be in [16, 400], got {self.static_size} and {self.gripper_size}")

    @property
    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """``{"static_size": (H, W), "gripper_size": (H, W)}``, as recording and evaluation both take them."""
        return {"static_size": (self.static_size, self.static_size),
                "gripper_size": (self.gripper_size, self.gripper_size)}


def policy_config(cfg: QuickstartConfig):
    """The policy the quickstart trains (a :class:`robobert.policy.PolicyConfig`): ``tiny`` with ``cfg``'s
    observation frames, proprioception, grounding condition and target, pretrained perception and UNet widths."""
    from robobert.policy import make_preset
    from robobert.policy.pretrained_grounding import from_option

    policy = make_preset("tiny", n_obs_steps=cfg.obs_steps)
    grounding = policy.grounding.replace(condition=cfg.grounding_condition, target=cfg.grounding_target,
                                         pretrained=from_option(cfg.pretrained_grounding))
    return policy.replace(proprio_dim=cfg.proprio_dim, proprio_indices=tuple(cfg.proprio_indices), grounding=grounding,
                          unet=policy.unet.replace(down_dims=tuple(cfg.unet_widths)))
