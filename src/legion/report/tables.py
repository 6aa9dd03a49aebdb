"""The report's numbers: success matrices, their metrics and the comparison of methods.

Every metric comes from :mod:`legion.metrics`; this module only stacks the seeds of a
group, calls the metric functions and formats the results as :class:`Table` objects that
the HTML and Markdown writers render.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from legion.errors import LegionError
from legion.metrics import (
    SeedSummary,
    aggregate_seeds,
    average_success,
    cw_forgetting,
    cw_performance,
    forgetting,
    forward_transfer,
    loop_improvements,
    mean_forgetting,
    mean_forward_transfer,
    success_matrix_from_evaluations,
    task_windows,
    visit_curves,
)
from legion.metrics.statistics import (
    Estimate,
    interval_estimates,
    paired_difference,
    probability_of_improvement,
)
from legion.report.runs import RunGroup, RunRecord, protocol_key

__all__ = [
    "MatrixMetrics",
    "Table",
    "comparison_table",
    "fewshot_table",
    "fmt_ci",
    "memorisation_table",
    "paired_table",
    "reference_group",
    "loop_curves",
    "fmt",
    "fmt_summary",
    "matrix_metrics",
    "matrix_table",
    "on_common_grid",
    "seed_curve",
    "window_matrix_metrics",
]


@dataclass(frozen=True)
class Table:
    """A rendered table: header, rows of cell text, an explanatory note."""

    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""


def fmt(value: float, digits: int = 2) -> str:
    """A number with ``digits`` decimals, ``NA`` for NaN/None."""
    if value is None or not math.isfinite(float(value)):
        return "NA"
    return f"{float(value):.{digits}f}"


def fmt_summary(
    summary: SeedSummary, index: int | tuple[int, ...] | None = None, digits: int = 2
) -> str:
    """``mean ± std`` of one entry of a seed summary (just the mean for one seed)."""
    mean = summary.mean if index is None else np.asarray(summary.mean)[index]
    std = summary.std if index is None else np.asarray(summary.std)[index]
    if not math.isfinite(float(mean)):
        return "NA"
    if not math.isfinite(float(std)):
        return fmt(mean, digits)
    return f"{fmt(mean, digits)} ± {fmt(std, digits)}"


def fmt_ci(estimate: Estimate | SeedSummary, digits: int = 2) -> str:
    """``mean [low, high]``: a value with its confidence interval (just the value where the
    interval collapses, e.g. one seed)."""
    if isinstance(estimate, SeedSummary):
        value, low, high = estimate.mean, estimate.ci_low, estimate.ci_high
    else:
        value, low, high = estimate.value, estimate.ci_low, estimate.ci_high
    if value is None or not math.isfinite(float(value)):
        return "NA"
    if not (math.isfinite(float(low)) and math.isfinite(float(high))):
        return fmt(value, digits)
    shown = fmt(value, digits)
    if fmt(low, digits) == shown == fmt(high, digits):
        # a collapsed interval (every seed the same value), or one narrower than the digits
        return shown
    return f"{shown} [{fmt(low, digits)}, {fmt(high, digits)}]"


#: The fewest pairs whose bootstrap interval a paired comparison is read by: with one or two
#: the interval is the value itself or nearly, so no verdict is given.
MIN_PAIRS = 3


def fmt_noise(estimate: Estimate, pairs: int) -> str:
    """A paired difference's verdict: ``inside the noise`` (0 in its interval), ``outside``,
    or ``too few pairs`` below :data:`MIN_PAIRS`."""
    if pairs < MIN_PAIRS:
        return "too few pairs"
    return "inside the noise" if estimate.ci_low <= 0.0 <= estimate.ci_high else "outside"


def _aggregate(values: np.ndarray) -> SeedSummary:
    return aggregate_seeds(values)


def is_square(run: RunRecord) -> bool:
    """Whether the run's matrices are Table 1 matrices: rows and columns the same tasks."""
    return tuple(run.tasks) == tuple(run.stream_tasks) == tuple(run.matrix_columns)


