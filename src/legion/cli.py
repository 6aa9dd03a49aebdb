"""The ``legion`` command line.

Each subsystem owns its commands in a small ``cli`` module exposing ``register(subparsers)``;
that module imports nothing heavy at import time, so ``legion --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from legion import __version__
from legion.errors import LegionError

#: Modules that register sub-commands, in the order they appear in ``legion --help``.
COMMAND_MODULES = [
    "legion.tasks.cli",
    "legion.language.cli",
    "legion.train.cli",
    "legion.sweep.cli",
    "legion.reproduce.cli",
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


#: Exit statuses that mean "stopped by this signal" (128 + its number), for :func:`run`.
SIGNAL_STATUSES = {128 + int(sig): sig for sig in (signal.SIGINT, signal.SIGTERM)}


def run() -> None:
    """The ``legion`` console script: :func:`main`, then, if a signal stopped the command
    (exit status 130 or 143: a checkpoint written, or ``legion: interrupted``), end by that
    signal rather than with the status, as Python does after an uncaught Ctrl-C. A calling
    shell then sees a command killed by the signal (``$?`` still reads 130 or 143) and stops
    a ``for`` loop over runs instead of going on to the next; Python's ``subprocess`` reports
    a ``returncode`` of ``-2`` or ``-15``."""
    code = main()
    sig = SIGNAL_STATUSES.get(code)
    if sig is None:
        sys.exit(code)
    sys.stdout.flush()
    sys.stderr.flush()
    signal.signal(sig, signal.SIG_DFL)
    os.kill(os.getpid(), sig)
    sys.exit(code)  # only if the signal is blocked


if __name__ == "__main__":
    run()
