"""The built-in play table: a CALVIN-style PyBullet scene (drawer, sliding door, button + LED,
switch + lightbulb, three blocks) with four variants A-D, a task oracle with CALVIN's semantics,
scripted experts and a recorder writing CALVIN's on-disk format."""

from robobert.sim.env import ActionError, EnvConfig, PlayTableEnv

__all__ = ["PlayTableEnv", "EnvConfig", "ActionError"]