@dataclass(frozen=True)
class MatrixMetrics:
    """The success matrix of one loop of a group, seeds aggregated.

    ``matrix`` is the per-entry mean over seeds (Table 1 prints the mean), ``matrix_std``
    its standard deviation; ``window`` is how many evaluations at the end of each task's
    window every entry averages (1: Table 1's single end-of-task evaluation).
    ``forgetting``, ``forward_transfer`` (per task) and their overall values are seed
    summaries of the per-seed metrics; they are ``None`` where the matrix is not square in
    tasks or holds an NA entry.
    """

    loop: int
    tasks: tuple[str, ...]
    columns: tuple[str, ...]
    n_seeds: int
    matrix: np.ndarray
    matrix_std: np.ndarray
    average_row: np.ndarray
    forgetting: SeedSummary | None
    mean_forgetting: SeedSummary | None
    forward_transfer: SeedSummary | None
    mean_forward_transfer: SeedSummary | None
    window: int = 1


def matrix_metrics(group: RunGroup, loop: int = 0) -> MatrixMetrics:
    """Seed-aggregated success matrix of ``loop`` (0-based) with its Table 1 metrics."""
    runs = [r for r in group.runs if loop < len(r.matrices)]
    return _stacked_metrics(np.stack([r.matrices[loop] for r in runs]), runs[0], loop)


def _stacked_metrics(
    stack: np.ndarray, first: RunRecord, loop: int, window: int = 1
) -> MatrixMetrics:
    """Seed summaries of a stack of success matrices ``(n_seeds, n_tasks, n_columns)``."""
    entries = _aggregate(stack)
    metrics: dict[str, SeedSummary | None] = dict.fromkeys(("f", "mf", "ft", "mft"), None)
    if is_square(first) and np.isfinite(stack).all():
        metrics = {
            "f": _aggregate(forgetting(stack)),
            "mf": _aggregate(np.asarray(mean_forgetting(stack))),
            "ft": _aggregate(forward_transfer(stack)),
            "mft": _aggregate(np.asarray(mean_forward_transfer(stack))),
        }
        average_row = np.asarray(average_success(np.asarray(entries.mean)))
    else:
        with np.errstate(invalid="ignore"):
            average_row = np.nanmean(np.asarray(entries.mean), axis=0)
    return MatrixMetrics(
        loop=loop,
        tasks=first.tasks,
        columns=first.matrix_columns,
        n_seeds=len(stack),
        matrix=np.asarray(entries.mean, dtype=float),
        matrix_std=np.asarray(entries.std, dtype=float),
        average_row=average_row,
        forgetting=metrics["f"],
        mean_forgetting=metrics["mf"],
        forward_transfer=metrics["ft"],
        mean_forward_transfer=metrics["mft"],
        window=window,
    )


def _evaluations_per_window(run: RunRecord) -> int:
    """The fewest evaluations made while any one task of a run trained."""
    windows = task_windows(run.eval_steps, run.steps_per_task, len(run.stream_tasks))
    return min(w.size for w in windows)


def window_matrix_metrics(group: RunGroup) -> MatrixMetrics | None:
    """The success matrix whose entry (i, j) is task i's mean success over all evaluations
    made while task j trained, instead of the one evaluation at its end
    (:func:`legion.metrics.success_matrix_from_evaluations` with the whole window), with the
    same Table 1 metrics. Steadier than single end-of-task evaluations, which on a fixed
    layout with deterministic actions are near 0 or 1. ``None`` unless every seed is a
    one-loop lifelong run over its evaluated tasks with more than one evaluation per
    window (with one, it is :func:`matrix_metrics`' matrix)."""
    runs = group.runs
    if any(r.mode != "lifelong" or r.loops != 1 or not is_square(r) for r in runs):
        return None
    window = min(_evaluations_per_window(r) for r in runs)
    if window <= 1:
        return None
    stack = np.stack(
        [
            success_matrix_from_evaluations(r.eval_steps, r.eval_success, r.steps_per_task, window)
            for r in runs
        ]
    )
    return _stacked_metrics(stack, runs[0], 0, window)


