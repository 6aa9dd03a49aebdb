"""Why old tasks are lost: the forgetting diagnostics and LEGION's probe, over seeds.

Every run of ``main`` and ``remedies`` records, at every task end and for every task seen so
far, the measurements of :mod:`legion.train.diagnostics` (``diagnostics.csv``: success, the
critic's implied return against the realised one, the action drift since the task's end, the
cosine between the current task's gradients and the old task's) and, for LEGION, the probe
(``probe.csv``: every task's success under every seen task's latent). The sweep gathers both
beside the summary (``TRIAL.diagnostics.csv``, ``TRIAL.probe.csv``); this module reads them
from the entries' extras and sets them side by side in time:

* :func:`with_age` — each row's **age**: how many task ends have passed since the measured
  task was last trained (0: the task just trained; 1: one task since; …). Forgetting, value
  error and drift are read against it, the way an old task is trained offline longer and
  longer.
* :func:`mechanism_table` / :func:`mechanism_figure` — by method and age, each quantity
  averaged within a seed, then its mean and 95 % bootstrap interval over seeds.
* :func:`probe_table` — by method, a seen task's success under its own latent against its
  mean success under the other seen tasks' latents (paired within each seed): a network that
  ignores z scores both the same.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from legion.metrics.aggregate import aggregate_seeds
from legion.metrics.statistics import paired_difference
from legion.report.tables import Table, fmt_ci, fmt_noise

if TYPE_CHECKING:
    from legion.reproduce.experiments import Entry

#: The diagnostics' quantities, as (column, heading).
QUANTITIES = (
    ("success", "success"),
    ("value_error", "value error"),
    ("relative_value_error", "value error / return at its end"),
    ("action_drift", "action drift"),
    ("cos_actor", "cos actor"),
    ("cos_critic", "cos critic"),
)


def with_age(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of one run's ``diagnostics.csv`` with ``age``: the task ends since the
    measured task's latest visit up to the row's (``visit`` numbers the task ends;
    ``trained_task`` is the task of that visit)."""
    trained = {int(r["visit"]): str(r["trained_task"]) for r in rows}
    # each task's realised return at the end of each of its visits: the scale of its return
    # where it was last trained (a forgotten task's own return is near 0)
    at_end = {
        (int(r["visit"]), str(r["task"])): r.get("realised_return")
        for r in rows
        if trained.get(int(r["visit"])) == str(r["task"])
    }
    out = []
    for r in rows:
        v, task = int(r["visit"]), str(r["task"])
        last = max((u for u, t in trained.items() if t == task and u <= v), default=None)
        if last is None:
            continue  # a task never trained yet is not "old"
        relative = _relative(r.get("value_error"), at_end.get((last, task)))
        out.append({**r, "age": v - last, "relative_value_error": relative})
    return out


def _relative(error: Any, scale: Any) -> float:
    """The value error as a share of the task's realised return at the end of its latest
    visit (returns differ between tasks)."""
    try:
        error, scale = float(error), abs(float(scale))
    except (TypeError, ValueError):
        return math.nan
    return error / scale if scale > 0 and math.isfinite(scale) else math.nan


def _finite(values: Iterable[Any]) -> list[float]:
    out = []
    for v in values:
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            out.append(f)
    return out


def aged(entries: Iterable[Entry]) -> dict[int, list[dict[str, Any]]]:
    """Each entry's diagnostics rows with their age (:func:`with_age`), by ``id(entry)``."""
    return {id(e): with_age(e.extras.get("diagnostics", [])) for e in entries}


def per_seed(
    entries: Sequence[Entry],
    age: int,
    column: str,
    rows: dict[int, list[dict[str, Any]]] | None = None,
) -> list[float]:
    """One value per seed: the mean of ``column`` over that run's rows of the given age
    (``rows``: :func:`aged` of the entries, computed once by the caller)."""
    rows = rows if rows is not None else aged(entries)
    out = []
    for e in entries:
        values = _finite(r.get(column) for r in rows[id(e)] if r["age"] == age)
        if values:
            out.append(float(np.mean(values)))
    return out


def ages(rows: dict[int, list[dict[str, Any]]]) -> list[int]:
    """The ages present in :func:`aged` rows."""
    return sorted({r["age"] for run in rows.values() for r in run})


