"""The built-in play table: a CALVIN-style PyBullet scene (drawer, sliding door, button + LED,
switch + lightbulb, three blocks) with four variants A-D, a task oracle with CALVIN's semantics,
scripted experts and a recorder writing CALVIN's on-disk format (see docs/sim.md)."""

from robobert._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    ".env": ["ActionError", "EnvConfig", "PlayTableEnv"],
    ".experts": ["ScriptedExpert", "TaskNotFeasible"],
    ".oracle": ["TaskOracle"],
    ".tasks": ["TASKS"],
})
