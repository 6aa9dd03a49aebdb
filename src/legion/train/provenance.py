"""Where a run's numbers come from: the code, the machine, and every stretch it ran.

A run can be stopped and resumed on another machine, with another thread count, or on newer
code; a seed is bit-identical only on the same CPU and thread count. So every run records its
*stretches*: for each uninterrupted piece, the first and last env step, the threads, the
device, the CPU model, the start and end time and the code's git commit. The summary carries
them with the evaluation protocol and the definition version of the training clock, so that a
report can refuse to average what was measured differently.
"""

from __future__ import annotations

import datetime as dt
import functools
import platform
import subprocess
from pathlib import Path
from typing import Any

#: What a run executes, relative to the checkout: a change elsewhere (docs, results) leaves
#: a run's ``dirty`` false.
CODE_PATHS = ("src", "pyproject.toml")


@functools.cache
def git_state(root: Path | None = None) -> dict[str, Any]:
    """The project's git commit and whether the code a run executes differs from it: changes
    to tracked files or new files under :data:`CODE_PATHS` (a report written into the
    checkout does not count; ``{"commit": None, "dirty": None}`` outside a git checkout,
    e.g. a wheel). ``root``: the checkout (default: this package's)."""
    root = Path(__file__).resolve().parents[3] if root is None else root
    try:

        def git(*args: str) -> str:
            out = subprocess.run(
                ["git", "-C", str(root), *args],
                capture_output=True,
                text=True,
                timeout=10,
                check=True,
            )
            return out.stdout.strip()

        if not (root / "src" / "legion").is_dir():
            raise FileNotFoundError(root)
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--", *CODE_PATHS))
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def start_stretch(step: int, *, threads: int, device: str) -> dict[str, Any]:
    """A stretch that begins at env step ``step`` on this machine and code."""
    return {
        "first_step": int(step),
        "last_step": int(step),
        "threads": int(threads),
        "device": str(device),
        "cpu_model": cpu_model(),
        "start": now(),
        "end": None,
        **git_state(),
    }


def close_stretch(stretch: dict[str, Any], step: int) -> dict[str, Any]:
    """``stretch`` brought up to env step ``step``, ending now (a copy)."""
    return {**stretch, "last_step": int(step), "end": now()}
