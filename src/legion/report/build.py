"""Assembling the report of one or more runs: tables, figures and sections.

:func:`build_report` reads the runs, groups them (method, stream and setting; seeds
aggregated), and lays out for every group the success matrix, the curves, the data ratio
and, for runs with a knowledge record, the t-SNE snapshots and the component count; with
several groups, a comparison of the methods comes first.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from legion.errors import LegionError
from legion.report import knowledge as kn
from legion.report import plots
from legion.report.reference import published_curve
from legion.report.render import FigureItem, Report, Section, write_report
from legion.report.runs import RunGroup, RunRecord, group_runs, load_runs, mixing_warnings
from legion.report.tables import (
    comparison_table,
    fewshot_table,
    matrix_metrics,
    matrix_table,
    memorisation_table,
    paired_table,
    reference_group,
    window_matrix_metrics,
)

__all__ = ["ReportOptions", "build_report", "make_report"]


@dataclass(frozen=True)
class ReportOptions:
    """Choices of :func:`build_report`.

    Attributes:
        tsne_snapshots: how many "after task" snapshots of the knowledge space to project
            (spread over the stream, the last task always included); 0 leaves t-SNE out.
        published: overlay the authors' published curve on the average-success plots.
        progress: show a progress bar while t-SNE runs.
        title: the report's title (default: from the runs).
        reference: the method the paired comparisons are made against (default: LEGION's
            group, else the first).
        names: a name for the runs' groups, by each run's source (its summary's path as
            given): a group whose runs all have the same name is called so instead of its
            method and the config values in which it differs (e.g. a recipe's cell,
            ``legion+clone``).
    """

    tsne_snapshots: int = 5
    published: bool = True
    progress: bool = True
    title: str | None = None
    reference: str | None = None
    names: Mapping[str, str] = field(default_factory=dict)


def _run_line(run: RunRecord) -> str:
    stream = " → ".join(run.stream_tasks) + (f" × {run.loops} loops" if run.loops > 1 else "")
    p = run.protocol
    if p.get("protocol") == "heldout":
        where = f"{p.get('eval_layouts')} held-out layouts (eval_seed {p.get('eval_seed')})"
    else:
        where = f"{p.get('episodes_per_task')} episodes of the training layout(s)"
    z = f", z {p['z_mode']}" if p.get("z_mode") else ""
    prov = run.provenance or {}
    commit = f", commit {str(prov['commit'])[:10]}" if prov.get("commit") else ""
    dirty = " (uncommitted changes)" if prov.get("dirty") else ""
    cpus = sorted({str(s.get("cpu_model")) for s in prov.get("stretches", [])})
    where_run = f", on {'; '.join(cpus)}" if cpus else ""
    return (
        f"{run.source}: {run.agent}, seed {run.seed}, {stream}, {run.steps_per_task:,} steps per "
        f"task, {run.global_step:,} env steps, {run.train_seconds:.0f} s training; evaluated on "
        f"{where}{z}{commit}{dirty}{where_run}{_load_text(prov.get('stretches', []))}"
    )


def _load_text(stretches: Sequence[Mapping[str, Any]]) -> str:
    """How busy the machine was while the run trained: the mean and maximum of the load
    averages its stretches sampled (:func:`legion.train.provenance.sample_load`), beside the
    machine's CPU count; empty for runs recorded without them."""
    sampled = [s for s in stretches if s.get("load_samples")]
    if not sampled:
        return ""
    n = sum(int(s["load_samples"]) for s in sampled)
    mean = sum(float(s["load_mean"]) * int(s["load_samples"]) for s in sampled) / n
    peak = max(float(s["load_max"]) for s in sampled)
    cpus = sorted({str(s.get("cpus")) for s in sampled})
    return f", machine load {mean:.1f} (max {peak:.1f}) on {'/'.join(cpus)} CPUs"


def _figure(
    group_index: int, group: RunGroup, kind: str, title: str, caption: str, png: bytes
) -> FigureItem:
    return FigureItem(
        name=f"{group_index + 1:02d}-{group.slug}-{kind}.png", title=title, caption=caption, png=png
    )


