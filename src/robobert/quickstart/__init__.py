"""``robobert quickstart``: the whole pipeline on the built-in play table, end to end on a CPU.

Five phases, each resumable, each recorded in ``OUT/phases.json`` once finished:

1. ``collect``   scripted-expert demonstrations in scenes A, B, C (CALVIN's on-disk format);
2. ``convert``   into the fast store;
3. ``train``     the ``tiny`` preset through both stages (standard language with the vision encoder
                 frozen but for its last block, then the standard and natural sentences with
                 everything unfrozen), with the paper's augmentations; its CNN, language connector
                 and grounding readout start from the shipped ``playtable`` weights
                 (``pretrained_grounding``; robobert/assets/README.md);
4. ``evaluate``  CALVIN's long-horizon protocol in the unseen scene D with the held-out evaluation
                 sentences, plus a rollout video of the first chain;
5. ``report``    the results table in the terminal and ``OUT/results.md``, the success charts by chain
                 length and by task, the loss curves and the first chain's video beside them.

Re-running the same command skips finished phases and resumes an interrupted one (each phase's own
resume: finished demonstrations, store chunks, training checkpoints and evaluated chains are kept).
``--budget`` (minutes) scales demonstrations, training steps and chains through :func:`plan`, whose
rates were measured on a 2-core CPU (see the README); :func:`replan` sizes the training steps again once
recording and conversion are timed.
"""

from __future__ import annotations

from robobert.quickstart.budget import (estimate_seconds, measure_speed, measured_speed, plan, planned_steps, replan,
                                        seconds_per_train_step)
from robobert.quickstart.cli import config_from_args, planned_speed, register
from robobert.quickstart.config import QUICKSTART_CONFIG, QuickstartConfig, policy_config
from robobert.quickstart.phases import (GROUNDING_FRAMES, PHASES, PHASES_FILE, evaluate_policy, prepare_store,
                                        run_quickstart, train_policy)

__all__ = ["GROUNDING_FRAMES", "PHASES", "PHASES_FILE", "QUICKSTART_CONFIG", "QuickstartConfig", "config_from_args",
           "estimate_seconds", "evaluate_policy", "measure_speed", "measured_speed", "plan", "planned_speed",
           "planned_steps", "policy_config", "prepare_store", "register", "replan", "run_quickstart",
           "seconds_per_train_step", "train_policy"]
