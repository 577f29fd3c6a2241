"""Configs of the data area: where the store is, how windows are cut, which augmentations run.

``DataConfig`` describes the training/validation datasets (``build_datasets``), :class:`WindowShape`
what one sample holds (cameras, To, T: read from the policy it trains, never stored twice), ``AugmentConfig``
the augmentations (``Augmenter``): the paper's four, the authors' random resized crop and rotation,
and in which training stages each one runs. Its defaults are this project's general-purpose
choices, not a copy of the paper: where they differ from the paper or the authors' code is listed in
docs/train.md ("The paper recipe against the paper and the authors' code"); the ``paper`` recipe sets
the authors' scope (``robobert.train.config.paper_augment``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from robobert.config import STAGES, Config, require
from robobert.data.mirror import MIRROR_ACTION_SIGNS

LanguageMode = Literal["standard", "natural", "natural+standard"]
#: Names of the batched augmentations that ``AugmentConfig.scope`` can restrict to some training stages
#: (the mirror is drawn per sample by the dataset and is not scoped).
AUGMENTATIONS = ("salt_pepper", "translate", "resized_crop", "rotate", "color_jitter", "mixup")
WindowEnd = Literal["pad", "drop"]


@dataclasses.dataclass
class AugmentConfig(Config):
    """The augmentations, each switchable, and the stages each runs in (``scope``).

    The paper's four (section "Data Augmentation", values of its ablation where it gives them):
    salt-and-pepper SNR 0.95 (probability 0.8 per sample, the authors' value), random translation of
    amplitude 15 % (off: the paper found it harmful on CALVIN, Table 3, and the authors never call it),
    HSV colour jitter (saturation and value 0.4 as the paper's "HSV = 0.4", but hue only 0.02: the
    authors' hue 0.4 is followed by restoring the red, pink and blue block pixels, which this project
    does not do, and a large hue shift would swap the colours the instructions name), robotic mixup
    with ``lambda ~ Beta(0.4, 0.4)``. The authors' stage 1 adds a random resized crop (``resized_crop``)
    and, for ABCD, a rotation (``rotate``); both are off by default. ``scope`` maps an augmentation's
    name (:data:`AUGMENTATIONS`) to the training stages it runs in; one not named runs in every stage.
    """

    salt_pepper: bool = True
    salt_pepper_snr: float = 0.95
    """Fraction of pixels left intact; ``1 - snr`` of the pixels become black or white (half each)."""
    salt_pepper_prob: float = 0.8
    """Probability that a sample's window is corrupted at all."""

    translate: bool = False
    translate_amplitude: float = 0.15
    """Largest shift as a fraction of the image width/height; one shift per sample and camera."""
    translate_padding: Literal["zeros", "border"] = "zeros"

    color_jitter: bool = True
    jitter_hue: float = 0.02
    """Largest hue shift, in fractions of the colour circle (kept small: block colours name tasks)."""
    jitter_saturation: float = 0.4
    """Saturation gain drawn in ``[1 - s, 1 + s]``."""
    jitter_value: float = 0.4
    """Value (brightness) gain drawn in ``[1 - v, 1 + v]``."""

    resized_crop: bool = False
    """The authors' stage-1 random resized crop: a square crop of a random fraction in
    ``[resized_crop_scale, 1]`` of the image area, at a random place, resized back to the image size
    (bilinear); drawn independently for every frame and camera, as theirs."""
    resized_crop_scale: float = 0.85
    resized_crop_prob: float = 0.9

    rotate: bool = False
    """The authors' stage-1 rotation (ABCD): a random angle in ``[-rotate_degrees, rotate_degrees]``
    about the image centre, nearest-neighbour, uncovered pixels black; independent per frame and camera."""
    rotate_degrees: float = 15.0
    rotate_prob: float = 0.9

    mixup: bool = True
    mixup_alpha: float = 0.4
    mixup_proprio: bool = True
    """Also mix ``proprio`` (it is part of the observation ``x`` of the paper's formula)."""

    scope: dict[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    """Training stages each augmentation runs in, e.g. ``{"mixup": ("stage2",)}``; an augmentation not
    named runs in every stage. Keys: :data:`AUGMENTATIONS`; values: ``stage1``, ``stage2``, ``direct``."""

    mirror: bool = False
    """Not in the paper: show a training sample in a left-right mirror (``robobert.data.mirror``) with
    probability ``mirror_prob``: images flipped, sideways action components negated, "left" and
    "right" swapped in the task. Valid only for cameras symmetric about the robot's plane (the play
    table's); the datasets refuse it with ``DataConfig.use_proprio`` (joint angles have no simple mirror)."""
    mirror_prob: float = 0.5
    mirror_action_signs: tuple[float, ...] = MIRROR_ACTION_SIGNS
    """Sign of each relative-action dimension in the mirror (CALVIN's dx, dy, dz, droll, dpitch, dyaw, gripper)."""

    def validate(self) -> None:
        require(0.0 < self.salt_pepper_snr <= 1.0, f"salt_pepper_snr must be in (0, 1], got {self.salt_pepper_snr}")
        require(0.0 <= self.salt_pepper_prob <= 1.0, f"salt_pepper_prob must be in [0, 1], got {self.salt_pepper_prob}")
        require(0.0 <= self.translate_amplitude < 1.0,
                f"translate_amplitude must be in [0, 1), got {self.translate_amplitude}")
        require(0.0 <= self.jitter_hue <= 0.5, f"jitter_hue must be in [0, 0.5], got {self.jitter_hue}")
        require(0.0 <= self.jitter_saturation < 1.0,
                f"jitter_saturation must be in [0, 1), got {self.jitter_saturation}")
        require(0.0 <= self.jitter_value < 1.0, f"jitter_value must be in [0, 1), got {self.jitter_value}")
        require(self.mixup_alpha > 0.0, f"mixup_alpha must be > 0, got {self.mixup_alpha}")
        require(0.0 < self.resized_crop_scale <= 1.0,
                f"resized_crop_scale must be in (0, 1], got {self.resized_crop_scale}")
        require(0.0 <= self.resized_crop_prob <= 1.0, f"resized_crop_prob must be in [0, 1], got {self.resized_crop_prob}")
        require(0.0 <= self.rotate_degrees <= 180.0, f"rotate_degrees must be in [0, 180], got {self.rotate_degrees}")
        require(0.0 <= self.rotate_prob <= 1.0, f"rotate_prob must be in [0, 1], got {self.rotate_prob}")
        for name, stages in self.scope.items():
            require(name in AUGMENTATIONS, f"augment.scope names unknown augmentation {name!r}; known: {list(AUGMENTATIONS)}")
            unknown = [s for s in stages if s not in STAGES]
            require(not unknown, f"augment.scope[{name!r}] names unknown stage(s) {unknown}; known: {list(STAGES)}")
        require(0.0 <= self.mirror_prob <= 1.0, f"mirror_prob must be in [0, 1], got {self.mirror_prob}")
        require(all(s in (-1.0, 1.0) for s in self.mirror_action_signs),
                f"mirror_action_signs must be +-1 each, got {self.mirror_action_signs}")

    @classmethod
    def none(cls) -> "AugmentConfig":
        """Every augmentation switched off (images are still converted to float in [0, 1])."""
        return cls(salt_pepper=False, translate=False, color_jitter=False, resized_crop=False, rotate=False,
                   mixup=False, mirror=False)

    def for_stage(self, stage: str) -> "AugmentConfig":
        """This config with every augmentation whose ``scope`` leaves out ``stage`` switched off."""
        require(stage in STAGES, f"unknown training stage {stage!r}; known: {list(STAGES)}")
        off = {name: False for name, stages in self.scope.items() if stage not in stages}
        return self.replace(**off) if off else self

    def active(self) -> tuple[str, ...]:
        """Names of the augmentations switched on (before ``scope``)."""
        return tuple(name for name in AUGMENTATIONS if getattr(self, name))


@dataclasses.dataclass
class WindowShape(Config):
    """What one training sample holds: frames of ``cameras``, ``n_obs_steps`` (To) observations and ``horizon``
    (T) actions. Training reads it from the policy config it trains (:meth:`of`): the policy's timing is the
    one source, the data config does not repeat it."""

    cameras: tuple[str, ...]
    n_obs_steps: int
    horizon: int

    def validate(self) -> None:
        require(self.n_obs_steps >= 1, f"n_obs_steps must be >= 1, got {self.n_obs_steps}")
        require(self.horizon >= self.n_obs_steps,
                f"horizon ({self.horizon}) must be >= n_obs_steps ({self.n_obs_steps})")
        require(len(self.cameras) >= 1, "cameras must name at least one camera")
        require(len(set(self.cameras)) == len(self.cameras), f"cameras has duplicates: {self.cameras}")

    @classmethod
    def of(cls, policy: Any) -> "WindowShape":
        """The windows ``policy`` (a :class:`robobert.policy.PolicyConfig`, or a WindowShape) consumes: its
        ``cameras``, ``n_obs_steps`` and ``horizon``."""
        if isinstance(policy, cls):
            return policy
        return cls(cameras=tuple(policy.cameras), n_obs_steps=int(policy.n_obs_steps), horizon=int(policy.horizon))


BOUNDARY_FRAMES = 16  # first rows of a subtask recorded right after another that count as its boundary


@dataclasses.dataclass
class DataConfig(Config):
    """Where the converted store lives and how training samples are cut from it.

    The window's size (cameras, To, T) is the policy's (:class:`WindowShape`, given to ``build_datasets``
    beside this config). A sample is a window ending at observation frame ``t`` of an annotated window
    ``[s, e]``: observations ``t-To+1 .. t`` and actions ``t-To+1 .. t-To+T`` (docs/contracts.md), with
    ``t-To+1 >= s`` and ``t <= e``. Actions past ``e`` are handled by ``window_end``: ``"pad"``
    repeats the action of frame ``e`` and marks it in ``action_is_pad``; ``"drop"`` keeps only
    windows whose actions all lie inside ``[s, e]``.
    """

    #: saved run configs of older versions held the windows here too; the policy's are used now
    LEGACY_FIELDS = {"cameras": None, "n_obs_steps": None, "horizon": None}

    path: str = ""
    """Folder of a store written by ``robobert convert``."""
    val_path: str | None = None
    """Optional separate store for validation (e.g. CALVIN's ``validation/`` split); when set,
    ``val_fraction`` is ignored and every episode of ``path`` is used for training."""
    window_end: WindowEnd = "pad"
    use_proprio: bool = True
    """Include ``proprio`` (the store's ``robot_obs``) in each sample."""
    proprio_indices: tuple[int, ...] = ()
    """Which values of ``robot_obs`` make ``proprio``, in order (empty: all of them). ``data_for_policy`` sets
    the policy's own (``PolicyConfig.proprio_selection``), which the evaluation reads from the environment's
    ``robot_obs`` too."""
    scenes: tuple[str, ...] = ()
    """Keep only training annotations recorded in these scenes (``"A"`` matches ``calvin_scene_A``);
    empty: all. A separate ``val_path`` store is used whole."""
    val_fraction: float = 0.1
    """Fraction of recording episodes held out for validation (0 disables the split). For CALVIN the
    documented choice is 0 with ``val_path`` a store of the dataset's own ``validation/`` folder, so that
    training sees the whole training split (the paper recipe does this)."""
    seed: int = 0
    """Seed of the episode split (the split is a deterministic function of the seed)."""
    exclude_sentences: tuple[str, ...] = ()
    """Sentences never used for training (e.g. the evaluation sentences), on top of the source's."""
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    image_sizes: dict[str, int] = dataclasses.field(default_factory=dict)
    """Square size each camera is resized to as samples are made, in the DataLoader's workers
    (``robobert.data.resize``); ``align_data_with_policy`` sets the policy's input sizes, and training on
    a GPU leaves the resize to the GPU. Empty: the stored size."""

    boundary_frames: int = BOUNDARY_FRAMES
    """How many first rows of a subtask that starts where another one ended (``windows.follows_another``)
    count as its boundary: the arm leaves the last task's object, usually rising first."""
    boundary_repeats: int = 1
    """How many times per epoch a training window whose first observation lies in such a boundary is drawn
    (1: once, as every other window). In a chain every subtask after the first starts there, and a policy
    that sees these windows as rarely as the recording holds them may stay low by the last object instead
    of rising (validation windows are never repeated)."""

    grounding_frames: str | None = None
    """A folder of labelled still frames in random fixture layouts (``robobert grounding-frames``,
    :mod:`robobert.data.grounding_frames`) that ``train.grounding_frames`` draws from; None: none."""

    def validate(self) -> None:
        for cam, size in self.image_sizes.items():
            require(size >= 8, f"image_sizes[{cam!r}] too small: {size}")
        require(all(i >= 0 for i in self.proprio_indices),
                f"proprio_indices must be >= 0, got {list(self.proprio_indices)}")
        require(self.boundary_frames >= 0, f"boundary_frames must be >= 0, got {self.boundary_frames}")
        require(self.boundary_repeats >= 1, f"boundary_repeats must be >= 1, got {self.boundary_repeats}")
        require(0.0 <= self.val_fraction < 1.0, f"val_fraction must be in [0, 1), got {self.val_fraction}")
