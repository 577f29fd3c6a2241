"""``robobert <verb>``: a thin command-line layer over the library.

Each area of the library contributes its verbs through a ``commands`` module exposing
``register(subparsers)``; a verb's handler receives the parsed ``argparse.Namespace`` and returns an
exit code. Areas whose optional dependencies are missing still list their verbs; the error appears
when the verb runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from robobert import __version__

# (module, description) of every area that contributes verbs, in the order of the data flow.
AREAS = [
    "robobert.policy.commands",     # export-onnx
    "robobert.sim.commands",        # collect, sim-preview
    "robobert.data.commands",       # convert, augment-preview
    "robobert.train.commands",      # info, train
    "robobert.evaluate.commands",   # eval
    "robobert.serve.commands",      # serve
    "robobert.quickstart",          # quickstart
    "robobert.ablation",            # ablate
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robobert",
        description="RoboBERT: train, evaluate and serve language-conditioned diffusion policies.",
    )
    parser.add_argument("--version", action="version", version=f"robobert {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for name in AREAS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("robobert"):
                continue  # area not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("\ninterrupted; re-run the same command to resume where it stopped", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
