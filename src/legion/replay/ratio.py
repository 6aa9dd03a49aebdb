"""Per-task share of the sampled training batches over time (the paper's Fig. 4b).

Every recorded :meth:`~legion.replay.ReplayBuffer.sample` adds the batch's per-task counts
to a window; after ``record_every`` samples the window becomes one record (the counts
summed over the window, the number of transitions added so far, the number of recorded
samples so far) and a new window starts. A run of 10M updates with ``record_every=1000``
keeps 10,000 records. The counts are exact integers, so a record's shares sum to 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DataRatio", "RatioRecorder"]


@dataclass(frozen=True)
class DataRatio:
    """Batch composition records, one row per window of ``record_every`` samples.

    Attributes:
        steps: transitions added to the buffer when the window closed, shape (n_records,)
            (one per environment step in a lifelong run; non-decreasing).
        updates: recorded samples drawn so far when the window closed, shape (n_records,)
            (strictly increasing).
        task_ids: the task id of each column, ascending, shape (n_tasks,).
        counts: sampled transitions per task in each window, shape (n_records, n_tasks).
        shares: ``counts`` normalised per row; every row sums to 1.
    """

    steps: np.ndarray
    updates: np.ndarray
    task_ids: np.ndarray
    counts: np.ndarray
    shares: np.ndarray

    def rows(self) -> list[list[int | float]]:
        """Plain rows ``[step, update, share_0, ..., share_{n-1}]`` (for CSV writers)."""
        return [
            [int(s), int(u), *(float(x) for x in row)]
            for s, u, row in zip(self.steps, self.updates, self.shares)
        ]

    def header(self) -> list[str]:
        """Column names matching :meth:`rows`: ``step, update, task_<id>, ...``."""
        return ["step", "update", *(f"task_{int(t)}" for t in self.task_ids)]


def shares_from_counts(counts: np.ndarray) -> np.ndarray:
    """Row-normalise a (n_records, n_tasks) count array; rows with no data stay zero."""
    counts = np.asarray(counts, dtype=np.float64)
    totals = counts.sum(axis=1, keepdims=True)
    return np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)


class RatioRecorder:
    """Accumulates per-task batch counts into windows of ``record_every`` samples.

    Columns follow the buffer's task blocks (ascending task id); :meth:`insert_task` adds a
    zero column when the buffer first sees a task.
    """

    def __init__(self, record_every: int) -> None:
        if int(record_every) < 1:
            raise ValueError(f"record_every must be >= 1, got {record_every}")
        self.record_every = int(record_every)
        self.task_ids: list[int] = []
        self.window = np.zeros(0, dtype=np.int64)
        self.window_samples = 0
        self.n_samples = 0
        self.n_records = 0
        self._steps = np.zeros(16, dtype=np.int64)
        self._updates = np.zeros(16, dtype=np.int64)
        self._counts = np.zeros((16, 0), dtype=np.int64)

    def insert_task(self, rank: int, task_id: int) -> None:
        """Add a zero column for ``task_id`` at column ``rank``."""
        self.task_ids.insert(rank, int(task_id))
        self.window = np.insert(self.window, rank, 0)
        self._counts = np.insert(self._counts, rank, 0, axis=1)

    def observe(self, counts: np.ndarray, step: int) -> None:
        """Add one batch's per-column counts; close the window every ``record_every``."""
        self.window += counts
        self.window_samples += 1
        self.n_samples += 1
        if self.window_samples >= self.record_every:
            self._push(step)

    def _push(self, step: int) -> None:
        n = self.n_records
        if n == self._steps.shape[0]:
            grow = max(16, n)
            self._steps = np.concatenate([self._steps, np.zeros(grow, np.int64)])
            self._updates = np.concatenate([self._updates, np.zeros(grow, np.int64)])
            self._counts = np.concatenate(
                [self._counts, np.zeros((grow, self._counts.shape[1]), np.int64)]
            )
        self._steps[n] = step
        self._updates[n] = self.n_samples
        self._counts[n] = self.window
        self.n_records = n + 1
        self.window[:] = 0
        self.window_samples = 0

    def table(self, step: int, include_partial: bool = True) -> DataRatio:
        """All records so far; with ``include_partial`` the open window is a last row."""
        n = self.n_records
        steps, updates, counts = self._steps[:n], self._updates[:n], self._counts[:n]
        if include_partial and self.window_samples:
            steps = np.append(steps, step)
            updates = np.append(updates, self.n_samples)
            counts = np.vstack([counts, self.window[None, :]])
        counts = counts.copy()
        return DataRatio(
            steps=steps.copy(),
            updates=updates.copy(),
            task_ids=np.asarray(self.task_ids, dtype=np.int64),
            counts=counts,
            shares=shares_from_counts(counts),
        )

    # ------------------------------------------------------------------ state
    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """JSON-safe scalars and the record arrays."""
        n = self.n_records
        meta = {
            "record_every": self.record_every,
            "task_ids": list(self.task_ids),
            "window_samples": self.window_samples,
            "n_samples": self.n_samples,
            "n_records": n,
        }
        arrays = {
            "ratio_steps": self._steps[:n],
            "ratio_updates": self._updates[:n],
            "ratio_counts": self._counts[:n],
            "ratio_window": self.window,
        }
        return meta, arrays

    def load(self, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        """Restore from :meth:`state` output (shapes are checked by the caller)."""
        n = int(meta["n_records"])
        k = len(meta["task_ids"])
        self.record_every = int(meta["record_every"])
        self.task_ids = [int(t) for t in meta["task_ids"]]
        self.window_samples = int(meta["window_samples"])
        self.n_samples = int(meta["n_samples"])
        self.n_records = n
        size = max(16, n)
        self._steps = np.zeros(size, np.int64)
        self._updates = np.zeros(size, np.int64)
        self._counts = np.zeros((size, k), np.int64)
        self._steps[:n] = arrays["ratio_steps"]
        self._updates[:n] = arrays["ratio_updates"]
        self._counts[:n] = arrays["ratio_counts"]
        self.window = np.array(arrays["ratio_window"], dtype=np.int64)
