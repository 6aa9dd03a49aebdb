"""Metrics of lifelong learning: pure functions over NumPy arrays (no torch).

- :mod:`~legion.metrics.lifelong`: the success matrix, average success ``P(t)`` (eq. (1)),
  forgetting (eq. (2)) and forward transfer as Table 1 reports it (eq. (3) as printed is
  :func:`forward_transfer_printed`);
- :mod:`~legion.metrics.fewshot`: few-shot improvement between loops (eq. (4));
- :mod:`~legion.metrics.continual_world`: Continual World's performance, forgetting and
  normalised forward transfer;
- :mod:`~legion.metrics.data_ratio`: each task's share of the training batches (Fig. 4b);
- :mod:`~legion.metrics.aggregate`: mean, std and bootstrap interval over seeds;
- :mod:`~legion.metrics.statistics`: rliable's mean and IQM with stratified-bootstrap
  intervals, probability of improvement, and paired differences over shared seeds;
- :mod:`~legion.metrics.io`: the CSV layouts read by ``legion metrics``.

See ``docs/metrics.md`` for the definitions and how they were checked against the paper.

Names are imported on first use, so that ``import legion.metrics.cli`` (and with it
``legion --help``) does not load NumPy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from legion.metrics.aggregate import (
        SeedSummary,
        aggregate_seeds,
    )
    from legion.metrics.continual_world import (
        cw_forgetting,
        cw_forward_transfer,
        cw_forward_transfer_from_auc,
        cw_performance,
        success_auc,
    )
    from legion.metrics.data_ratio import (
        data_ratio,
        share_while_trained,
    )
    from legion.metrics.fewshot import (
        fewshot_improvement,
        fewshot_improvement_matrix,
        loop_improvements,
        success_integral,
        visit_curves,
    )
    from legion.metrics.io import (
        LoopCurves,
        read_curves,
        read_success_matrix,
        write_success_matrix,
    )
    from legion.metrics.lifelong import (
        LifelongMetrics,
        SuccessMatrix,
        average_success,
        forgetting,
        forward_transfer,
        forward_transfer_printed,
        lifelong_metrics,
        mean_forgetting,
        mean_forward_transfer,
        mean_forward_transfer_printed,
        success_matrix_from_evaluations,
        task_windows,
        zero_shot_success,
    )
    from legion.metrics.statistics import (
        Estimate,
        PairedDifference,
        improvement_probability,
        interquartile_mean,
        interval_estimates,
        paired_difference,
        probability_of_improvement,
    )

#: Public name -> submodule that defines it.
_EXPORTS = {
    "SeedSummary": "aggregate",
    "aggregate_seeds": "aggregate",
    "cw_forgetting": "continual_world",
    "cw_forward_transfer": "continual_world",
    "cw_forward_transfer_from_auc": "continual_world",
    "cw_performance": "continual_world",
    "success_auc": "continual_world",
    "data_ratio": "data_ratio",
    "share_while_trained": "data_ratio",
    "fewshot_improvement": "fewshot",
    "fewshot_improvement_matrix": "fewshot",
    "loop_improvements": "fewshot",
    "success_integral": "fewshot",
    "visit_curves": "fewshot",
    "LoopCurves": "io",
    "read_curves": "io",
    "read_success_matrix": "io",
    "write_success_matrix": "io",
    "LifelongMetrics": "lifelong",
    "SuccessMatrix": "lifelong",
    "average_success": "lifelong",
    "forgetting": "lifelong",
    "forward_transfer": "lifelong",
    "forward_transfer_printed": "lifelong",
    "lifelong_metrics": "lifelong",
    "mean_forgetting": "lifelong",
    "mean_forward_transfer": "lifelong",
    "mean_forward_transfer_printed": "lifelong",
    "success_matrix_from_evaluations": "lifelong",
    "task_windows": "lifelong",
    "zero_shot_success": "lifelong",
    "Estimate": "statistics",
    "PairedDifference": "statistics",
    "improvement_probability": "statistics",
    "interquartile_mean": "statistics",
    "interval_estimates": "statistics",
    "paired_difference": "statistics",
    "probability_of_improvement": "statistics",
}

__all__ = [
    "Estimate",
    "PairedDifference",
    "improvement_probability",
    "interquartile_mean",
    "interval_estimates",
    "paired_difference",
    "probability_of_improvement",
    "LifelongMetrics",
    "LoopCurves",
    "SeedSummary",
    "SuccessMatrix",
    "aggregate_seeds",
    "average_success",
    "cw_forgetting",
    "cw_forward_transfer",
    "cw_forward_transfer_from_auc",
    "cw_performance",
    "data_ratio",
    "share_while_trained",
    "fewshot_improvement",
    "fewshot_improvement_matrix",
    "forgetting",
    "forward_transfer",
    "forward_transfer_printed",
    "lifelong_metrics",
    "loop_improvements",
    "mean_forgetting",
    "mean_forward_transfer",
    "mean_forward_transfer_printed",
    "read_curves",
    "read_success_matrix",
    "success_auc",
    "success_integral",
    "success_matrix_from_evaluations",
    "task_windows",
    "visit_curves",
    "write_success_matrix",
    "zero_shot_success",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'legion.metrics' has no attribute {name!r}")
    loaded = importlib.import_module(f"legion.metrics.{module}")
    # every name of that module at once: importing legion.metrics.data_ratio binds the
    # package's ``data_ratio`` to the module, and the function of that name must win
    for other, where in _EXPORTS.items():
        if where == module:
            globals()[other] = getattr(loaded, other)
    return globals()[name]


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