def matrix_table(m: MatrixMetrics, loops: int = 1) -> Table:
    """Table 1's layout: one row per evaluated task, one column per "after task", then the
    forgetting and forward-transfer columns and the Average row."""
    has_metrics = m.forgetting is not None
    header = ["#", "task"] + [str(j + 1) for j in range(len(m.columns))]
    if has_metrics:
        header += ["Forgetting", "Forward transfer"]
    rows = []
    for i, task in enumerate(m.tasks):
        row = [str(i + 1), task] + [fmt(v) for v in m.matrix[i]]
        if has_metrics:
            row += [fmt_summary(m.forgetting, i), fmt_summary(m.forward_transfer, i)]
        rows.append(row)
    average = ["", "Average"] + [fmt(v) for v in m.average_row]
    if has_metrics:
        average += [fmt_summary(m.mean_forgetting), fmt_summary(m.mean_forward_transfer)]
    rows.append(average)
    seeds = f"mean over {m.n_seeds} seeds" if m.n_seeds > 1 else "one seed"
    loop = f", loop {m.loop + 1}" if loops > 1 else ""
    columns = ", ".join(f"{j + 1} = {t}" for j, t in enumerate(m.columns))
    if m.window > 1:
        entries = (
            f"Success of each task (rows) averaged over the last {m.window} evaluations made "
            f"while task j trained (columns: {columns}), instead of the one at its end"
        )
    else:
        entries = f"Success of each task (rows) after training on task j (columns: {columns})"
    note = (
        f"{entries}; {seeds}. Forgetting F_i = P_i(after task i) − P_i(end), eq. (2), "
        "averaged over tasks 1…N−1; forward transfer FT_i = mean of row i left of the "
        "diagonal, as in Table 1, averaged over tasks 2…N; Average row: P after task j, eq. (1)."
    )
    if m.n_seeds > 1 and has_metrics:
        note += " Metric columns: mean ± sample standard deviation over seeds."
    if not has_metrics:
        note += (
            " (No forgetting or forward transfer: the matrix is not square in tasks or has "
            "NA entries.)"
        )
    title = "Success matrix" + (", window means" if m.window > 1 else "") + loop
    return Table(title=title, header=header, rows=rows, note=note)


