"""Run reports: tables, plots and knowledge-space t-SNE of one or more runs.

``legion report RUN_DIR [RUN_DIR ...] [--out DIR]`` writes a self-contained HTML page
(``report.html``, images embedded) and its Markdown twin (``report.md`` with
``figures/*.png``). Inputs are run folders or run summaries (``summary.json``, the files
under ``results/``); runs of one method and setting are seeds of one group and are
aggregated. Every metric comes from :mod:`legion.metrics`. See ``docs/report.md``.

- :mod:`~legion.report.runs`: reading and validating runs, grouping seeds;
- :mod:`~legion.report.tables`: the success matrix and the comparison of methods;
- :mod:`~legion.report.knowledge`: knowledge-space snapshots, t-SNE, component count;
- :mod:`~legion.report.plots`: the figures (matplotlib);
- :mod:`~legion.report.render`: HTML and Markdown;
- :mod:`~legion.report.build`: putting it together (:func:`build_report`).

Importing this package imports nothing heavy; matplotlib and scikit-learn load only while a
report is drawn.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from legion.report.build import ReportOptions, build_report, make_report
    from legion.report.runs import RunGroup, RunRecord, group_runs, load_run, load_runs

_EXPORTS = {
    "ReportOptions": "build",
    "build_report": "build",
    "make_report": "build",
    "RunGroup": "runs",
    "RunRecord": "runs",
    "group_runs": "runs",
    "load_run": "runs",
    "load_runs": "runs",
}

__all__ = [
    "ReportOptions",
    "RunGroup",
    "RunRecord",
    "build_report",
    "group_runs",
    "load_run",
    "load_runs",
    "make_report",
]


def __getattr__(name: str) -> Any:
    import importlib

    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'legion.report' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"legion.report.{module}"), name)
    globals()[name] = value
    return value
