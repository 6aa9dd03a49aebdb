"""Share of each task in the training batches over a stream (the paper's Fig. 4b)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from legion.errors import LegionError
from legion.metrics._validate import FloatArray, as_float_array, check_finite, check_steps

__all__ = ["data_ratio", "share_while_trained"]


def data_ratio(
    counts: ArrayLike,
    steps: ArrayLike | None = None,
    smoothing_steps: float | None = None,
) -> FloatArray:
    """Per-task share of the sampled data, one row per record, each row summing to 1.

    ``counts`` has shape ``(n_records, n_tasks)``: for each record (a sampled batch, or a
    logging interval) how many transitions of each task were drawn; shares work too.
    With ``smoothing_steps`` the counts of all records in the trailing window
    ``(step − smoothing_steps, step]`` are pooled before normalising (``steps``, shape
    ``(n_records,)``, strictly increasing, is then required). A record or window with no
    data at all raises, since its shares are undefined.
    """
    values = as_float_array(counts, "counts")
    if values.ndim != 2:
        raise LegionError(f"counts: expected shape (n_records, n_tasks), got {values.shape}")
    check_finite(values, "counts")
    if np.any(values < 0):
        index = tuple(int(i) for i in np.argwhere(values < 0)[0])
        raise LegionError(f"counts: negative count {values[index]:g} at index {index}")
    step_array = None
    if steps is not None:
        step_array = check_steps(steps)
        if step_array.size != values.shape[0]:
            raise LegionError(f"steps: {step_array.size} step(s) for {values.shape[0]} record(s)")
    if smoothing_steps is None:
        pooled = values
    else:
        if step_array is None:
            raise LegionError("smoothing_steps needs the steps of the records")
        width = float(smoothing_steps)
        if not np.isfinite(width) or width <= 0:
            raise LegionError(f"smoothing_steps must be a positive number, got {smoothing_steps!r}")
        cumulative = np.concatenate([np.zeros((1, values.shape[1])), np.cumsum(values, axis=0)])
        first = np.searchsorted(step_array, step_array - width, side="right")
        last = np.arange(1, values.shape[0] + 1)
        pooled = np.maximum(cumulative[last] - cumulative[first], 0.0)
    totals = pooled.sum(axis=1, keepdims=True)
    if np.any(totals <= 0):
        record = int(np.argmax(totals[:, 0] <= 0))
        raise LegionError(f"counts: record {record} has no data, its shares are undefined")
    return pooled / totals


def share_while_trained(
    steps: ArrayLike,
    counts: ArrayLike,
    windows: list[tuple[float, float]],
    columns: list[int] | None = None,
) -> FloatArray:
    """Each task's mean share of the sampled data while it is the task being trained.

    ``counts`` (or shares) has shape ``(n_records, n_tasks)`` with the env step at which each
    record closed in ``steps`` (non-decreasing); ``windows[i] = (start, end)`` is a training
    window in env steps and ``columns[i]`` the column of the task trained in it (default
    ``i``). Its value is the mean of that column's share (:func:`data_ratio`) over the records
    that lie wholly inside the window: opened at or after ``start`` (the previous record
    closed there or later) and closed by ``end``; a record that also holds samples of the
    previous task is left out. 1 where a method trains on the current task alone (a buffer
    emptied per task); about ``1 / 2`` for the second task of a uniform replay of every
    transition, falling with each task added. NaN for a window with no such record.
    """
    step_array = check_steps(steps, strict=False)
    shares = data_ratio(counts)
    if step_array.size != shares.shape[0]:
        raise LegionError(f"steps: {step_array.size} step(s) for {shares.shape[0]} record(s)")
    columns = list(range(len(windows))) if columns is None else list(columns)
    if len(columns) != len(windows):
        raise LegionError(f"columns: {len(columns)} for {len(windows)} windows")
    bad = [c for c in columns if not 0 <= c < shares.shape[1]]
    if bad:
        raise LegionError(f"columns: {bad[0]} is not one of the {shares.shape[1]} task column(s)")
    opened = np.concatenate([[0.0], step_array[:-1]])  # the first record opened at step 0
    out = np.full(len(windows), np.nan)
    for i, ((start, end), column) in enumerate(zip(windows, columns)):
        inside = (opened >= start) & (step_array <= end) & (step_array > start)
        if inside.any():
            out[i] = float(shares[inside, column].mean())
    return out
