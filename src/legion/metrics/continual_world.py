"""Continual World's metrics, for comparison with that literature.

Definitions of Wołczyk et al., "Continual World: A Robotic Benchmark For Continual
Reinforcement Learning" (NeurIPS 2021), Section 3 "Metrics", and their released code:

- performance: average success over all tasks at the end of the stream, each task's
  success averaged over the last few evaluations;
- forgetting: ``F_i = p_i(end of task i) − p_i(end of stream)``, each value averaged over
  the last few evaluations of its window, averaged over *all* ``N`` tasks (the last task's
  value is 0 by construction, unlike eq. (2) of the LEGION paper, which leaves it out);
- forward transfer: ``FT_i = (AUC_i − AUC_i^b) / (1 − AUC_i^b)``, where ``AUC_i`` is the
  area under task ``i``'s success curve during its own training, normalised by the
  length of that interval, and ``AUC_i^b`` the same for a reference run that trains task
  ``i`` alone from scratch.

Evaluation histories have shape ``(..., n_evals, n_tasks)``: every task evaluated at each
global step of ``steps``, tasks in stream order, leading axes for seeds. Task ``i``
(0-based) is trained during steps ``(iΔ, (i+1)Δ]`` with ``Δ = task_steps``.
"""

from __future__ import annotations

from typing import Literal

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
    scalar_or_array,
)
from legion.metrics.lifelong import success_matrix_from_evaluations

__all__ = [
    "AucMethod",
    "cw_forgetting",
    "cw_forward_transfer",
    "cw_forward_transfer_from_auc",
    "cw_performance",
    "success_auc",
]

#: How :func:`success_auc` turns evaluations into a normalised area: ``"trapezoid"``
#: integrates over steps and divides by the covered span; ``"mean"`` averages the
#: evaluations, as Continual World's released code does.
AucMethod = Literal["trapezoid", "mean"]

#: Continual World averages the last five evaluations of a window.
DEFAULT_WINDOW = 5


def _history(steps: ArrayLike, success: ArrayLike, what: str) -> tuple[FloatArray, FloatArray]:
    step_array = check_steps(steps, f"{what} steps")
    values = as_float_array(success, what)
    if values.ndim < 2 or values.shape[-2] != step_array.size:
        raise LegionError(
            f"{what}: expected shape (..., {step_array.size}, n_tasks) to match the steps, "
            f"got {values.shape}"
        )
    check_range(values, what)
    return step_array, values


def cw_performance(success: ArrayLike, window: int = DEFAULT_WINDOW) -> FloatArray | float:
    """Continual World's performance: mean over tasks of each task's last ``window`` evaluations.

    ``success`` has shape ``(..., n_evals, n_tasks)``; returns one value per leading index.
    """
    values = as_float_array(success, "success")
    if values.ndim < 2:
        raise LegionError(f"success: expected shape (..., n_evals, n_tasks), got {values.shape}")
    check_range(values, "success")
    window = check_window(window)
    if values.shape[-2] < window:
        raise LegionError(
            f"success: {values.shape[-2]} evaluation(s), need at least window={window}"
        )
    return scalar_or_array(values[..., -window:, :].mean(axis=(-2, -1)))


def cw_forgetting(
    steps: ArrayLike, success: ArrayLike, task_steps: float, window: int = DEFAULT_WINDOW
) -> FloatArray:
    """Continual World's forgetting per task, with end-of-window averaging.

    ``F_i`` = mean of the last ``window`` evaluations of task ``i`` during its own training
    minus the mean of its last ``window`` evaluations of the stream; shape ``(..., N)``.
    The last task's value is 0 by construction and Continual World averages over all
    ``N`` tasks: take ``.mean(axis=-1)`` for its overall number.
    """
    step_array, values = _history(steps, success, "success")
    matrix = success_matrix_from_evaluations(step_array, values, task_steps, window)
    return np.diagonal(matrix, axis1=-2, axis2=-1) - matrix[..., :, -1]


