"""The run's clock and its training statistics.

:class:`RunClock` splits a run's wall time into training (``train_seconds``: the visits less
their evaluations) and evaluation (``eval_seconds``), and counts the process's CPU time over
the same stretches (``cpu_seconds``, evaluations included: what a run costs whatever else
shares the machine, where wall time grows with the load); :class:`TrainStats` keeps the update
statistics between two log rows, on the device, and checks them when it averages them.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from legion.agents.sac import STAT_NAMES
from legion.errors import NonFiniteError

#: Version of the training clock's definition (``train_seconds``): 2 since evaluation time is
#: no longer counted in it (version 1 counted it).
TRAIN_CLOCK_VERSION = 2


class RunClock:
    """Training and evaluation seconds; training time runs between :meth:`start` (a visit
    starts or resumes) and :meth:`stop`, less the evaluations made meanwhile."""

    def __init__(self) -> None:
        self.train_seconds = 0.0
        self.eval_seconds = 0.0
        self.cpu_seconds: float | None = 0.0
        """None for a run resumed from a checkpoint that did not count it."""
        self._started: tuple[float, float] | None = None
        self._cpu0 = 0.0

    def start(self) -> None:
        self._started = (time.perf_counter(), self.eval_seconds)
        self._cpu0 = time.process_time()

    def process_seconds(self) -> float | None:
        """CPU seconds of the process (all its threads) while the clock ran, so far."""
        if self.cpu_seconds is None or self._started is None:
            return self.cpu_seconds
        return self.cpu_seconds + (time.process_time() - self._cpu0)

    def training_seconds(self) -> float:
        """Training time so far, the stretch under way included."""
        if self._started is None:
            return self.train_seconds
        t0, evals0 = self._started
        return self.train_seconds + (time.perf_counter() - t0) - (self.eval_seconds - evals0)

    def stop(self) -> None:
        self.train_seconds = self.training_seconds()
        self.cpu_seconds = self.process_seconds()
        self._started = None


class TrainStats:
    """The :data:`~legion.agents.sac.STAT_NAMES` of every update since the last row, one
    preallocated tensor (no host sync per update)."""

    def __init__(self, rows: int, device: str | torch.device = "cpu") -> None:
        # on the update's device: writing a row is a device-side copy, not a host sync
        self.stats = torch.zeros(rows, len(STAT_NAMES), device=device)
        self.steps = np.zeros(rows, dtype=np.int64)
        self.n = 0

    @property
    def full(self) -> bool:
        return self.n == self.stats.shape[0]

    def add(self, stats: torch.Tensor, step: int) -> None:
        self.stats[self.n] = stats
        self.steps[self.n] = step
        self.n += 1

    def finite(self) -> bool:
        return not self.n or bool(torch.isfinite(self.stats[: self.n]).all())

    def mean(self, context: Callable[[], tuple[str, str]]) -> dict[str, float] | None:
        """The average of the rows so far (None if there are none), and a fresh start;
        :class:`NonFiniteError` naming the statistic and its env step if one is not finite,
        with ``context()``: (where the loop is, its last checkpoint's name)."""
        if self.n == 0:
            return None
        rows = self.stats[: self.n]
        finite = torch.isfinite(rows)
        if not bool(finite.all()):
            r, c = (~finite).nonzero()[0].tolist()
            where, last_checkpoint = context()
            raise NonFiniteError(
                f"non-finite {STAT_NAMES[c]} at env step {int(self.steps[r]):,} ({where}); the "
                f"run stopped, its last checkpoint ({last_checkpoint}) is intact"
            )
        mean = dict(zip(STAT_NAMES, rows.mean(0).tolist()))
        self.n = 0
        return mean

    def state(self) -> tuple[torch.Tensor, list[int]]:
        return self.stats[: self.n].cpu().clone(), self.steps[: self.n].tolist()

    def load(self, stats: torch.Tensor, steps: list[int]) -> None:
        n = len(steps)
        self.stats[:n] = stats
        self.steps[:n] = steps
        self.n = n