def mechanism_table(groups: dict[str, list[Entry]]) -> Table | None:
    """By method and age: seeds, and each quantity's mean [95 % interval] over seeds."""
    rows = []
    for name, es in groups.items():
        by_entry = aged(es)
        for age in ages(by_entry):
            cells = []
            n = 0
            for column, _ in QUANTITIES:
                values = per_seed(es, age, column, by_entry)
                n = max(n, len(values))
                cells.append(fmt_ci(aggregate_seeds(values)) if values else "NA")
            rows.append([name, str(age), str(n), *cells])
    if not rows:
        return None
    note = (
        "Every seen task at every task end (diagnostics.csv, legion.train.diagnostics), by the "
        "task ends since the task was trained (age 0: the task just trained). Value error: "
        "the return the critic implies minus the realised discounted return from the same "
        "start states (> 0: overestimation), also as a share of the task's realised return "
        "at the end of its latest visit; action "
        "drift: mean absolute difference per action dimension to the task's own end; cos: "
        "the cosine between the current task's and the old task's gradients (actor, "
        "critics; < 0: interference). Mean within a seed, then mean and 95 % bootstrap "
        "interval over seeds."
    )
    header = ["method", "age", "seeds", *(h for _, h in QUANTITIES)]
    return Table("Why old tasks are lost: the diagnostics by age", header, rows, note)


def _probe_pairs(entry: Entry) -> tuple[float, float] | None:
    """One run's mean success of old tasks under their own latent and under the other seen
    tasks' latents (over every task end and every task with at least two latents)."""
    rows = entry.extras.get("probe", [])
    cells: dict[tuple[float, str], dict[str, float]] = {}
    for r in rows:
        cells.setdefault((float(r["step"]), str(r["eval_task"])), {})[str(r["latent_task"])] = (
            float(r["success"])
        )
    own, other = [], []
    for (_, task), by_latent in cells.items():
        if task in by_latent and len(by_latent) > 1:
            own.append(by_latent[task])
            other.append(np.mean([v for k, v in by_latent.items() if k != task]))
    if not own:
        return None
    return float(np.mean(own)), float(np.mean(other))


def probe_table(groups: dict[str, list[Entry]]) -> Table | None:
    """By method: success under the task's own latent, under the others', and the paired
    difference over seeds."""
    rows = []
    for name, es in groups.items():
        pairs = [p for e in es if (p := _probe_pairs(e)) is not None]
        if not pairs:
            continue
        own, other = [p[0] for p in pairs], [p[1] for p in pairs]
        d = paired_difference(own, other)
        rows.append(
            [
                name,
                str(len(pairs)),
                fmt_ci(aggregate_seeds(own)),
                fmt_ci(aggregate_seeds(other)),
                fmt_ci(d),
                fmt_noise(d, len(pairs)),
            ]
        )
    if not rows:
        return None
    note = (
        "LEGION's probe at every task end (probe.csv): each task's held-out success under its "
        "own latent and its mean success under every other seen task's latent, over all task "
        "ends, per seed; the difference is paired by seed. Near 0: the policy hardly uses z; "
        "inside the noise: 0 is in the interval; too few pairs: fewer than 3."
    )
    header = ["method", "seeds", "own latent", "other latents", "Δ own − other", "difference"]
    return Table("How much the policy uses z: the probe", header, rows, note)


def mechanism_figure(groups: dict[str, list[Entry]]) -> bytes | None:
    """Success, relative value error, action drift and the critics' gradient cosine against
    age, one line per method (mean over seeds with its 95 % interval as a band)."""
    from legion.report.plots import _colours, _figure, _png

    by_entry = aged(e for es in groups.values() for e in es)
    found = ages(by_entry)
    if not found:
        return None
    panels = [q for q in QUANTITIES if q[0] not in ("cos_actor", "value_error")]
    fig = _figure(10, 6.5)
    axes = fig.subplots(2, 2).ravel()
    colours = _colours(len(groups))
    for ax, (column, heading) in zip(axes, panels):
        for colour, (name, es) in zip(colours, groups.items()):
            xs, mean, low, high = [], [], [], []
            for age in found:
                values = per_seed(es, age, column, by_entry)
                if not values:
                    continue
                est = aggregate_seeds(values)
                xs.append(age)
                mean.append(float(est.mean))
                low.append(float(est.ci_low))
                high.append(float(est.ci_high))
            if xs:
                ax.plot(xs, mean, marker="o", color=colour, label=name)
                ax.fill_between(xs, low, high, color=colour, alpha=0.15, linewidth=0)
        ax.set_title(heading)
        ax.set_xlabel("task ends since the task was trained")
        ax.set_xticks(found)
        if column.startswith("cos") or column.endswith("value_error"):
            ax.axhline(0.0, color="grey", linewidth=0.8)
    axes[0].legend(fontsize=8)
    return _png(fig)
