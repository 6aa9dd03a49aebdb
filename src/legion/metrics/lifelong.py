"""Lifelong-learning metrics over a success matrix: eqs. (1)-(3) and Table 1 of the paper.

Notation (paper, Methods, "Metrics"): ``N`` tasks are trained one after another for ``Δ``
steps each, so the stream lasts ``T = N Δ`` steps. ``P_i(t)`` is the success rate of task
``i`` at step ``t``; ``P_i(Δk)`` is its success after training on task ``k``.

A *success matrix* holds those values in the layout of Table 1: ``values[i, j]`` is the
success of task ``i`` (row, evaluated task) after training on task ``j`` (column), tasks in
stream order, indices 0-based here (column ``j`` is ``P_i(Δ(j+1))``). Every function below
also accepts a stack of matrices of shape ``(..., N, N)`` (for example one per seed) and
returns one result per matrix, so that seeds can be aggregated with
:func:`legion.metrics.aggregate_seeds`.

"NA" entries (no forgetting for the last task, no forward transfer for the first) are NaN.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from legion.errors import LegionError
from legion.metrics._validate import (
    FloatArray,
    as_float_array,
    check_positive,
    check_range,
    check_steps,
    check_window,
    json_number,
    mean_last_axis,
    scalar_or_array,
)

__all__ = [
    "LifelongMetrics",
    "SuccessMatrix",
    "average_success",
    "forgetting",
    "forward_transfer",
    "forward_transfer_printed",
    "lifelong_metrics",
    "mean_forgetting",
    "mean_forward_transfer",
    "mean_forward_transfer_printed",
    "success_matrix_from_evaluations",
    "zero_shot_success",
]


@dataclass(frozen=True, eq=False)
class SuccessMatrix:
    """Success of every task (rows) after training on each task of a stream (columns).

    ``values[i, j]`` is the success rate of task ``tasks[i]`` evaluated after training on
    task ``tasks[j]``, the layout of the paper's Table 1. The matrix is validated on
    construction: square, one name per task, names unique, values finite and in [0, 1].
    ``source`` names where the values came from (a file path) in error messages.
    """

    tasks: tuple[str, ...]
    values: FloatArray
    source: str = "success matrix"

    def __post_init__(self) -> None:
        tasks = tuple(str(name) for name in self.tasks)
        values = np.array(as_float_array(self.values, self.source), dtype=float)
        if values.ndim != 2 or values.shape[0] != values.shape[1]:
            raise LegionError(
                f"{self.source}: a success matrix must be square in tasks "
                f"(one row per evaluated task, one column per 'after task'), got shape "
                f"{values.shape}"
            )
        if len(tasks) != values.shape[0]:
            raise LegionError(
                f"{self.source}: {len(tasks)} task names for a {values.shape[0]}-task matrix"
            )
        seen: set[str] = set()
        for name in tasks:
            if not name.strip():
                raise LegionError(f"{self.source}: empty task name")
            if name in seen:
                raise LegionError(f"{self.source}: task '{name}' appears twice")
            seen.add(name)
        check_range(values, self.source)
        values.setflags(write=False)
        object.__setattr__(self, "tasks", tasks)
        object.__setattr__(self, "values", values)

    @classmethod
    def from_array(
        cls,
        values: ArrayLike,
        tasks: Sequence[str] | None = None,
        source: str = "success matrix",
    ) -> SuccessMatrix:
        """A matrix from an ``(N, N)`` array; tasks default to ``task1`` … ``taskN``."""
        array = as_float_array(values, source)
        if tasks is None:
            count = array.shape[0] if array.ndim else 0
            tasks = [f"task{i + 1}" for i in range(count)]
        return cls(tuple(tasks), array, source)

    @classmethod
    def from_csv(cls, path: str | Path) -> SuccessMatrix:
        """Read a matrix in the Table 1 layout; see :func:`legion.metrics.read_success_matrix`."""
        from legion.metrics.io import read_success_matrix

        return read_success_matrix(path)

    def to_csv(self, path: str | Path) -> None:
        """Write the matrix in the layout that :meth:`from_csv` reads."""
        from legion.metrics.io import write_success_matrix

        write_success_matrix(self, path)

    @property
    def n_tasks(self) -> int:
        """Number of tasks ``N`` in the stream."""
        return len(self.tasks)


def _matrix_values(success: SuccessMatrix | ArrayLike) -> FloatArray:
    """The ``(..., N, N)`` values of a matrix or stack of matrices, validated."""
    if isinstance(success, SuccessMatrix):
        return success.values
    values = as_float_array(success, "success matrix")
    if values.ndim < 2 or values.shape[-1] != values.shape[-2]:
        raise LegionError(
            f"success matrix: must be square in tasks, shape (..., N, N), got shape {values.shape}"
        )
    check_range(values, "success matrix")
    return values


def average_success(success: SuccessMatrix | ArrayLike, task_axis: int = -2) -> FloatArray | float:
    """Average success over tasks, ``P(t) = (1/N) Σ_i P_i(t)``: eq. (1).

    For a success matrix (the default ``task_axis=-2``, rows are tasks) this is the
    "Average" row of Table 1: one value per column, ``P(Δj)`` after training on task ``j``;
    its last entry is the final performance ``P(T)``. For evaluation histories of shape
    ``(..., n_evals, n_tasks)`` pass ``task_axis=-1`` to get the curve ``P(t)``.
    """
    if isinstance(success, SuccessMatrix):
        values = success.values
    else:
        values = as_float_array(success, "success")
        if values.ndim == 0:
            raise LegionError("success: expected an array with a task axis, got a scalar")
        check_range(values, "success")
    if values.shape[task_axis] == 0:
        raise LegionError("success: no tasks to average over")
    return scalar_or_array(values.mean(axis=task_axis))


def forgetting(success: SuccessMatrix | ArrayLike) -> FloatArray:
    """Forgetting per task, ``F_i = P_i(Δi) − P_i(T)``: eq. (2), first line.

    Success of task ``i`` right after training on it (the diagonal) minus its success at
    the end of the stream (the last column); in [−1, 1], lower is better, negative values
    are backward transfer. The last task has no forgetting (NA in Table 1): NaN.
    """
    values = _matrix_values(success)
    per_task = np.diagonal(values, axis1=-2, axis2=-1) - values[..., :, -1]
    per_task = np.array(per_task, dtype=float)
    per_task[..., -1] = np.nan
    return per_task


def mean_forgetting(success: SuccessMatrix | ArrayLike) -> FloatArray | float:
    """Overall forgetting ``F = 1/(N−1) Σ_{i=1}^{N−1} F_i``: eq. (2), second line.

    The signed mean over the first ``N − 1`` tasks (negative values included), as the
    "Average" entry of Table 1's Forgetting column (0.00). NaN for a one-task stream.
    """
    return mean_last_axis(forgetting(success)[..., :-1])


def forward_transfer(success: SuccessMatrix | ArrayLike) -> FloatArray:
    """Forward transfer per task as Table 1 reports it: ``FT_i = 1/(i−1) Σ_{k<i} P_i(Δk)``.

    The mean success of task ``i`` after training on each earlier task ``k < i``, that is
    the mean of row ``i`` over the columns left of the diagonal: how well earlier tasks
    alone solve task ``i`` before it is trained. In [0, 1], higher is better; NaN (NA) for
    the first task. This definition reproduces every Forward-transfer entry of Table 1
    (drawer-close 2.6/5 = 0.52, button-press 0.4/6 = 0.07, …) and its average 0.10. The
    printed eq. (3) averages ``P_k(Δk)`` instead; it is :func:`forward_transfer_printed`.
    """
    values = _matrix_values(success)
    n_tasks = values.shape[-1]
    earlier = np.tril(np.ones((n_tasks, n_tasks)), k=-1)
    sums = (values * earlier).sum(axis=-1)
    counts = np.arange(n_tasks, dtype=float)
    per_task = np.full(sums.shape, np.nan)
    per_task[..., 1:] = sums[..., 1:] / counts[1:]
    return per_task


def mean_forward_transfer(success: SuccessMatrix | ArrayLike) -> FloatArray | float:
    """Overall forward transfer ``FT = 1/(N−1) Σ_{i=2}^{N} FT_i`` of Table 1's definition.

    The mean of :func:`forward_transfer` over tasks 2 … N (the average 0.10 of Table 1).
    NaN for a one-task stream.
    """
    return mean_last_axis(forward_transfer(success)[..., 1:])


def forward_transfer_printed(success: SuccessMatrix | ArrayLike) -> FloatArray:
    """Forward transfer exactly as eq. (3) is printed: ``FT_i = 1/(i−1) Σ_{k<i} P_k(Δk)``.

    The mean of the diagonal entries of the earlier tasks (how well each earlier task was
    learned), NaN for the first task. It does not reproduce Table 1 (with Table 1's matrix
    its average is 0.87, the table reports 0.10); kept for comparison. The table's values
    come from :func:`forward_transfer`.
    """
    values = _matrix_values(success)
    diagonal = np.diagonal(values, axis1=-2, axis2=-1)
    cumulative = np.cumsum(diagonal, axis=-1)
    counts = np.arange(values.shape[-1], dtype=float)
    per_task = np.full(diagonal.shape, np.nan)
    per_task[..., 1:] = cumulative[..., :-1] / counts[1:]
    return per_task


def mean_forward_transfer_printed(success: SuccessMatrix | ArrayLike) -> FloatArray | float:
    """Overall forward transfer of the printed eq. (3): mean of :func:`forward_transfer_printed`
    over tasks 2 … N."""
    return mean_last_axis(forward_transfer_printed(success)[..., 1:])


def zero_shot_success(success: SuccessMatrix | ArrayLike) -> FloatArray:
    """Success of task ``i`` right before training on it, ``P_i(Δ(i−1))``; NaN for the first.

    The entry just left of the diagonal: the zero-shot performance the previous task's
    policy has on task ``i``. Not one of the paper's metrics; useful next to
    :func:`forward_transfer`, which averages all earlier columns.
    """
    values = _matrix_values(success)
    n_tasks = values.shape[-1]
    per_task = np.full(values.shape[:-1], np.nan)
    rows = np.arange(1, n_tasks)
    per_task[..., 1:] = values[..., rows, rows - 1]
    return per_task


def task_windows(steps: ArrayLike, task_steps: float, n_tasks: int) -> list[np.ndarray]:
    """Indices of the evaluations made while each task trained.

    Task ``j`` (0-based) of a stream is trained during global steps ``(jΔ, (j+1)Δ]`` with
    ``Δ = task_steps``; entry ``j`` of the result holds the (sorted) indices into ``steps``
    that fall in that interval, possibly none.
    """
    step_array = check_steps(steps)
    delta = check_positive(task_steps, "task_steps")
    return [
        np.flatnonzero((step_array > task * delta) & (step_array <= (task + 1) * delta))
        for task in range(n_tasks)
    ]


def success_matrix_from_evaluations(
    steps: ArrayLike, success: ArrayLike, task_steps: float, window: int = 1
) -> FloatArray:
    """The success matrix of a stream from its evaluation history.

    ``steps`` (``n_evals``,) are the global steps at which all tasks were evaluated and
    ``success`` (``..., n_evals, N``) the success of each task there, tasks in stream order.
    Column ``j`` of the result is the mean of the last ``window`` evaluations made while
    task ``j`` trained (:func:`task_windows`); ``window=1`` is the evaluation at the end of
    task ``j``, as in Table 1 (Continual World averages the last few). Returns an array
    ``(..., N, N)``; wrap a single one with :meth:`SuccessMatrix.from_array` to attach task
    names.
    """
    step_array = check_steps(steps)
    values = as_float_array(success, "success")
    if values.ndim < 2 or values.shape[-2] != step_array.size:
        raise LegionError(
            f"success: expected shape (..., {step_array.size}, n_tasks) to match the steps, "
            f"got {values.shape}"
        )
    check_range(values, "success")
    delta = check_positive(task_steps, "task_steps")
    window = check_window(window)
    columns = []
    for task, inside in enumerate(task_windows(step_array, delta, values.shape[-1])):
        if inside.size < window:
            raise LegionError(
                f"success: {inside.size} evaluation(s) during task {task + 1} "
                f"(steps {task * delta:g} < step <= {(task + 1) * delta:g}), "
                f"need at least window={window}"
            )
        columns.append(values[..., inside[-window:], :].mean(axis=-2))
    return np.stack(columns, axis=-1)


@dataclass(frozen=True, eq=False)
class LifelongMetrics:
    """Everything Table 1 reports for one success matrix.

    Per-task arrays follow ``tasks``; NA entries are NaN (``None`` in :meth:`to_dict`).
    """

    tasks: tuple[str, ...]
    success: FloatArray
    average_success: FloatArray
    forgetting: FloatArray
    forward_transfer: FloatArray
    mean_forgetting: float
    mean_forward_transfer: float

    @property
    def final_average_success(self) -> float:
        """``P(T)``: average success over all tasks at the end of the stream."""
        return float(self.average_success[-1])

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; NaN becomes ``None``."""
        return {
            "tasks": list(self.tasks),
            "success": [[json_number(v) for v in row] for row in self.success],
            "average_success": [json_number(v) for v in self.average_success],
            "final_average_success": json_number(self.final_average_success),
            "forgetting": [json_number(v) for v in self.forgetting],
            "mean_forgetting": json_number(self.mean_forgetting),
            "forward_transfer": [json_number(v) for v in self.forward_transfer],
            "mean_forward_transfer": json_number(self.mean_forward_transfer),
        }


def lifelong_metrics(matrix: SuccessMatrix) -> LifelongMetrics:
    """Average row (eq. (1)), forgetting (eq. (2)) and forward transfer (Table 1's definition)."""
    return LifelongMetrics(
        tasks=matrix.tasks,
        success=np.array(matrix.values),
        average_success=np.asarray(average_success(matrix), dtype=float),
        forgetting=forgetting(matrix),
        forward_transfer=forward_transfer(matrix),
        mean_forgetting=float(scalar_or_array(mean_forgetting(matrix))),
        mean_forward_transfer=float(scalar_or_array(mean_forward_transfer(matrix))),
    )