def _knowledge_sections(index: int, group: RunGroup, options: ReportOptions) -> list[Section]:
    """t-SNE snapshots (first seed with a knowledge record) and component count (every seed
    with one)."""
    folders = [r for r in group.runs if r.knowledge_dir is not None]
    recorded = [r for r in folders if r.knowledge_dir and kn.has_refits(r.knowledge_dir)]
    if not recorded:
        if folders:
            why = (
                "No refit of the knowledge space: the runs ended before their first refit "
                "(`legion.first_fit_step`)."
            )
        elif group.agent == "legion":
            why = (
                "No knowledge record: these runs were given as summaries; the t-SNE "
                "snapshots and the component count need the run folders."
            )
        else:
            return []
        return [Section("Knowledge space", [why])]
    sections = []
    run = recorded[0]
    assert run.knowledge_dir is not None
    refits = kn.end_of_visit_refits(run.knowledge_dir)
    if options.tsne_snapshots > 0 and refits:
        chosen = kn.select_visits(len(refits), options.tsne_snapshots)
        snaps = [kn.load_snapshot(refits[v], run.stream_tasks) for v in chosen]
        groups: list[list[kn.Snapshot]] = [[s] for s in snaps]
        titles = [
            f"after task {s.visit + 1} ({s.trained_task}"
            + (f", loop {s.loop + 1}" if run.loops > 1 else "")
            + f"), step {s.step:,}"
            for s in snaps
        ]
        if run.loops > 1:
            ends: dict[int, dict] = {}
            for entry in refits:
                ends[int(entry["loop"])] = entry
            groups.append([kn.load_snapshot(ends[lp], run.stream_tasks) for lp in sorted(ends)])
            titles.append("after every loop (jointly embedded)")
        projections = kn.embed_snapshots(
            groups, progress=options.progress, desc=f"t-SNE {group.label}"
        )
        panels = list(zip(titles, groups, projections))
        png = plots.tsne_figure(
            panels, f"{group.label}, seed {run.seed}: t-SNE of the knowledge space"
        )
        caption = (
            "Latents recorded at the last refit of each selected task visit, projected to 2-D "
            "by t-SNE (each panel on its own). Colour: knowledge-space component (permanent "
            "id); opacity: order in time, by when the point's task was first trained (light: "
            "early tasks, dark: recent ones); marker: loop of the stream (circle: loop 1, "
            "cross: loop 2, …). The paper's Fig. 3."
        )
        sections.append(
            Section(
                "Knowledge space: t-SNE snapshots",
                figures=[
                    _figure(
                        index, group, "tsne", "t-SNE snapshots of the knowledge space", caption, png
                    )
                ],
            )
        )
    histories = [
        (r.seed, kn.component_history(r.knowledge_dir)) for r in recorded if r.knowledge_dir
    ]
    png = plots.component_count_figure(group, histories)
    caption = (
        "Number of components K of the knowledge space after every refit (knowledge/history.csv), "
        "one line per seed; shaded bands alternate task visits."
    )
    sections.append(
        Section(
            "Knowledge space: components over time",
            figures=[_figure(index, group, "components", "Components over time", caption, png)],
        )
    )
    return sections