def on_common_grid(
    steps: Sequence[np.ndarray], values: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Put per-seed curves on one step grid: ``(grid, stacked (n_seeds, n_grid, ...))``.

    When every seed was evaluated at the same steps these are returned as they are;
    otherwise each curve is linearly interpolated (``numpy.interp``, per column) onto the
    union of the steps, within the range every seed covers.
    """
    if all(len(s) == len(steps[0]) and np.array_equal(s, steps[0]) for s in steps):
        return np.asarray(steps[0], dtype=float), np.stack([np.asarray(v, float) for v in values])
    grid = np.unique(np.concatenate([np.asarray(s, float) for s in steps]))
    low = max(float(np.min(s)) for s in steps)
    high = min(float(np.max(s)) for s in steps)
    grid = grid[(grid >= low) & (grid <= high)]
    out = []
    for s, v in zip(steps, values):
        v = np.asarray(v, float)
        flat = v.reshape(len(s), -1)
        cols = [np.interp(grid, s, flat[:, c]) for c in range(flat.shape[1])]
        out.append(np.stack(cols, axis=-1).reshape((len(grid),) + v.shape[1:]))
    return grid, np.stack(out)


def seed_curve(group: RunGroup) -> tuple[np.ndarray, np.ndarray, SeedSummary]:
    """Average success ``P(t)`` (eq. (1)) of every seed on one grid and its seed summary:
    ``(steps, per-seed curves (n_seeds, n_steps), summary)``."""
    curves = [np.asarray(average_success(r.eval_success, task_axis=-1)) for r in group.runs]
    grid, stacked = on_common_grid([r.eval_steps for r in group.runs], curves)
    return grid, stacked, _aggregate(stacked)


@dataclass(frozen=True)
class _RunNumbers:
    final_average: float
    forgetting: float
    forward: float
    wall: float
    cpu: float
    speed: float
    cw_performance: float
    cw_forgetting: float


#: Evaluations Continual World averages at the end of a window (``legion.metrics``' default).
CW_WINDOW = 5


def _continual_world(run: RunRecord) -> tuple[float, float]:
    """Continual World's performance and mean forgetting (end-of-window averages of the last
    :data:`CW_WINDOW` evaluations) of a one-loop lifelong run; NaN where they don't apply
    (multi-task or repeated streams, too few evaluations per task)."""
    if run.mode != "lifelong" or run.loops != 1 or run.tasks != run.stream_tasks:
        return math.nan, math.nan
    steps, success = run.eval_steps, run.eval_success
    try:
        performance = float(cw_performance(success, CW_WINDOW))
        forgot = cw_forgetting(steps, success, run.steps_per_task, CW_WINDOW)
    except LegionError:
        return math.nan, math.nan
    return performance, float(np.mean(forgot))


def _run_numbers(run: RunRecord, loop: int = 0) -> _RunNumbers:
    matrix = run.matrices[loop]
    square = is_square(run) and np.isfinite(matrix).all()
    performance, cw_forgot = _continual_world(run)
    return _RunNumbers(
        final_average=float(np.asarray(average_success(matrix))[-1])
        if square
        else float(np.nanmean(matrix[:, -1])),
        forgetting=float(mean_forgetting(matrix)) if square else math.nan,
        forward=float(mean_forward_transfer(matrix)) if square else math.nan,
        wall=run.train_seconds + run.eval_seconds,
        cpu=math.nan if run.cpu_seconds is None else run.cpu_seconds,
        speed=run.global_step / run.train_seconds if run.train_seconds > 0 else math.nan,
        cw_performance=performance,
        cw_forgetting=cw_forgot,
    )


def _final_task_success(run: RunRecord, tasks: Sequence[str] | None = None) -> np.ndarray:
    """Each task's success after the last task of the stream (the last column of the first
    loop's matrix), shape ``(n_tasks,)``: in the run's own order, or in the order of ``tasks``
    (NaN for a task the run has not), so that runs of one stream in other orders line up."""
    final = np.asarray(run.matrices[0][:, -1], dtype=float)
    if tasks is None:
        return final
    where = {t: i for i, t in enumerate(run.tasks)}
    return np.array([final[where[t]] if t in where else np.nan for t in tasks])


def _episodes(group: RunGroup) -> str:
    counts = sorted({r.episodes_per_task for r in group.runs})
    return "/".join(str(c) for c in counts) if counts and counts[0] else "?"


def comparison_table(groups: Sequence[RunGroup]) -> Table:
    """One row per method (group): final success (mean and IQM over seeds × tasks, rliable's
    stratified-bootstrap 95 % intervals), forgetting, forward transfer and Continual World's
    numbers (percentile-bootstrap 95 % intervals over seeds), wall time and env steps/s."""
    header = [
        "method",
        "stream",
        "seeds",
        "episodes per task",
        "average success P(T) [95% CI]",
        "IQM of final success [95% CI]",
        "forgetting [95% CI]",
        "forward transfer",
        "performance (CW) [95% CI]",
        "forgetting (CW) [95% CI]",
        "wall time (s)",
        "CPU time (s)",
        "env steps/s",
    ]
    rows = []
    finals = {
        str(k): np.stack([_final_task_success(r) for r in g.runs])
        for k, g in enumerate(groups)
        if all(np.isfinite(_final_task_success(r)).all() for r in g.runs)
    }
    aggregates = interval_estimates(finals) if finals else {}
    for k, group in enumerate(groups):
        numbers = [_run_numbers(r) for r in group.runs]

        def column(name: str, numbers: list[_RunNumbers] = numbers) -> SeedSummary:
            return _aggregate(np.array([getattr(n, name) for n in numbers]))

        first = group.first
        agg = aggregates.get(str(k))
        rows.append(
            [
                group.label,
                " → ".join(first.stream_tasks) + (f" × {first.loops}" if first.loops > 1 else ""),
                ", ".join(str(s) for s in group.seeds),
                _episodes(group),
                fmt_ci(agg["mean"]) if agg else fmt_ci(column("final_average")),
                fmt_ci(agg["iqm"]) if agg else "NA",
                fmt_ci(column("forgetting")),
                fmt_summary(column("forward")),
                fmt_ci(column("cw_performance")),
                fmt_ci(column("cw_forgetting")),
                fmt_summary(column("wall"), digits=0),
                fmt_summary(column("cpu"), digits=0),
                fmt_summary(column("speed"), digits=0),
            ]
        )
    note = (
        "From the first loop's success matrix of every seed: average success after the last "
        "task (eq. (1)) and its interquartile mean over seeds × tasks, both with rliable's "
        "stratified-bootstrap 95 % intervals; forgetting (eq. (2)) and forward transfer "
        "(Table 1's definition); performance and forgetting (CW): Continual World's versions, "
        f"averaging the last {CW_WINDOW} evaluations of the stream and of each task's own "
        "window (NA for multi-task or repeated streams). Intervals of forgetting and the CW "
        "numbers: percentile bootstrap of the mean over seeds. Forward transfer, wall time "
        "(training + evaluation), CPU time (the process's, training + evaluation; it does not "
        "grow when the run shares the machine, NA where not recorded) and env steps/s (env "
        "steps / training time): mean ± sample "
        "standard deviation over seeds. 'episodes per task': evaluation episodes behind each "
        "task's success rate at one evaluation. With three seeds an interval is wide: read "
        "overlapping intervals as 'not separated'."
    )
    return Table(title="Methods compared", header=header, rows=rows, note=note)


def reference_group(groups: Sequence[RunGroup], label: str | None = None) -> RunGroup:
    """The group the paired comparisons are made against: the one labelled ``label`` (else
    the first of that method), else the first LEGION group, else the first group."""
    if label is not None:
        for g in [g for g in groups if g.label == label] + [g for g in groups if g.agent == label]:
            return g
        raise LegionError(
            f"no method {label!r} among the runs; methods: {', '.join(g.label for g in groups)}"
        )
    return next((g for g in groups if g.agent == "legion"), groups[0])


def _shared_seeds(a: RunGroup, b: RunGroup) -> list[int]:
    return sorted(set(a.seeds) & set(b.seeds))


def paired_table(groups: Sequence[RunGroup], reference: RunGroup) -> Table | None:
    """The reference method against every other method that shares its training seeds and
    its evaluation protocol: the paired difference (reference − other) of the final average
    success and of forgetting over the shared seeds, with paired-bootstrap 95 % intervals,
    and rliable's probability of improvement P(reference > other)."""
    header = [
        "reference − method",
        "shared seeds",
        "Δ average success P(T) [95% CI]",
        "Δ forgetting [95% CI]",
        "P(reference > method) [95% CI]",
        "verdict on P(T)",
    ]
    rows = []
    ref_runs = {r.seed: r for r in reference.runs}
    for group in groups:
        if group is reference:
            continue
        seeds = _shared_seeds(reference, group)
        other = {r.seed: r for r in group.runs}
        same = [s for s in seeds if protocol_key(ref_runs[s]) == protocol_key(other[s])]
        if len(same) < 2:
            continue
        mine = [_run_numbers(ref_runs[s]) for s in same]
        theirs = [_run_numbers(other[s]) for s in same]
        d_success = paired_difference(
            [n.final_average for n in mine], [n.final_average for n in theirs]
        )
        forget = (
            [n.forgetting for n in mine],
            [n.forgetting for n in theirs],
        )
        d_forget = (
            fmt_ci(paired_difference(*forget))
            if np.isfinite(np.concatenate(forget)).all()
            else "NA"
        )
        names = ref_runs[same[0]].tasks  # every run's tasks in the reference's order
        x = np.stack([_final_task_success(ref_runs[s], names) for s in same])
        y = np.stack([_final_task_success(other[s], names) for s in same])
        poi = (
            fmt_ci(probability_of_improvement(x, y))
            if np.isfinite(x).all() and np.isfinite(y).all() and x.shape == y.shape
            else "NA"
        )
        if d_success.inside_noise:
            verdict = "inside the noise"
        else:
            verdict = "reference higher" if d_success.value > 0 else "reference lower"
        rows.append(
            [
                f"{reference.label} − {group.label}",
                ", ".join(str(s) for s in same),
                fmt_ci(d_success),
                d_forget,
                poi,
                verdict,
            ]
        )
    if not rows:
        return None
    note = (
        "Pairs are the same training seed of both methods, evaluated on the same layouts "
        "(same protocol); Δ is the mean over those seeds of the per-seed difference, its "
        "interval the percentile bootstrap that resamples pairs. 'inside the noise': the "
        "interval holds 0. P(reference > method): rliable's probability of improvement over "
        "the final per-task success, with its stratified-bootstrap interval."
    )
    return Table(
        title=f"Paired comparisons against {reference.label}", header=header, rows=rows, note=note
    )


