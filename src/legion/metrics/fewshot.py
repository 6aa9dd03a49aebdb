"""Few-shot improvement between loops of a repeated task stream: eq. (4) of the paper.

When a stream is trained several times ("loops"), each task has one success curve per
loop, recorded over the steps *within* the task (0 … T, with T the steps per task). The
improvement of a later loop over an earlier one is the difference of the areas under the
two curves, normalised by the largest possible area ``T × P_max``.

Because the normaliser does not depend on the loops, improvements add up:
``f(1→3) = f(1→2) + f(2→3)``, which Extended Data Table 2 of the paper shows within
rounding (for example reach: 19.63 % + 3.08 % = 22.71 %).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from legion.errors import LegionError
from legion.metrics._validate import (
    FloatArray,
    as_float_array,
    check_positive,
    check_range,
    check_steps,
    scalar_or_array,
)

__all__ = [
    "fewshot_improvement",
    "fewshot_improvement_matrix",
    "loop_improvements",
    "success_integral",
    "visit_curves",
]


def success_integral(steps: ArrayLike, success: ArrayLike) -> FloatArray | float:
    """Area under a success curve, ``∫ P(t) dt``, by the trapezoidal rule over ``steps``.

    ``success`` has shape ``(..., n_points)`` with the last axis along ``steps``
    (strictly increasing); the area covers ``steps[0]`` … ``steps[-1]`` only.
    """
    step_array = check_steps(steps)
    values = as_float_array(success, "success")
    if values.ndim == 0 or values.shape[-1] != step_array.size:
        raise LegionError(
            f"success: expected shape (..., {step_array.size}) to match the steps, "
            f"got {values.shape}"
        )
    if step_array.size < 2:
        raise LegionError("steps: at least two points are needed to integrate a curve")
    return scalar_or_array(np.trapezoid(values, x=step_array, axis=-1))


def fewshot_improvement(
    steps: ArrayLike,
    earlier: ArrayLike,
    later: ArrayLike,
    task_steps: float,
    p_max: float = 1.0,
) -> FloatArray | float:
    """Few-shot improvement ``f = (∫ P_later dt − ∫ P_earlier dt) / (T × P_max)``: eq. (4).

    ``earlier`` and ``later`` are the success curves of the same task in an earlier and a
    later loop, shape ``(..., n_points)`` (leading axes for tasks or seeds), sampled at
    ``steps``: the steps within the task, in ``[0, task_steps]``, strictly increasing.
    ``T = task_steps`` is the task's step budget and ``P_max`` the best achievable value
    (1.0 for success rates). Integration is trapezoidal. In [−1, 1]; positive when the
    later loop learns faster or better. Multiply by 100 for the percentages of Extended
    Data Table 2. Curves sampled on different steps must be put on one grid first
    (for example with ``numpy.interp``).
    """
    step_array = check_steps(steps)
    budget = check_positive(task_steps, "task_steps")
    best = check_positive(p_max, "p_max")
    if step_array.size and (step_array[0] < 0 or step_array[-1] > budget):
        raise LegionError(
            f"steps: eq. (4) integrates over the steps within one task, 0 … "
            f"task_steps={budget:g}, but the steps run from {step_array[0]:g} to "
            f"{step_array[-1]:g} (subtract the step at which the task starts)"
        )
    earlier_values = as_float_array(earlier, "earlier")
    later_values = as_float_array(later, "later")
    check_range(earlier_values, "earlier", 0.0, best)
    check_range(later_values, "later", 0.0, best)
    difference = success_integral(step_array, later_values) - success_integral(
        step_array, earlier_values
    )
    return scalar_or_array(np.asarray(difference, dtype=float) / (budget * best))


def fewshot_improvement_matrix(
    steps: ArrayLike, loops: ArrayLike, task_steps: float, p_max: float = 1.0
) -> FloatArray:
    """Improvement :func:`fewshot_improvement` for every ordered pair of loops.

    ``loops`` has shape ``(n_loops, ..., n_points)``: one success curve per loop, in loop
    order. Entry ``[a, b]`` is ``f`` from loop ``a`` to loop ``b`` (later minus earlier
    when ``a < b``); the result is antisymmetric, zero on the diagonal, shape
    ``(n_loops, n_loops, ...)``.
    """
    curves = as_float_array(loops, "loops")
    if curves.ndim < 2 or curves.shape[0] < 1:
        raise LegionError(f"loops: expected shape (n_loops, ..., n_points), got {curves.shape}")
    n_loops = curves.shape[0]
    result = np.zeros((n_loops, n_loops, *curves.shape[1:-1]))
    for a in range(n_loops):
        for b in range(n_loops):
            if a != b:
                result[a, b] = fewshot_improvement(steps, curves[a], curves[b], task_steps, p_max)
    return result


def visit_curves(
    steps: ArrayLike,
    step_in_task: ArrayLike,
    loop_of: ArrayLike,
    trained: Sequence[str],
    success: ArrayLike,
    task: str,
    n_loops: int,
) -> list[tuple[FloatArray, FloatArray]]:
    """The curves eq. (4) compares: ``task``'s success during each of its visits, one
    ``(step_in_task, success)`` pair per loop (the paper's Fig. 4c–g).

    The inputs describe a run's evaluations, one entry each: global ``steps``, steps into
    the visit being trained (``step_in_task``), its loop (0-based ``loop_of``), the task
    being ``trained``, and ``task``'s ``success``. A curve holds the evaluations made while
    ``task`` trained, preceded at step 0 by the last evaluation at or before the visit's
    start (0.0 when there is none); a loop in which ``task`` was never evaluated gives two
    empty arrays.
    """
    at = as_float_array(steps, "steps")
    into = as_float_array(step_in_task, "step_in_task")
    loops = np.asarray(loop_of, dtype=int)
    values = as_float_array(success, "success")
    if not (at.shape == into.shape == loops.shape == values.shape == (len(trained),)):
        raise LegionError(
            "steps, step_in_task, loop_of, trained and success must have one entry per "
            f"evaluation; got {at.shape}, {into.shape}, {loops.shape}, {len(trained)}, "
            f"{values.shape}"
        )
    is_task = np.array([t == task for t in trained], dtype=bool)
    out = []
    for loop in range(n_loops):
        rows = np.flatnonzero(is_task & (loops == loop))
        if not rows.size:
            out.append((np.zeros(0), np.zeros(0)))
            continue
        start = at[rows[0]] - into[rows[0]]
        before = np.flatnonzero(at <= start)
        first = values[before[-1]] if before.size else 0.0
        out.append((np.concatenate([[0.0], into[rows]]), np.concatenate([[first], values[rows]])))
    return out


def loop_improvements(
    curves: Sequence[tuple[ArrayLike, ArrayLike]], task_steps: float, p_max: float = 1.0
) -> dict[tuple[int, int], float]:
    """Eq. (4) between every earlier loop ``a`` and later loop ``b`` of one task, from its
    :func:`visit_curves`: ``{(a, b): f}``. Pairs whose curves were not evaluated at the same
    steps (or hold fewer than two points) are left out."""
    out: dict[tuple[int, int], float] = {}
    for a in range(len(curves)):
        for b in range(a + 1, len(curves)):
            (sa, pa), (sb, pb) = curves[a], curves[b]
            sa, sb = np.asarray(sa, dtype=float), np.asarray(sb, dtype=float)
            if sa.size >= 2 and np.array_equal(sa, sb):
                out[a, b] = float(fewshot_improvement(sa, pa, pb, task_steps, p_max))
    return out