def _group_section(index: int, group: RunGroup, options: ReportOptions) -> Section:
    run = group.first
    stream = " → ".join(run.stream_tasks) + (f" × {run.loops} loops" if run.loops > 1 else "")
    section = Section(
        group.label if group.differs else f"{group.label}: {run.config.get('stream', 'stream')}",
        [
            f"Method {group.agent}; stream {stream}; {run.steps_per_task:,} env steps per task; "
            f"seeds {', '.join(str(s) for s in group.seeds)}.",
        ],
    )
    if group.differs:
        section.paragraphs.append(
            "Setting: " + ", ".join(f"{k}={v}" for k, v in group.differs.items()) + "."
        )
    loops = max(len(r.matrices) for r in group.runs)
    matrices = Section("Success matrix (Table 1)")
    for loop in range(loops):
        matrices.tables.append(matrix_table(matrix_metrics(group, loop), loops=loops))
    windows = window_matrix_metrics(group)
    if windows is not None:
        matrices.tables.append(matrix_table(windows))
    section.children.append(matrices)
    improvement = fewshot_table(group)
    if improvement is not None:
        section.children.append(Section("Few-shot improvement", tables=[improvement]))
    seeds = len(group.runs)
    curves = plots.task_curves_figure(group)
    section.children.append(
        Section(
            "Success curves",
            figures=[
                _figure(
                    index,
                    group,
                    "curves",
                    "Success of every task over the stream",
                    "Success rate of each task at every evaluation over global env steps "
                    + ("(mean over seeds, band ± std); " if seeds > 1 else "; ")
                    + "the task's own training visits shaded orange, other visits in "
                    "alternating grey.",
                    curves,
                )
            ],
        )
    )
    published = published_curve() if options.published else None
    average = plots.average_success_figure(group, published)
    caption = (
        "Average success over the evaluated tasks, P(t) of eq. (1), against tasks trained "
        "(global step / Δ), "
        + ("every seed, the mean and a ± std band across seeds. " if seeds > 1 else "one seed. ")
    )
    if published is not None:
        caption += (
            "Grey: the authors' published LEGION curve (easy-to-hard stream, average over its "
            "ten tasks, mean ± std of 3 seeds, 1M steps per task) over the same number of "
            "tasks; it is a reference for the shape, not the same stream or budget unless the "
            "run is the paper preset."
        )
    section.children.append(
        Section(
            "Average success",
            figures=[_figure(index, group, "average", "Average success P(t)", caption, average)],
        )
    )
    ratio = plots.data_ratio_figure(group)
    section.children.append(
        Section(
            "Data ratio (Fig. 4b)",
            figures=[
                _figure(
                    index,
                    group,
                    "data-ratio",
                    "Data ratio in the training batches",
                    "Each task's share of the transitions in the sampled training batches, as "
                    "the replay buffer recorded it (data_ratio in the run), over global env steps.",
                    ratio,
                )
            ],
        )
    )
    section.children += _knowledge_sections(index, group, options)
    return section


def make_report(runs: Sequence[RunRecord], options: ReportOptions | None = None) -> Report:
    """The report of already loaded runs."""
    options = options or ReportOptions()
    if not runs:
        raise LegionError("no runs given")
    groups = group_runs(runs)
    for g in groups:
        names = {options.names.get(str(r.source)) for r in g.runs}
        if len(names) == 1 and None not in names:
            g.label = names.pop()
    sections: list[Section] = []
    if len(groups) > 1:
        sections.append(_comparison_section(groups, options))
    else:
        memo = memorisation_table(groups)
        if memo is not None:
            sections.append(Section("Training layout against held-out layouts", tables=[memo]))
    sections += [_group_section(i, g, options) for i, g in enumerate(groups)]
    sections.append(
        Section(
            "Runs",
            [
                f"{len(runs)} run(s) in {len(groups)} group(s); runs of one method and setting "
                "are seeds of one group."
            ],
            items=[_run_line(r) for r in runs],
        )
    )
    methods = ", ".join(dict.fromkeys(g.agent for g in groups))
    title = options.title or f"LEGION report: {methods}"
    seeds = sorted({len(g.runs) for g in groups})
    paragraphs = mixing_warnings(runs) + [
        f"{len(groups)} method(s), {'/'.join(str(n) for n in seeds)} seed(s) each; the list of "
        "run files is at the end (Runs)."
    ]
    return Report(title=title, paragraphs=paragraphs, sections=sections)


def _comparison_section(groups: list[RunGroup], options: ReportOptions) -> Section:
    """What a reader of a comparison came for: the table with intervals, the paired
    comparisons, every method's average success over the stream (Fig. 4a)."""
    tables = [comparison_table(groups)]
    paired = paired_table(groups, reference_group(groups, options.reference))
    if paired is not None:
        tables.append(paired)
    memo = memorisation_table(groups)
    if memo is not None:
        tables.append(memo)
    png = plots.methods_average_figure(groups)
    caption = (
        "Average success P(t) (eq. (1)) of every method over the stream: the mean over seeds "
        "and a 95 % percentile-bootstrap band over seeds (the paper's Fig. 4a)."
    )
    figure = FigureItem(
        name="00-methods-average.png",
        title="Average success of every method",
        caption=caption,
        png=png,
    )
    return Section("Methods compared", tables=tables, figures=[figure])


def build_report(
    paths: Sequence[str | Path], out: str | Path, options: ReportOptions | None = None
) -> dict[str, Path]:
    """Read the runs at ``paths`` (run folders or run summaries) and write the report into
    ``out``: ``report.html`` (self-contained), ``report.md`` and ``figures/``."""
    report = make_report(load_runs(paths), options)
    return write_report(report, Path(out))