def memorisation_table(groups: Sequence[RunGroup]) -> Table | None:
    """Held-out success against the training layout's own success at the end of the stream,
    for the groups that measured both (fixed-layout training): the gap is memorisation."""
    header = [
        "method",
        "seeds",
        "training layout: final average [95% CI]",
        "held-out layouts: final average [95% CI]",
        "gap (training − held-out) [95% CI]",
    ]
    rows = []
    for group in groups:
        runs = [r for r in group.runs if r.eval_train_layout is not None]
        if not runs:
            continue
        on_train = np.array([float(np.mean(r.eval_train_layout[-1])) for r in runs])
        held = np.array([float(np.mean(r.eval_success[-1])) for r in runs])
        rows.append(
            [
                group.label,
                ", ".join(str(r.seed) for r in runs),
                fmt_ci(_aggregate(on_train)),
                fmt_ci(_aggregate(held)),
                fmt_ci(paired_difference(on_train, held)),
            ]
        )
    if not rows:
        return None
    note = (
        "At the last evaluation of the stream, every task's success on the one layout the run "
        "trained on (one deterministic episode) and on the held-out layouts (one episode each), "
        "averaged over tasks; intervals: percentile bootstrap over seeds, the gap's pairs the "
        "two numbers of one seed. A policy that memorised its training layouts scores high on "
        "the first and low on the second."
    )
    return Table(
        title="Training layout against held-out layouts", header=header, rows=rows, note=note
    )


