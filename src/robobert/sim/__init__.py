"""The built-in play table: a CALVIN-style PyBullet scene (drawer, sliding door, button + LED,
switch + lightbulb, three blocks) with four variants A-D, a task oracle with CALVIN's semantics,
scripted experts and a recorder writing CALVIN's on-disk format (see docs/sim.md)."""

from robobert.sim.env import ActionError, EnvConfig, PlayTableEnv
from robobert.sim.experts import ScriptedExpert, TaskNotFeasible
from robobert.sim.oracle import TaskOracle
from robobert.sim.tasks import TASKS, task_category

__all__ = ["PlayTableEnv", "EnvConfig", "ActionError", "ScriptedExpert", "TaskNotFeasible", "TaskOracle", "TASKS",
           "task_category"]
