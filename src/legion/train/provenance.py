"""Where a run's numbers come from: the code, the machine, and every stretch it ran.

A run can be stopped and resumed on another machine, with another thread count, or on newer
code; a seed is bit-identical only on the same CPU and thread count. So every run records its
*stretches*: for each uninterrupted piece, the first and last env step, the threads, the
device, the CPU model, the start and end time, the code's git commit, and the machine's load
average sampled at every evaluation (how busy the machine was: wall time grows with it,
process CPU time barely does). The summary carries
them with the evaluation protocol and the definition version of the training clock, so that a
report can refuse to average what was measured differently.
"""

from __future__ import annotations

import datetime as dt
import functools
import math
import os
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
        "cpus": os.cpu_count(),
        "start": now(),
        "end": None,
        **git_state(),
    }


def close_stretch(stretch: dict[str, Any], step: int) -> dict[str, Any]:
    """``stretch`` brought up to env step ``step``, ending now (a copy)."""
    return {**stretch, "last_step": int(step), "end": now()}


def machine_load() -> float | None:
    """The machine's 1-minute load average (runnable processes, ``os.getloadavg``), or
    ``None`` where the platform has none."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def sample_load(stretch: dict[str, Any], load: float | None) -> dict[str, Any]:
    """``stretch`` with one more sample of the machine's load (a copy): ``load_samples``,
    ``load_mean`` and ``load_max`` over the samples so far. A load near the machine's
    ``cpus`` means every core was busy; above it, processes waited for a core."""
    if load is None or not math.isfinite(load):
        return dict(stretch)
    n = int(stretch.get("load_samples", 0))
    mean = float(stretch.get("load_mean", 0.0))
    peak = max(float(stretch.get("load_max", load)), load)
    return {
        **stretch,
        "load_samples": n + 1,
        # the running mean can land an ulp above equal samples: it never exceeds the maximum
        "load_mean": min((mean * n + load) / (n + 1), peak),
        "load_max": peak,
    }
