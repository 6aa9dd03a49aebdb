"""The ``legion`` command line.

Each subsystem owns its commands in a small ``cli`` module exposing ``register(subparsers)``;
that module imports nothing heavy at import time, so ``legion --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from legion import __version__
from legion.errors import LegionError

#: Modules that register sub-commands, in the order they appear in ``legion --help``.
COMMAND_MODULES = [
    "legion.tasks.cli",
    "legion.language.cli",
    "legion.train.cli",
    "legion.metrics.cli",
    "legion.report.cli",
    "legion.knowledge.cli",
    "legion.deploy.cli",
    "legion.compose.cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="legion", description="LEGION: robotic lifelong reinforcement learning."
    )
    parser.add_argument("--version", action="version", version=f"legion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except LegionError as err:
        print(f"legion: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("legion: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `legion tasks | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
