"""Real-robot demonstrations as sources of ``robobert convert``: LeRobot datasets and plain episode files.

Importing this package registers two formats with the converter (``robobert.data.sources``):

* ``lerobot``: a local LeRobotDataset folder (v3, or v2.x), see :mod:`.lerobot`;
* ``plain``: a folder of per-episode ``.npz`` / ``.h5`` files, see :mod:`.plain`.

Each robot episode becomes one annotation window spanning the whole episode, annotated with the
episode's task sentence. Camera keys, the action and proprioception keys and the task text are
mapped by :class:`RobotSourceOptions`, from Python
(``convert(src, dst, source=open_source(src, "lerobot", cameras={...}))``) or from the command line::

    robobert convert SRC DST --format lerobot --camera observation.images.top=rgb_static \\
        --camera observation.images.wrist=rgb_gripper --image-size rgb_static=200x200
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

from robobert.config import ConfigError
from robobert.data.robot_sources.base import (EpisodeRef, RobotDataError, RobotEpisode, RobotSource,
                                              RobotSourceOptions, make_episode, task_name)
from robobert.data.robot_sources.lerobot import LeRobotSource, is_lerobot_folder, read_video_frames
from robobert.data.robot_sources.plain import PlainEpisodesSource, is_plain_folder
from robobert.data.sources import DataError, detect_source, register_source, source_formats

ROBOT_FORMATS = {
    "lerobot": (is_lerobot_folder, LeRobotSource,
                "local LeRobotDataset folder (v3: meta/info.json, parquet + mp4; v2.x too)"),
    "plain": (is_plain_folder, PlainEpisodesSource,
              "folder of per-episode .npz / .h5 files (camera arrays, actions, instruction)"),
}
for _name, (_detect, _cls, _desc) in ROBOT_FORMATS.items():
    register_source(_name, _detect, _cls, _desc)


# ----------------------------------------------------------------------------------------------
# command line: the robot options of `robobert convert`


def add_convert_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--camera``, ``--action-key``, ``--proprio-key``, ``--task``, ``--image-size`` to a parser."""
    g = parser.add_argument_group("robot datasets (--format lerobot / plain)")
    g.add_argument("--camera", action="append", metavar="KEY=NAME",
                   help="source key -> store camera, e.g. observation.images.top=rgb_static (repeat; "
                        "default: every image/video key, named after its last part)")
    g.add_argument("--action-key", default="", help="key of the actions (default: action / actions)")
    g.add_argument("--proprio-key", default="auto",
                   help="key of the proprioception, stored as robot_obs ('none' to leave it out; "
                        "default: observation.state / proprio / robot_obs when present)")
    g.add_argument("--task", default=None, help="one task sentence for every episode (replaces the dataset's)")
    g.add_argument("--image-size", action="append", metavar="CAMERA=HxW",
                   help="resize a store camera's frames, e.g. rgb_static=200x200 (repeat)")


def options_from_args(args: argparse.Namespace) -> RobotSourceOptions:
    """The :class:`RobotSourceOptions` of parsed ``robobert convert`` arguments."""
    proprio = getattr(args, "proprio_key", "auto")
    return RobotSourceOptions(
        cameras=RobotSourceOptions.parse_camera_args(getattr(args, "camera", None)),
        action_key=getattr(args, "action_key", "") or "",
        proprio_key="" if proprio in ("none", "") else proprio,
        task=getattr(args, "task", None),
        image_size=RobotSourceOptions.parse_size_args(getattr(args, "image_size", None)),
    )


def extend_convert_verb(subparsers: argparse._SubParsersAction) -> None:
    """Give the data area's ``convert`` verb the robot options (when it exists and lacks them).

    The verb's own handler still does the conversion: while it runs, the ``lerobot`` and ``plain``
    formats open their folders with the options given on the command line.
    """
    parser = subparsers.choices.get("convert")
    if parser is None or "--camera" in parser._option_string_actions:
        return
    add_convert_options(parser)
    original = parser.get_default("func")

    def handler(args: argparse.Namespace) -> int:
        try:
            opts = options_from_args(args)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if opts != RobotSourceOptions():
            try:
                fmt = args.format if args.format != "auto" else detect_source(args.src)
            except DataError:
                fmt = None  # the verb's own handler reports it
            if fmt is not None and fmt not in ROBOT_FORMATS:
                print(f"error: --camera/--action-key/--proprio-key/--task/--image-size apply to the "
                      f"{' and '.join(ROBOT_FORMATS)} formats, not {fmt!r}", file=sys.stderr)
                return 2
        saved = source_formats()
        try:
            for name, (detect, cls, desc) in ROBOT_FORMATS.items():
                register_source(name, detect, functools.partial(cls, options=opts), desc)
            return original(args)
        finally:
            for name in ROBOT_FORMATS:
                fmt = saved[name]
                register_source(name, fmt.detect, fmt.open, fmt.description)

    parser.set_defaults(func=handler)


def open_robot_source(path: str | Path, fmt: str, options: RobotSourceOptions | None = None) -> RobotSource:
    """Open ``path`` as ``fmt`` ("lerobot" or "plain") with ``options``."""
    if fmt not in ROBOT_FORMATS:
        raise RobotDataError(f"unknown robot dataset format {fmt!r}; known: {sorted(ROBOT_FORMATS)}")
    return ROBOT_FORMATS[fmt][1](Path(path), options=options)


__all__ = ["EpisodeRef", "LeRobotSource", "PlainEpisodesSource", "ROBOT_FORMATS", "RobotDataError",
           "RobotEpisode", "RobotSource", "RobotSourceOptions", "add_convert_options", "extend_convert_verb",
           "make_episode", "open_robot_source", "options_from_args", "read_video_frames", "task_name"]