def success_auc(
    steps: ArrayLike, success: ArrayLike, method: AucMethod = "trapezoid"
) -> FloatArray | float:
    """Normalised area under a success curve, in [0, 1].

    ``success`` has shape ``(..., n_points)`` along ``steps``. ``"trapezoid"``: trapezoidal
    integral divided by ``steps[-1] − steps[0]``; ``"mean"``: the mean of the points
    (Continual World's code; equal to the trapezoid for evenly spaced points up to the
    half weight of the two end points).
    """
    step_array = check_steps(steps)
    values = as_float_array(success, "success")
    if values.ndim == 0 or values.shape[-1] != step_array.size:
        raise LegionError(
            f"success: expected shape (..., {step_array.size}) to match the steps, "
            f"got {values.shape}"
        )
    check_range(values, "success")
    if method == "mean":
        if step_array.size < 1:
            raise LegionError("success: no evaluations to average")
        return scalar_or_array(values.mean(axis=-1))
    if method == "trapezoid":
        if step_array.size < 2:
            raise LegionError("success: at least two evaluations are needed for an area")
        span = step_array[-1] - step_array[0]
        return scalar_or_array(np.trapezoid(values, x=step_array, axis=-1) / span)
    raise LegionError(f"method must be 'trapezoid' or 'mean', got {method!r}")


def cw_forward_transfer_from_auc(auc: ArrayLike, reference_auc: ArrayLike) -> FloatArray | float:
    """Continual World's normalised forward transfer ``FT = (AUC − AUC^b) / (1 − AUC^b)``.

    ``auc``: normalised area under the task's curve during its training in the stream;
    ``reference_auc``: the same for the single-task reference run. At most 1; 0 when the
    stream learns the task as fast as training from scratch; NaN where ``AUC^b = 1`` (the
    reference leaves nothing to gain).
    """
    area = as_float_array(auc, "auc")
    reference = as_float_array(reference_auc, "reference_auc")
    check_range(area, "auc")
    check_range(reference, "reference_auc")
    gap = 1.0 - reference
    with np.errstate(divide="ignore", invalid="ignore"):
        result = np.where(gap > 0, (area - reference) / np.where(gap > 0, gap, 1.0), np.nan)
    return scalar_or_array(result)


def _task_auc(
    steps: FloatArray, values: FloatArray, start: float, end: float, method: AucMethod, what: str
) -> FloatArray | float:
    """AUC of one task's curve ``values`` (``..., n_evals``) over its training ``(start, end]``.

    The trapezoid also uses the evaluation at ``start`` when there is one (the curve's
    starting value); the mean uses only evaluations made during training, as Continual
    World's code does.
    """
    low = steps >= start if method == "trapezoid" else steps > start
    inside = np.flatnonzero(low & (steps <= end))
    if inside.size < (2 if method == "trapezoid" else 1):
        raise LegionError(
            f"{what}: too few evaluations between steps {start:g} and {end:g} for an area"
        )
    return success_auc(steps[inside], values[..., inside], method)


def cw_forward_transfer(
    steps: ArrayLike,
    success: ArrayLike,
    task_steps: float,
    reference_steps: ArrayLike,
    reference_success: ArrayLike,
    method: AucMethod = "trapezoid",
) -> FloatArray:
    """Continual World's normalised forward transfer per task, against single-task runs.

    ``success`` (``..., n_evals, N``) is the stream's evaluation history at ``steps``;
    ``reference_success`` (``..., n_ref_evals, N``) holds, in column ``i``, the success of
    a run that trains task ``i`` alone, evaluated at ``reference_steps`` (0 … ``task_steps``
    from the start of that run). Leading axes of the reference (its seeds) are averaged
    into one ``AUC_i^b``; leading axes of ``success`` are kept, shape ``(..., N)``. Take
    ``.mean(axis=-1)`` for the overall number.
    """
    step_array, values = _history(steps, success, "success")
    ref_steps, ref_values = _history(reference_steps, reference_success, "reference_success")
    if ref_values.shape[-1] != values.shape[-1]:
        raise LegionError(
            f"reference_success: {ref_values.shape[-1]} task column(s), the stream has "
            f"{values.shape[-1]}"
        )
    delta = check_positive(task_steps, "task_steps")
    per_task = []
    for task in range(values.shape[-1]):
        area = _task_auc(
            step_array, values[..., task], task * delta, (task + 1) * delta, method, "success"
        )
        reference = _task_auc(
            ref_steps, ref_values[..., task], 0.0, delta, method, "reference_success"
        )
        reference_mean = float(np.mean(reference))
        per_task.append(np.asarray(cw_forward_transfer_from_auc(area, reference_mean)))
    return np.stack(per_task, axis=-1)
