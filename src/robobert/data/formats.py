"""The built-in source formats, registered: CALVIN's on-disk format (:mod:`robobert.data.calvin`),
LeRobot datasets and plain episode files (:mod:`robobert.data.robot_sources`).

Importing this module registers them with :mod:`robobert.data.sources` (each format's module registers
itself), and offers the registry's queries with them in place. Use these, not the ones of
``sources``, unless the formats are already imported::

    from robobert.data.formats import detect_source, open_source
    open_source("task_D_D/training")        # -> CalvinSource
"""

from __future__ import annotations

from robobert.data import calvin, robot_sources  # noqa: F401  (registered on import)
from robobert.data.sources import detect_source, open_source, source_formats

__all__ = ["detect_source", "open_source", "source_formats"]