def loop_curves(run: RunRecord, task: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Success of ``task`` during each of its visits, one ``(step_in_task, success)`` per
    loop (:func:`legion.metrics.visit_curves` on the run's evaluations)."""
    return visit_curves(
        run.eval_steps,
        run.eval_step_in_task,
        run.eval_loops,
        run.eval_trained,
        run.eval_success[:, run.tasks.index(task)],
        task,
        run.loops,
    )


def fewshot_table(group: RunGroup) -> Table | None:
    """Few-shot improvement f of eq. (4) between the loops of a repeated stream, per task
    and averaged, in percent (Extended Data Table 2); ``None`` for a single loop."""
    first = group.first
    if first.loops < 2:
        return None
    pairs = [(a, b) for a in range(first.loops) for b in range(a + 1, first.loops)]
    tasks = [t for t in first.stream_tasks if t in first.tasks]
    values = np.full((len(group.runs), len(tasks), len(pairs)), np.nan)
    for s, run in enumerate(group.runs):
        for i, task in enumerate(tasks):
            found = loop_improvements(loop_curves(run, task), run.steps_per_task)
            for p, pair in enumerate(pairs):
                values[s, i, p] = found.get(pair, np.nan)
    per_task = _aggregate(100 * values)
    with np.errstate(invalid="ignore"):
        task_mean = np.nanmean(100 * values, axis=1) if tasks else np.full((1, len(pairs)), np.nan)
    average = _aggregate(task_mean)
    header = ["task"] + [f"loop {a + 1} → {b + 1} (%)" for a, b in pairs]
    rows = [
        [task] + [fmt_summary(per_task, (i, p)) for p in range(len(pairs))]
        for i, task in enumerate(tasks)
    ]
    rows.append(["Average"] + [fmt_summary(average, p) for p in range(len(pairs))])
    note = (
        "f = (∫ P_later dt − ∫ P_earlier dt) / (T · P_max), eq. (4), in percent: the area "
        "under the task's success curve during its visit in the later loop minus that in "
        "the earlier loop, over the task's budget T (trapezoidal, P_max = 1). NA where the "
        "two visits were not evaluated at the same steps."
    )
    if len(group.runs) > 1:
        note += " Mean ± sample standard deviation over seeds."
    return Table(
        title="Few-shot improvement (Extended Data Table 2)", header=header, rows=rows, note=note
    )
