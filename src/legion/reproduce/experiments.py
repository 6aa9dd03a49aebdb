"""The paper's experiments as recipes: a sweep per scale, and the tables built from its summaries.

Each :class:`Experiment` names what the paper reports, the sweep that measures it at two
scales (``cpu``: sized for a 2-core machine; ``paper``: the paper's budget, for a cluster or a
GPU) and how its tables are built from the gathered run summaries (pure functions of the
summaries: the same summaries give the same tables, byte for byte).

============  ==================================================================  ==========
name          what                                                                paper
============  ==================================================================  ==========
main          every lifelong method on the stream (Fig. 4a, Table 1)              0.84, F 0.00
orders        easy-to-hard, reverse and random orders, LEGION and fine-tuning     0.82 / 0.57 / 0.71
fewshot       five tasks x three loops; eq. (4) between exposures (Ext. Table 2)  11.96 %, 21.36 %
loop-twice    the stream twice; does the knowledge space reuse components (3f)    K unchanged
ablations     no knowledge space / language / generative modules, hard assignment  Suppl. 3.3-3.4
remedies      LEGION + cloning / heads / balanced replay, beside PackNet, memory  F 0.00
multitask     LEGION against MT-SAC, FiLM and CARE, all tasks at once             0.94
long-horizon  table- and coffee-scene streams, then their commands over orders    videos only
============  ==================================================================  ==========

The ``cpu`` scale runs on :data:`CPU_PRESET` over :data:`CPU_TASKS`; the verdict of a ``cpu``
measurement against the paper is "not comparable" (another stream and budget), and the tables
say so.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from legion.errors import LegionError, closest
from legion.metrics import share_while_trained
from legion.metrics.aggregate import aggregate_seeds
from legion.metrics.statistics import paired_difference
from legion.report.render import FigureItem
from legion.report.tables import MIN_PAIRS, Table, fmt_ci, fmt_noise
from legion.reproduce.mechanisms import mechanism_figure, mechanism_table, probe_table
from legion.sweep.spec import SweepSpec
from legion.train.config import CPU_STREAM, TABLE_STREAM

SCALES = ("cpu", "paper")
#: The preset and tasks of the ``cpu`` scale (the ``cpu`` preset's stream).
CPU_PRESET = "cpu"
CPU_TASKS = CPU_STREAM


@dataclass(frozen=True)
class Entry:
    """One finished trial: its grid settings (``key -> value`` text) and its run summary."""

    settings: dict[str, str]
    summary: dict[str, Any]
    extras: dict[str, Any] = field(default_factory=dict)
    """Measurements after training, by kind (``compose``: :mod:`legion.reproduce.commands`)."""
    path: str = ""
    """The summary file it was read from."""

    @property
    def seed(self) -> int:
        return int(self.settings.get("seed", self.summary["config"]["config"]["seed"]))

    @property
    def agent(self) -> str:
        return str(self.settings.get("agent", self.summary["config"]["config"]["agent"]))

    @property
    def final(self) -> float:
        """Final average success P(T) of the last loop (eq. (1))."""
        return float(self.summary["metrics"]["final_average_success"])

    def loop_metric(self, key: str, loop: int = -1) -> float:
        """A metric of one loop of the stream (NaN where the run has no such loop)."""
        loops = self.summary["metrics"].get("loops") or [{}]
        if not -len(loops) <= loop < len(loops):
            return math.nan
        value = loops[loop].get(key)
        return math.nan if value is None else float(value)


@dataclass(frozen=True)
class HeadlineRow:
    """One line of ``docs/results.md``'s opening table."""

    experiment: str
    quantity: str
    paper: str
    ours: str
    verdict: str

    def cells(self) -> list[str]:
        return [self.experiment, self.quantity, self.paper, self.ours, self.verdict]


HEADLINE_HEADER = ["experiment", "quantity", "paper", "ours (95 % CI)", "verdict"]


@dataclass(frozen=True)
class Borrow:
    """Cells of an experiment's grid that are trials of another experiment's sweep: the same
    training configuration on the same seeds (up to :data:`legion.train.config.OBSERVING`;
    tested for every cell at both scales), so they run once, in the lender's sweep, and both
    experiments' tables read them. The borrower's own sweep leaves them out."""

    experiment: str
    """The lender (an entry of :data:`EXPERIMENTS`)."""
    key: str
    """The lender's grid key whose values name the borrowed cells (e.g. ``agent``)."""
    cells: dict[str, dict[str, str]]
    """The lender's value of :attr:`key` -> the borrower's settings of the cell it stands for
    (the seed aside)."""
    replaces: tuple[tuple[str, str], ...]
    """The borrower's grid values (``variant`` names included) whose cells these are: its
    own sweep runs its grid without them."""

    def matching(self, only: dict[str, set[str]]) -> set[str]:
        """The lender's values whose cells ``only`` selects (a key a cell has no setting of
        does not restrict it)."""
        return {
            v
            for v, cell in self.cells.items()
            if all(cell[k] in vs for k, vs in only.items() if k in cell)
        }


@dataclass(frozen=True)
class Reference:
    """Trials of another experiment's sweep shown beside this one's as a reference, unchanged:
    another training than any cell of this grid (multi-task MT-SAC beside the lifelong
    methods), so nothing of it runs or is priced here and no cell is replaced; the tables
    read its gathered summaries where they exist."""

    experiment: str
    """The experiment whose gathered summaries are read (an entry of :data:`EXPERIMENTS`)."""
    key: str
    """Its grid key whose values name the trials (e.g. ``agent``)."""
    values: tuple[str, ...]
    """The values read; each entry keeps ``key``'s value as its own setting."""


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    paper: str
    """What the paper reports, with where."""
    grids: dict[str, dict[str, Any]]
    """Per scale: the sweep's ``preset``, ``grid``, ``overrides`` and ``variants``, and
    ``budget``: how the grid was fitted to the scale's compute budget, or why not (said in the
    report and the plan)."""
    tables: Callable[[list[Entry]], list[Table]]
    headline: Callable[[list[Entry], str], list[HeadlineRow]]
    reference: str | None = None
    """The method the report's paired comparisons are against."""
    notes: list[str] = field(default_factory=list)
    claim: str = ""
    """The paper's figure in a few words, for the overview of ``docs/results.md``."""
    after: str | None = None
    """A measurement of every finished trial after training (``compose``: the scene's
    long-horizon command, :mod:`legion.reproduce.commands`)."""
    borrows: tuple[Borrow, ...] = ()
    """Variants taken from another experiment's sweep instead of run again."""
    figures: Callable[[list[Entry]], list[FigureItem]] | None = None
    """Figures of the experiment's own, beside its tables."""
    references: tuple[Reference, ...] = ()
    """Another experiment's trials shown beside this one's (:class:`Reference`)."""

    def reads(self, other: str) -> bool:
        """Whether this experiment's tables read ``other``'s gathered summaries (as borrowed
        cells or as references), so that its report is rebuilt when those change."""
        return any(b.experiment == other for b in (*self.borrows, *self.references))

    def spec(self, scale: str) -> SweepSpec:
        """The sweep this experiment runs at ``scale``: its grid without the cells it
        borrows (:attr:`borrows`)."""
        return self.full_spec(scale, own=True)

    def full_spec(self, scale: str, own: bool = False) -> SweepSpec:
        """The experiment's whole grid at ``scale``, borrowed cells included (``own``: not)."""
        if scale not in self.grids:
            raise LegionError(f"{self.name} has no {scale!r} scale; scales: {sorted(self.grids)}")
        g = self.grids[scale]
        drop = self.replaced if own else set()

        def values(key: str, v: Any) -> Any:
            if isinstance(v, dict):
                return {n: x for n, x in v.items() if (key, str(n)) not in drop}
            return [x for x in v if (key, str(x)) not in drop]

        return SweepSpec(
            name=f"{self.name}-{scale}",
            preset=g["preset"],
            grid={k: values(k, v) for k, v in g["grid"].items()},
            overrides=list(g.get("overrides", [])),
            threads=1,
            variants={
                k: list(v) for k, v in g.get("variants", {}).items() if ("variant", k) not in drop
            },
        )

    def budget(self, scale: str) -> str | None:
        """How the grid at ``scale`` was fitted to its compute budget (or why it was not),
        where the recipe says."""
        return self.grids.get(scale, {}).get("budget")

    def seeds(self, scale: str) -> list[str]:
        """The seeds of the sweep at ``scale`` (as the grid's setting text)."""
        return [str(s) for s in self.grids[scale]["grid"].get("seed", [])]

    def borrowed(
        self, scale: str, only: dict[str, set[str]] | None = None
    ) -> list[tuple[Borrow, dict[str, set[str]]]]:
        """Each lender and the ``--only`` selection of its sweep that holds this experiment's
        borrowed cells at ``scale``, narrowed by this experiment's own ``only``."""
        only = only or {}
        out = []
        for b in self.borrows:
            values = b.matching({k: v for k, v in only.items() if k != "seed"})
            seeds = set(self.seeds(scale)) & only.get("seed", set(self.seeds(scale)))
            if values and seeds:
                out.append((b, {b.key: values, "seed": seeds}))
        return out

    @property
    def replaced(self) -> set[tuple[str, str]]:
        """The grid values (``key``, value) whose cells are borrowed (:attr:`Borrow.replaces`)."""
        return {kv for b in self.borrows for kv in b.replaces}

    def parts(
        self, scale: str, only: dict[str, set[str]] | None = None
    ) -> list[tuple[Experiment, dict[str, set[str]]]]:
        """The sweeps that hold this experiment's cells selected by ``only``: each lender's
        with its selection (:meth:`borrowed`), then its own (:meth:`own_only`), if any."""
        out = [(get_experiment(b.experiment), sel) for b, sel in self.borrowed(scale, only)]
        own = self.own_only(only or {})
        return out + ([(self, own)] if own is not None else [])

    def own_only(self, only: dict[str, set[str]]) -> dict[str, set[str]] | None:
        """``only`` for this experiment's own sweep: without the values only its borrowed
        cells have; None where ``only`` selects borrowed cells alone."""
        lent = self.replaced
        out = {}
        for key, values in only.items():
            kept = {v for v in values if (key, v) not in lent}
            if not kept:
                return None
            out[key] = kept
        return out


# ---------------------------------------------------------------------- shared pieces


def by(entries: list[Entry], key: Callable[[Entry], str]) -> dict[str, list[Entry]]:
    """Entries grouped by ``key`` (in order of first appearance), each group sorted by seed."""
    out: dict[str, list[Entry]] = defaultdict(list)
    for e in entries:
        out[key(e)].append(e)
    return {k: sorted(v, key=lambda e: e.seed) for k, v in out.items()}


def paired(a: list[Entry], b: list[Entry], value: Callable[[Entry], float]):
    """The paired difference a − b over the seeds both have (None without a shared seed)."""
    sa, sb = {e.seed: value(e) for e in a}, {e.seed: value(e) for e in b}
    seeds = sorted(set(sa) & set(sb))
    if not seeds:
        return None, seeds
    return paired_difference([sa[s] for s in seeds], [sb[s] for s in seeds]), seeds


def forgetting(e: Entry) -> float:
    """A run's average forgetting (eq. (2)) on the last loop of its stream."""
    return e.loop_metric("mean_forgetting")


def ours(estimate, seeds: int, digits: int = 2) -> str:
    """A headline's measurement: mean [95 % interval] and how many seeds are behind it."""
    return f"{fmt_ci(estimate, digits)}, {seeds} seed{'s' if seeds != 1 else ''}"


def verdict(paper_value: float, estimate, scale: str) -> str:
    """reproduced (the paper's value inside our interval) / not reproduced, at the paper's
    scale; at the CPU scale the measurement is of another stream and budget."""
    if scale != "paper":
        return f"not comparable ({CPU_PRESET} stream at the cpu scale)"
    point = estimate.mean if hasattr(estimate, "mean") else estimate.value  # a paired one
    if not math.isfinite(float(point)):
        return "not measured"
    inside = float(estimate.ci_low) <= paper_value <= float(estimate.ci_high)
    return "reproduced" if inside else "not reproduced"


def _method_table(title: str, groups: dict[str, list[Entry]], note: str) -> Table:
    rows = []
    for name, es in groups.items():
        rows.append(
            [
                name,
                str(len(es)),
                fmt_ci(aggregate_seeds([e.final for e in es])),
                fmt_ci(aggregate_seeds([forgetting(e) for e in es])),
                fmt_ci(aggregate_seeds([e.loop_metric("mean_forward_transfer") for e in es])),
            ]
        )
    header = ["method", "seeds", "P(T)", "forgetting", "forward transfer"]
    return Table(title, header, rows, note)


def against(
    groups: dict[str, list[Entry]], ref: str, value: Callable[[Entry], float]
) -> list[tuple[str, Any, list[int]]]:
    """Every group but ``ref`` paired with it: (name, the paired difference of ``value``, the
    shared seeds), for the groups that share a seed with it."""
    out = []
    for name, es in groups.items():
        if name != ref and ref in groups:
            d, seeds = paired(es, groups[ref], value)
            if d is not None:
                out.append((name, d, seeds))
    return out


def _paired_table(title: str, groups: dict[str, list[Entry]], ref: str) -> Table | None:
    if ref not in groups:
        return None
    rows = [
        [name, str(len(seeds)), fmt_ci(d), fmt_noise(d, len(seeds))]
        for name, d, seeds in against(groups, ref, lambda e: e.final)
    ]
    note = (
        f"Per-seed P(T) of each method minus {ref}'s on the same seeds, with a bootstrap over "
        "the pairs (legion.metrics.paired_difference); inside the noise: 0 is in the interval; "
        "too few pairs: fewer than 3."
    )
    return Table(title, ["method", "pairs", f"Δ P(T) vs {ref}", "difference"], rows, note)


def final_of(e: Entry, task: str) -> float:
    """A task's success at the end of the run (NaN where the run has no such task)."""
    return float(e.summary["metrics"]["final_success"].get(task, math.nan))


def task_cells(
    es: list[Entry], tasks: list[str], value: Callable[[Entry, str], float] = final_of
) -> list[str]:
    """Per task, ``value(entry, task)``'s mean [95 % interval] over the entries' seeds."""
    return [fmt_ci(aggregate_seeds([value(e, t) for e in es])) for t in tasks]


def own_end(e: Entry) -> dict[str, float]:
    """Each task's success at the end of its own training on the last loop (the success
    matrix's diagonal): how well a method learns a task, before anything can be forgotten."""
    loop = (e.summary["metrics"].get("loops") or [{}])[-1]
    tasks, success = loop.get("tasks") or [], loop.get("success") or []
    return {t: float(success[i][i]) for i, t in enumerate(tasks) if i < len(success)}


def own_share(e: Entry) -> dict[str, float]:
    """Each task's mean share of the sampled batches while it was the task being trained, on
    the last loop (:func:`legion.metrics.share_while_trained` over the run's data-ratio
    records, whose ``task_<id>`` columns are the stream's distinct tasks in the order they
    first come); empty for a run without them."""
    ratio = e.summary.get("data_ratio") or {}
    header, rows = list(ratio.get("header") or []), np.asarray(ratio.get("rows") or [], float)
    stream = e.summary.get("stream") or {}
    tasks, spt = list(stream.get("tasks") or []), stream.get("steps_per_task")
    distinct = list(dict.fromkeys(tasks))
    names = [f"task_{distinct.index(t)}" for t in tasks]
    if rows.ndim != 2 or rows.shape[0] == 0 or not spt or not set(names) <= set(header[2:]):
        return {}
    start = (int(stream.get("loops") or 1) - 1) * len(tasks) * int(spt)
    windows = [(start + i * spt, start + (i + 1) * spt) for i in range(len(tasks))]
    columns = [header.index(n) - 2 for n in names]
    shares = share_while_trained(rows[:, 0], rows[:, 2:], windows, columns)
    return {t: float(v) for t, v in zip(tasks, shares) if np.isfinite(v)}


#: What the default reference of :func:`_learning_tables` is.
FINETUNE_REF = (
    "finetune: the same SAC with no protection, so for the first task plain SAC from scratch"
)


def _learning_tables(
    groups: dict[str, list[Entry]],
    ref: str = "finetune",
    about: str = FINETUNE_REF,
    ref_of: Callable[[str], str] | None = None,
) -> list[Table]:
    """Each task at the end of its own training, by method, and paired against ``ref`` on the
    same seeds (``about`` says what the reference is: by default fine-tuning, the same SAC,
    each task started from the previous task's weights with no protection). With ``ref_of``
    each group is paired with the group ``ref_of(name)`` instead (``ref`` then only names it
    in the title)."""
    stream = [e for es in groups.values() for e in es if own_end(e)]
    if not stream:
        return []
    refs = [ref_of(n) for n in groups] if ref_of else [ref]
    first = next((e for r in refs for e in groups.get(r, []) if own_end(e)), stream[0])
    tasks = list(own_end(first))  # in the reference's order

    def mean(e: Entry) -> float:
        values = own_end(e)
        return float(np.mean([values[t] for t in tasks]))

    # the runs that have every task's diagonal (a multi-task run has none: left out)
    have = {name: [e for e in es if set(tasks) <= set(own_end(e))] for name, es in groups.items()}
    rows = [
        [name, str(len(es)), fmt_ci(aggregate_seeds([mean(e) for e in es]))]
        + task_cells(es, tasks, lambda e, t: own_end(e)[t])
        for name, es in have.items()
        if es
    ]
    note = (
        "Held-out success of each task at the end of its own training (the success matrix's "
        "diagonal): how well each method learns a task within its budget, before later "
        "tasks can take it away; mean over seeds, 95 % bootstrap interval. Runs trained on "
        "every task at once have no such diagonal and are left out."
    )
    out = [
        Table(
            "Learning each task: success at the end of its own training",
            ["method", "seeds", "mean", *tasks],
            rows,
            note,
        )
    ]
    paired_rows = []
    for r in dict.fromkeys(refs):
        if not have.get(r):
            continue
        mine = {n: es for n, es in have.items() if ref_of is None or ref_of(n) == r}
        for name, d, seeds in against(mine, r, mean):
            cells = [
                fmt_ci(paired(have[name], have[r], lambda e, t=t: own_end(e)[t])[0]) for t in tasks
            ]
            paired_rows.append([name, str(len(seeds)), fmt_ci(d), *cells, fmt_noise(d, len(seeds))])
    if paired_rows:
        whose = f"{ref}'s" if ref_of is None else "its reference's"
        note = (
            f"Each method's success at the end of each task's own training minus {whose} on "
            f"the same seeds ({about}), with a bootstrap over the pairs; < 0: the task is "
            "learned less well within its budget. The verdict is the mean's; too few pairs: "
            "fewer than 3."
        )
        header = ["method", "pairs", "Δ mean", *(f"Δ {t}" for t in tasks), "difference"]
        out.append(Table(f"Learning each task, paired against {ref}", header, paired_rows, note))
    return out + _share_tables(have, tasks)


def _share_tables(groups: dict[str, list[Entry]], tasks: list[str]) -> list[Table]:
    """The share of the batches each task had while it was trained, by method."""
    share = {id(e): own_share(e) for es in groups.values() for e in es}  # each run read once
    have = {n: [e for e in es if set(tasks) <= set(share[id(e)])] for n, es in groups.items()}

    def mean(e: Entry) -> float:
        return float(np.mean([share[id(e)][t] for t in tasks]))

    rows = [
        [name, str(len(es)), fmt_ci(aggregate_seeds([mean(e) for e in es]))]
        + task_cells(es, tasks, lambda e, t: share[id(e)][t])
        for name, es in have.items()
        if es
    ]
    if not rows:
        return []
    note = (
        "Each task's mean share of the sampled batches while it is the task being trained "
        "(the replay buffer's data-ratio records; legion.metrics.share_while_trained), "
        "beside how well it is learned (the tables above): 1 for a buffer emptied at every "
        "task; a uniform replay of every transition gives the k-th task of the stream "
        "about 1 - (k - 1) ln(k / (k - 1)) of the batches (0.31, 0.19, 0.14 for the second to the "
        "fourth), balanced replay 1 / k; the reservoir baselines sample like uniform replay "
        "but give no task more than half a batch. Mean over seeds, 95 % bootstrap interval."
    )
    header = ["method", "seeds", "mean", *tasks]
    return [Table("The task in training: its share of the batches", header, rows, note)]


# ---------------------------------------------------------------------- main


#: The multi-task reference of the lifelong methods: trained on every task of the stream at
#: once, so what a lifelong method would like to reach (the ``multitask`` recipe's trials).
MT_REFERENCE = "mtsac"


def _main_tables(entries: list[Entry]) -> list[Table]:
    groups = by(entries, lambda e: e.agent)
    reference = (
        f" {MT_REFERENCE}: trained on all tasks at once (multitask's trials of the same seeds "
        "and layouts), its final average success in the P(T) column; no forgetting or "
        "transfer without a stream."
        if MT_REFERENCE in groups
        else ""
    )
    out = [
        _method_table(
            "Every method on the stream",
            groups,
            "Mean over seeds with a 95 % percentile-bootstrap interval; P(T) is the final "
            "average success (eq. (1)), forgetting and forward transfer eqs. (2)-(3)." + reference,
        )
    ]
    p = _paired_table("Paired against LEGION", groups, "legion")
    m = _paired_table(f"Paired against {MT_REFERENCE} (all tasks at once)", groups, MT_REFERENCE)
    out += [t for t in (p, m) if t is not None]
    return out + _learning_tables(groups) + _mechanism_tables(groups)


def _mechanism_tables(groups: dict[str, list[Entry]]) -> list[Table]:
    """The diagnostics by age and the probe, where the runs recorded them."""
    return [t for t in (mechanism_table(groups), probe_table(groups)) if t is not None]


def _mechanism_figures(key: Callable[[Entry], str]) -> Callable[[list[Entry]], list[FigureItem]]:
    def figures(entries: list[Entry]) -> list[FigureItem]:
        png = mechanism_figure(by(entries, key))
        if png is None:
            return []
        caption = (
            "Every seen task at every task end, by the task ends since it was trained: "
            "held-out success, the critic's value error as a share of the realised return, "
            "the action drift and the critics' gradient cosine with the current task; mean "
            "over seeds, 95 % bootstrap band."
        )
        return [FigureItem("mechanisms.png", "Why old tasks are lost", caption, png)]

    return figures


def _main_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    legion = [e for e in entries if e.agent == "legion"]
    if not legion:
        return []
    final = aggregate_seeds([e.final for e in legion])
    forget = aggregate_seeds([forgetting(e) for e in legion])
    n = len(legion)
    return [
        HeadlineRow("main", "LEGION P(T)", "0.84", ours(final, n), verdict(0.84, final, scale)),
        HeadlineRow(
            "main", "LEGION forgetting", "0.00", ours(forget, n), verdict(0.0, forget, scale)
        ),
    ]


# ---------------------------------------------------------------------- orders

ORDER_PAPER = {"easy-to-hard": 0.82, "reverse": 0.57, "random": 0.71}


def order_of(e: Entry, base: tuple[str, ...]) -> str:
    """easy-to-hard (the base order), reverse, or random (any other order)."""
    tasks = tuple(e.summary["stream"]["tasks"])
    name = e.summary["stream"].get("name")
    if name in ORDER_PAPER:
        return name
    if tasks == tuple(base):
        return "easy-to-hard"
    if tasks == tuple(base)[::-1]:
        return "reverse"
    return "random"


def _orders_groups(entries: list[Entry]) -> dict[str, list[Entry]]:
    """``method, order`` groups, methods in the main recipe's order and each method's orders
    in the paper's (easy-to-hard, reverse, random), whatever order the trials came in."""
    groups = by(entries, lambda e: f"{e.agent}, {order_of(e, CPU_TASKS)}")

    def rank(name: str) -> tuple[int, str, int]:
        agent, order = name.split(", ")
        known = LIFELONG.index(agent) if agent in LIFELONG else len(LIFELONG)
        return (known, agent, list(ORDER_PAPER).index(order))

    return {name: groups[name] for name in sorted(groups, key=rank)}


def _orders_tables(entries: list[Entry]) -> list[Table]:
    groups = _orders_groups(entries)
    rows = []
    for name, es in groups.items():
        agent, order = name.split(", ")
        rows.append(
            [
                name,
                str(len(es)),
                fmt_ci(aggregate_seeds([e.final for e in es])),
                fmt_ci(aggregate_seeds([forgetting(e) for e in es])),
                fmt_ci(aggregate_seeds([e.loop_metric("mean_forward_transfer") for e in es])),
                f"{ORDER_PAPER[order]:.2f}" if agent == "legion" else "-",
            ]
        )
    note = (
        "Mean over seeds with a 95 % percentile-bootstrap interval; P(T) is the final average "
        "success (eq. (1)), forgetting and forward transfer eqs. (2)-(3). The paper column is "
        "LEGION's final average success in the authors' own curves (their repository's "
        "lifelong data), on their ten tasks."
    )
    header = ["method, order", "seeds", "P(T)", "forgetting", "forward transfer", "paper"]
    tables = [Table("Final average success by order", header, rows, note)]
    first = next((es[0] for name, es in groups.items() if name.endswith("easy-to-hard")), None)
    tasks = list((first or entries[0]).summary["stream"]["tasks"]) if entries else []
    per_task = [[name, str(len(es)), *task_cells(es, tasks)] for name, es in groups.items()]
    tables.append(
        Table(
            "Each task's success at the end of the stream, by order",
            ["method, order", "seeds", *tasks],
            per_task,
            "Held-out success of each task after the whole stream; 95 % bootstrap interval "
            "over seeds.",
        )
    )
    rows = []
    for name, es in groups.items():
        agent, order = name.split(", ")
        base = groups.get(easy_to_hard(name))
        if order == "easy-to-hard" or base is None:
            continue
        d, seeds = paired(es, base, lambda e: e.final)
        if d is None:
            continue
        f, _ = paired(
            [e for e in es if math.isfinite(forgetting(e))],
            [e for e in base if math.isfinite(forgetting(e))],
            forgetting,
        )
        paper = ORDER_PAPER[order] - ORDER_PAPER["easy-to-hard"]
        rows.append(
            [
                name,
                str(len(seeds)),
                fmt_ci(d),
                "NA" if f is None else fmt_ci(f),
                f"{paper:+.2f}" if agent == "legion" else "-",
                fmt_noise(d, len(seeds)),
            ]
        )
    effect = _order_effect_rows(groups)
    rows += effect
    if rows:
        note = (
            "Each method's per-seed P(T) and forgetting in each order minus its own in the "
            "easy-to-hard order on the same seeds (the same evaluation layouts), with a "
            "bootstrap over the pairs (legion.metrics.paired_difference); inside the noise: 0 "
            "is in the interval; too few pairs: fewer than 3. Paper: the same difference in the "
            "authors' LEGION curves."
        )
        if effect:
            note += (
                " legion − finetune: LEGION's change with the order minus fine-tuning's on the "
                "same seeds, what the order does to LEGION beyond what it does to the SAC both "
                "share."
            )
        header = ["method, order", "pairs", "Δ P(T)", "Δ forgetting", "paper Δ P(T)", "difference"]
        tables.append(Table("Each order against easy-to-hard, paired", header, rows, note))
    about = (
        "the same method in the easy-to-hard order, where each task comes at another place "
        "in the stream; in easy-to-hard reach comes first, in reverse last"
    )
    return tables + _learning_tables(groups, "easy-to-hard", about, ref_of=easy_to_hard)


def _order_effect_rows(groups: dict[str, list[Entry]]) -> list[list[str]]:
    """Per order, (LEGION's order − its easy-to-hard) − (fine-tuning's order − its
    easy-to-hard) on the seeds all four groups share: a difference in differences."""
    rows = []
    for order in ORDER_PAPER:
        names = [f"{a}, {o}" for a in ("legion", "finetune") for o in (order, "easy-to-hard")]
        if order == "easy-to-hard" or not all(n in groups for n in names):
            continue
        value = [{e.seed: e.final for e in groups[n]} for n in names]
        seeds = sorted(set.intersection(*(set(v) for v in value)))
        if not seeds:
            continue
        lo, le, fo, fe = ([v[s] for s in seeds] for v in value)
        d = paired_difference(np.subtract(lo, le), np.subtract(fo, fe))
        rows.append(
            [f"legion − finetune, {order}", str(len(seeds)), fmt_ci(d), "-", "-"]
            + [fmt_noise(d, len(seeds))]
        )
    return rows


def easy_to_hard(name: str) -> str:
    """The group a group of the orders tables is paired with: the same method's easy-to-hard
    order (``legion, reverse`` → ``legion, easy-to-hard``)."""
    return f"{name.split(', ')[0]}, easy-to-hard"


def _orders_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    out = []
    for name, es in _orders_groups(entries).items():
        agent, order = name.split(", ")
        if agent != "legion":
            continue
        est = aggregate_seeds([e.final for e in es])
        paper = ORDER_PAPER[order]
        out.append(
            HeadlineRow(
                "orders",
                f"LEGION P(T), {order}",
                f"{paper:.2f}",
                ours(est, len(es)),
                verdict(paper, est, scale),
            )
        )
    groups = _orders_groups(entries)
    base = groups.get("legion, easy-to-hard")
    for order in ("reverse", "random"):
        es = groups.get(f"legion, {order}")
        if base is None or es is None:
            continue
        d, seeds = paired(es, base, lambda e: e.final)
        if d is None:
            continue
        paper = ORDER_PAPER[order] - ORDER_PAPER["easy-to-hard"]
        out.append(
            HeadlineRow(
                "orders",
                f"LEGION P(T), {order} − easy-to-hard (paired)",
                f"{paper:+.2f}",
                ours(d, len(seeds)),
                verdict(paper, d, scale),
            )
        )
    return out


# ---------------------------------------------------------------------- fewshot

FEWSHOT_PAPER = {"1->2": 11.96, "1->3": 21.36}


def improvement(e: Entry, pair: str) -> float:
    """Mean over tasks of eq. (4)'s improvement (%) between two exposures of one run."""
    table = e.summary["metrics"].get("fewshot_improvement", {})
    values = [v[pair] for v in table.values() if v.get(pair) is not None]
    return float(np.mean(values)) * 100.0 if values else math.nan


def _fewshot_pairs(entries: list[Entry]) -> list[str]:
    pairs: dict[str, None] = {}
    for e in entries:
        for v in e.summary["metrics"].get("fewshot_improvement", {}).values():
            pairs.update(dict.fromkeys(v))
    return sorted(pairs)


def _fewshot_tables(entries: list[Entry]) -> list[Table]:
    pairs = _fewshot_pairs(entries)
    rows = []
    for name, es in by(entries, lambda e: e.agent).items():
        rows.append(
            [name, str(len(es))]
            + [fmt_ci(aggregate_seeds([improvement(e, p) for e in es]), 1) for p in pairs]
        )
    note = (
        "Eq. (4)'s improvement (%) between exposures of each task, averaged over the tasks of a "
        "run; mean over seeds with a 95 % bootstrap interval. Paper (LEGION): 11.96 % from the "
        "first to the second loop, 21.36 % from the first to the third."
    )
    tables = [
        Table("Few-shot improvement between exposures", ["method", "seeds", *pairs], rows, note)
    ]
    groups = by(entries, lambda e: e.agent)
    tasks: dict[str, None] = {}
    for e in entries:
        tasks.update(dict.fromkeys(e.summary["metrics"].get("fewshot_improvement", {})))
    if tasks:
        header = ["task", *(f"{name} {p}" for name in groups for p in pairs)]
        per_task = [
            [task]
            + [
                fmt_ci(aggregate_seeds([task_improvement(e, task, p) for e in es]), 1)
                for es in groups.values()
                for p in pairs
            ]
            for task in tasks
        ]
        note = (
            "Extended Data Table 2's layout: eq. (4)'s improvement (%) of each task between its "
            "exposures; mean over seeds with a 95 % bootstrap interval. Paper (LEGION, its own "
            "five tasks, first to second loop): reach 19.63, push 6.66, faucet-open 16.77, "
            "button-press 9.94, window-close 6.78."
        )
        tables.append(Table("Few-shot improvement per task", header, per_task, note))
    if "legion" in groups:
        paired_rows = []
        for name, es in groups.items():
            if name == "legion":
                continue
            for p in pairs:

                def has(runs: list[Entry], p: str = p) -> list[Entry]:
                    return [e for e in runs if math.isfinite(improvement(e, p))]

                d, seeds = paired(has(groups["legion"]), has(es), lambda e, p=p: improvement(e, p))
                if d is None:
                    continue
                paired_rows.append(
                    [name, p, str(len(seeds)), fmt_ci(d, 1), fmt_noise(d, len(seeds))]
                )
        if paired_rows:
            note = (
                "LEGION's per-seed improvement (%, the mean over tasks) minus the method's on "
                "the same seeds, with a bootstrap over the pairs "
                "(legion.metrics.paired_difference); inside the noise: 0 is in the interval; "
                "too few pairs: fewer than 3."
            )
            header = ["method", "exposures", "pairs", "Δ improvement, LEGION − it", "difference"]
            tables.append(
                Table("LEGION against the other methods, paired", header, paired_rows, note)
            )
    return tables


def task_improvement(e: Entry, task: str, pair: str) -> float:
    """Eq. (4)'s improvement (%) of one task between two exposures (NaN where not measured)."""
    value = e.summary["metrics"].get("fewshot_improvement", {}).get(task, {}).get(pair)
    return math.nan if value is None else float(value) * 100.0


def _fewshot_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    legion = [e for e in entries if e.agent == "legion"]
    out = []
    for pair, paper in FEWSHOT_PAPER.items():
        if not legion or pair not in _fewshot_pairs(legion):
            continue
        est = aggregate_seeds([improvement(e, pair) for e in legion])
        out.append(
            HeadlineRow(
                "fewshot",
                f"LEGION improvement {pair} (%)",
                f"{paper:.2f}",
                ours(est, int(est.n_seeds), 1),
                verdict(paper, est, scale),
            )
        )
    return out


# ---------------------------------------------------------------------- loop-twice


def continuity(e: Entry) -> float:
    """Mean over tasks of (success when the task's second visit begins) − (success at the
    end of its first visit): 0 when the second loop starts where the first ended."""
    evals = e.summary["evals"]
    ends = [r for r in evals if r["end_of_task"]]
    gaps = []
    for task in e.summary["tasks"]:
        first = [r for r in ends if r["loop"] == 0 and r["trained_task"] == task]
        visits = [i for i, r in enumerate(ends) if r["loop"] == 1 and r["trained_task"] == task]
        if not first or not visits:
            continue
        i = visits[0]
        before = ends[i - 1]["success"][task] if i > 0 else math.nan
        gaps.append(before - first[0]["success"][task])
    return float(np.mean(gaps)) if gaps else math.nan


def loop_knowledge(e: Entry) -> list[dict[str, Any]]:
    """The knowledge space at the end of each loop (the run's ``knowledge/loops.json``,
    gathered as ``TRIAL.knowledge.json``): ``n_components`` and ``task_components``."""
    return list((e.extras.get("knowledge") or {}).get("loops", []))


def components_added(e: Entry) -> float:
    """Components at the end of the second loop minus those at the end of the first (0: the
    second loop added none; Fig. 3f)."""
    loops = loop_knowledge(e)
    if len(loops) < 2:
        return math.nan
    return float(loops[1]["n_components"] - loops[0]["n_components"])


def components_reused(e: Entry) -> float:
    """The share of tasks whose latents are in the same component at the end of both loops."""
    loops = loop_knowledge(e)
    if len(loops) < 2:
        return math.nan
    first, second = loops[0]["task_components"], loops[1]["task_components"]
    tasks = [t for t in first if t in second]
    if not tasks:
        return math.nan
    return float(np.mean([first[t] == second[t] for t in tasks]))


def _loop_tables(entries: list[Entry]) -> list[Table]:
    rows = []
    for name, es in by(entries, lambda e: e.agent).items():
        rows.append(
            [
                name,
                str(len(es)),
                fmt_ci(aggregate_seeds([e.loop_metric("final_average_success", 0) for e in es])),
                fmt_ci(aggregate_seeds([e.loop_metric("final_average_success", 1) for e in es])),
                fmt_ci(aggregate_seeds([continuity(e) for e in es])),
            ]
        )
    note = (
        "P(T) at the end of each loop, and the mean change of each task's success between the "
        "end of its first visit and the start of its second (0: the second loop starts where "
        "the first ended)."
    )
    header = ["method", "seeds", "P(T) loop 1", "P(T) loop 2", "start of loop 2 − end of loop 1"]
    out = [Table("The stream twice", header, rows, note)]
    knowledge = []
    for e in sorted(entries, key=lambda e: (e.agent, e.seed)):
        loops = loop_knowledge(e)
        if len(loops) < 2:
            continue
        tasks = list(loops[0]["task_components"])
        knowledge.append(
            [
                e.agent,
                str(e.seed),
                str(loops[0]["n_components"]),
                str(loops[1]["n_components"]),
                *[
                    f"{loops[0]['task_components'][t]} → {loops[1]['task_components'].get(t, '-')}"
                    for t in tasks
                ],
                f"{components_reused(e):.2f}",
            ]
        )
    if knowledge:
        out.append(
            Table(
                "The knowledge space on each loop (Fig. 3f)",
                ["method", "seed", "K loop 1", "K loop 2", *tasks, "tasks in their component"],
                knowledge,
                "Components at the end of each loop, and for each task the component its "
                "latents fall in at the end of loop 1 → loop 2 (the run's knowledge/loops.json; "
                "component ids are the knowledge space's own). The paper: every task keeps its "
                "component and no component is added.",
            )
        )
    return out


def _loop_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    legion = [e for e in entries if e.agent == "legion"]
    if not legion:
        return []
    est = aggregate_seeds([continuity(e) for e in legion])
    rows = [
        HeadlineRow(
            "loop-twice",
            "LEGION success kept into loop 2 (Δ)",
            "≈ 0 (Fig. 3f)",
            ours(est, int(est.n_seeds)),
            verdict(0.0, est, scale),
        )
    ]
    known = [e for e in legion if len(loop_knowledge(e)) >= 2]
    for quantity, paper, value, measure in (
        ("LEGION tasks in their loop-1 component", "1.00 (Fig. 3f)", 1.0, components_reused),
        ("LEGION components added by loop 2", "0 (Fig. 3f)", 0.0, components_added),
    ):
        if known:
            est = aggregate_seeds([measure(e) for e in known])
            judged = verdict(value, est, scale)
            rows.append(HeadlineRow("loop-twice", quantity, paper, ours(est, len(known)), judged))
    return rows


# ---------------------------------------------------------------------- ablations

#: The ablations, each LEGION with one part off, beside the full method ("full": ``main``'s
#: LEGION on the same seeds, :class:`Borrow`).
ABLATIONS = {
    "full": [],
    "no-knowledge-space": ["legion.knowledge_space=false"],
    "no-language": ["legion.language=false"],
    "no-generative-modules": ["legion.language_decoder=false", "legion.dynamics_decoder=false"],
    "hard-assignment": ["legion.assignment=hard"],
}


def variant_of(e: Entry) -> str:
    """The trial's variant (its sweep's ``variants`` axis: :data:`ABLATIONS`, :data:`REMEDIES`)."""
    return e.settings.get("variant", "full")


def method_of(e: Entry) -> str:
    """The trial's variant where its sweep has a ``variants`` axis, else its agent."""
    return e.settings.get("variant") or e.agent


def _ablation_tables(entries: list[Entry]) -> list[Table]:
    groups = by(entries, variant_of)
    out = [
        _method_table(
            "LEGION and its ablations", groups, "Mean over seeds, 95 % bootstrap interval."
        )
    ]
    p = _paired_table("Each ablation paired against the full method", groups, "full")
    return out + ([p] if p else [])


def _ablation_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    groups = by(entries, variant_of)
    out = []
    for name, es in groups.items():
        if name == "full" or "full" not in groups:
            continue
        d, seeds = paired(es, groups["full"], lambda e: e.final)
        if d is None:
            continue
        out.append(
            HeadlineRow(
                "ablations",
                f"Δ P(T), {name} − full",
                "< 0 (Suppl. 3.3-3.4)",
                fmt_ci(d),
                fmt_noise(d, len(seeds))
                if fmt_noise(d, len(seeds)) != "outside"
                else ("lower" if d.value < 0 else "higher"),
            )
        )
    return out


# ---------------------------------------------------------------------- remedies

#: LEGION's remedies for forgetting, each on top of the paper's method, beside the paper's
#: LEGION and the baselines it must beat (:data:`REMEDY_REFERENCES`: ``main``'s runs of the
#: same seeds, :class:`Borrow`); every run measures its diagnostics.
REMEDIES = {
    "legion": ["agent=legion"],
    "legion+clone": ["agent=legion", "legion.clone_weight=1.0"],
    "legion+clone-task": ["agent=legion", "legion.clone_weight=1.0", "legion.clone_index=task"],
    "legion+clone+critic": [
        "agent=legion",
        "legion.clone_weight=1.0",
        "legion.clone_critic_weight=1.0",
    ],
    "legion+heads": ["agent=legion", "legion.heads=8"],
    "legion+balanced": ["agent=legion", "replay.policy=balanced"],
    "packnet": ["agent=packnet"],
    "perfect-memory": ["agent=perfect-memory"],
    "finetune": ["agent=finetune"],
}
REMEDY_REFERENCES = ("legion", "packnet", "perfect-memory", "finetune")


#: The remedies' goal: LEGION's best variant over this many seeds reaches a P(T) of at least
#: GOAL_FINAL and forgets at most GOAL_FORGETTING, above PackNet and perfect memory paired
#: (the interval excluding 0), while fine-tuning forgets at least GOAL_FINETUNE_FORGETTING.
GOAL_SEEDS, GOAL_FINAL, GOAL_FORGETTING, GOAL_FINETUNE_FORGETTING = 5, 0.8, 0.05, 0.5


def best_variant(groups: dict[str, list[Entry]]) -> str | None:
    """The LEGION variant (the paper's included) with the highest mean P(T) over the seeds
    that every variant of at least :data:`MIN_PAIRS` seeds has (every variant where none
    has that many): the variants are compared on the same seeds, and one screened on a seed
    or two does not displace the others by the luck of that seed. The recipe runs every
    variant on seeds 0-2 (compared there), then the best on 3-4."""
    legion = [k for k in groups if k.startswith("legion")]
    if not legion:
        return None
    eligible = [k for k in legion if len(groups[k]) >= MIN_PAIRS] or legion
    shared = set.intersection(*({e.seed for e in groups[k]} for k in eligible))

    def score(k: str) -> float:
        values = [e.final for e in groups[k] if not shared or e.seed in shared]
        return float(np.mean(values))

    return max(eligible, key=score)


def seed_list(seeds: list[int]) -> str:
    """``0-4`` for a run of consecutive seeds, else ``0, 2, 3``."""
    if seeds and seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"seeds {seeds[0]}-{seeds[-1]}"
    return "seed" + ("s " if len(seeds) != 1 else " ") + ", ".join(map(str, seeds))


def compared_on(groups: dict[str, list[Entry]]) -> list[int]:
    """The seeds :func:`best_variant` compares the variants on."""
    legion = [k for k in groups if k.startswith("legion")]
    eligible = [k for k in legion if len(groups[k]) >= MIN_PAIRS] or legion
    return sorted(set.intersection(*({e.seed for e in groups[k]} for k in eligible)))


def _remedy_goal_table(groups: dict[str, list[Entry]]) -> Table | None:
    """Each criterion of the goal, its target, what the runs measured, and whether it is met
    (a mean against its threshold; a paired difference by its whole interval)."""
    best = best_variant(groups)
    if best is None:
        return None
    es = groups[best]
    rows = []

    def threshold(name: str, target: str, est, n: int, ok: bool, gap: float) -> None:
        met = "met" if ok else f"not met (by {abs(gap):.2f})"
        rows.append([name, target, ours(est, n), met])

    final, forget = (
        aggregate_seeds([e.final for e in es]),
        aggregate_seeds([forgetting(e) for e in es]),
    )
    threshold(
        f"P(T) of {best}",
        f"≥ {GOAL_FINAL:.2f}",
        final,
        len(es),
        float(final.mean) >= GOAL_FINAL,
        GOAL_FINAL - float(final.mean),
    )
    threshold(
        f"forgetting of {best}",
        f"≤ {GOAL_FORGETTING:.2f}",
        forget,
        len(es),
        float(forget.mean) <= GOAL_FORGETTING,
        float(forget.mean) - GOAL_FORGETTING,
    )
    for ref in ("packnet", "perfect-memory"):
        if ref not in groups or ref == best:
            continue
        d, seeds = paired(es, groups[ref], lambda e: e.final)
        if d is None:
            continue
        above = float(d.ci_low) > 0.0
        met = "met" if above else "not met (0 is in the interval)"
        rows.append([f"{best} − {ref}, paired", "interval above 0", ours(d, len(seeds)), met])
    if "finetune" in groups:
        ft = groups["finetune"]
        f = aggregate_seeds([forgetting(e) for e in ft])
        threshold(
            "fine-tuning's forgetting",
            f"≥ {GOAL_FINETUNE_FORGETTING:.2f}",
            f,
            len(ft),
            float(f.mean) >= GOAL_FINETUNE_FORGETTING,
            GOAL_FINETUNE_FORGETTING - float(f.mean),
        )
    few = min([len(es), *(len(groups[r]) for r in REMEDY_REFERENCES if r in groups)])
    note = (
        f"The goal is judged on {GOAL_SEEDS} seeds; "
        + (
            f"these rows rest on as few as {few}, so they are provisional. "
            if few < GOAL_SEEDS
            else ""
        )
        + f"{best} is the LEGION variant with the highest mean P(T) on the seeds shared by "
        f"every variant of at least {MIN_PAIRS} seeds ({seed_list(compared_on(groups))}). "
        "Means over seeds with 95 % bootstrap intervals; a paired difference is over the "
        "seeds both methods have."
    )
    header = ["criterion", "target", "measured", "verdict"]
    return Table("The goal: LEGION's best variant", header, rows, note)


def remedy_switches(variant: str) -> set[str]:
    """The settings by which a LEGION variant of :data:`REMEDIES` differs from the paper's
    LEGION (its remedies)."""
    return set(REMEDIES[variant]) - set(REMEDIES["legion"])


def _remedy_ablation_table(groups: dict[str, list[Entry]]) -> Table | None:
    """The best variant against each variant that has a strict subset of its remedies (the
    paper's LEGION: all of them off), paired by seed: what each remedy contributes."""
    best = best_variant(groups)
    if best is None or best not in REMEDIES or not remedy_switches(best):
        return None
    on = remedy_switches(best)
    rows = []
    for name, es in groups.items():
        if name == best or name not in REMEDIES or not name.startswith("legion"):
            continue
        if not remedy_switches(name) < on:
            continue
        d, seeds = paired(groups[best], es, lambda e: e.final)
        if d is None:
            continue
        f, _ = paired(groups[best], es, forgetting)
        off = ", ".join(sorted(on - remedy_switches(name)))
        rows.append([off, name, str(len(seeds)), fmt_ci(d), fmt_ci(f), fmt_noise(d, len(seeds))])
    if not rows:
        return None
    note = (
        f"Each row switches off the named settings of {best} (its remedies), which leaves the "
        "variant named; Δ is the per-seed difference of the best variant minus that variant "
        "on the seeds both have, with a bootstrap over the pairs; inside the noise: 0 is in "
        "the interval; too few pairs: fewer than 3."
    )
    header = ["off", "leaves", "pairs", f"Δ P(T), {best} − it", "Δ forgetting", "difference"]
    return Table(f"The best variant ({best}) with its remedies off", header, rows, note)


def _remedy_tables(entries: list[Entry]) -> list[Table]:
    groups = by(entries, variant_of)
    note = (
        "Mean over seeds, 95 % bootstrap interval. Every run also wrote diagnostics.csv (value "
        "error, action drift, gradient cosines) and probe.csv at every task end."
    )
    out = [_method_table("LEGION's remedies and the baselines", groups, note)]
    goal = _remedy_goal_table(groups)
    p = _paired_table("Paired against the paper's LEGION", groups, "legion")
    ablation = _remedy_ablation_table(groups)
    out += [t for t in (goal, p, ablation) if t is not None]
    return out + _learning_tables(groups) + _mechanism_tables(groups)


def _remedy_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    groups = by(entries, variant_of)
    best = best_variant(groups)
    if best is None:
        return []
    es = groups[best]
    final, forget = (
        aggregate_seeds([e.final for e in es]),
        aggregate_seeds([forgetting(e) for e in es]),
    )
    return [
        HeadlineRow(
            "remedies",
            f"best variant ({best}) P(T)",
            "0.84",
            ours(final, len(es)),
            verdict(0.84, final, scale),
        ),
        HeadlineRow(
            "remedies",
            f"best variant ({best}) forgetting",
            "0.00",
            ours(forget, len(es)),
            verdict(0.0, forget, scale),
        ),
    ]


# ---------------------------------------------------------------------- multitask


def _multitask_tables(entries: list[Entry]) -> list[Table]:
    groups = by(entries, lambda e: e.agent)
    tasks = list(entries[0].summary["metrics"]["final_success"]) if entries else []
    rows = [
        [name, str(len(es)), fmt_ci(aggregate_seeds([e.final for e in es])), *task_cells(es, tasks)]
        for name, es in groups.items()
    ]
    note = (
        "Average success over the tasks at the end of training (paper, LEGION: 0.94) and each "
        "task's, on the held-out layouts; 95 % percentile-bootstrap intervals over seeds."
    )
    header = ["method", "seeds", "final success", *tasks]
    tables = [Table("All tasks at once", header, rows, note)]
    paired_ = _paired_table(f"Paired against {MT_REFERENCE}", groups, MT_REFERENCE)
    return tables + ([paired_] if paired_ and paired_.rows else [])


def _multitask_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    legion = [e for e in entries if e.agent == "legion"]
    if not legion:
        return []
    est = aggregate_seeds([e.final for e in legion])
    return [
        HeadlineRow(
            "multitask",
            "LEGION final success",
            "0.94",
            ours(est, len(legion)),
            verdict(0.94, est, scale),
        )
    ]


# ---------------------------------------------------------------------- long-horizon


def fresh_rate(steps: list[dict[str, Any]]) -> float:
    """Subtask success without the subtasks already done at their first step (a drawer that
    is still closed after a failed drawer-open counts neither way)."""
    runs = sum(s["runs"] - s["at_first_step"] for s in steps)
    hits = sum(s["successes"] - s["at_first_step"] for s in steps)
    return hits / runs if runs else math.nan


def own_steps(data: dict[str, Any]) -> list[dict[str, Any]]:
    """A command summary's plan steps that the agent did itself (not the scripted experts:
    ``experts_for``, the subtasks its stream did not train)."""
    experts = set(data.get("experts_for") or ())
    return [s for s in data["steps"] if s["id"] not in experts]


def own_rate(data: dict[str, Any]) -> float:
    """The agent's success over its own subtasks (all of them without ``experts_for``)."""
    if not data.get("experts_for"):
        return float(data["subtask_success"])
    steps = own_steps(data)
    runs = sum(s["runs"] for s in steps)
    return sum(s["successes"] for s in steps) / runs if runs else math.nan


def _commands(entries: list[Entry]) -> dict[str, list[Entry]]:
    measured = [e for e in entries if "compose" in e.extras]
    return by(measured, lambda e: e.extras["compose"]["command"])


def _long_horizon_tables(entries: list[Entry]) -> list[Table]:
    rows, per_step = [], []
    for command, es in _commands(entries).items():
        order = es[0].extras["compose"]["order"]
        for agent, group in by(es, method_of).items():
            data = [e.extras["compose"] for e in group]
            rows.append(
                [
                    command,
                    order,
                    agent,
                    str(len(group)),
                    fmt_ci(aggregate_seeds([d["command_success_rate"] for d in data])),
                    fmt_ci(aggregate_seeds([own_rate(d) for d in data])),
                    fmt_ci(aggregate_seeds([fresh_rate(own_steps(d)) for d in data])),
                ]
            )
        expert = es[0].extras["compose"].get("upper_bound")
        if expert:
            helped = {t for e in es for t in _experts_for(e)}
            theirs = {**expert, "experts_for": sorted(helped)}  # over the agents' subtasks
            rows.append(
                [
                    command,
                    order,
                    "scripted experts (upper bound)",
                    "-",
                    f"{expert['command_success_rate']:.2f}",
                    f"{own_rate(theirs):.2f}",
                    f"{fresh_rate(own_steps(theirs)):.2f}",
                ]
            )
        agents = by(es, method_of)
        for i, step in enumerate(es[0].extras["compose"]["steps"]):
            cells = [command, step["task"]]
            for group in agents.values():
                mine = [e for e in group if step["id"] not in _experts_for(e)]
                if not mine:
                    cells.append("expert")
                    continue
                rates = [fresh_rate([e.extras["compose"]["steps"][i]]) for e in mine]
                cells.append(fmt_ci(aggregate_seeds(rates)))
            cells.append(f"{fresh_rate([expert['steps'][i]]):.2f}" if expert else "NA")
            per_step.append(cells)
    if not rows:
        return []
    n = next(iter(_commands(entries).values()))[0].extras["compose"]["commands"]
    note = (
        f"Each trained agent runs its scene's command {n} times (repetition i: seed i, its "
        "layout and, in random order, its order); mean over training seeds of the per-agent "
        "rates, 95 % bootstrap interval. 'Not yet done' leaves out the subtasks whose success "
        "held at their first step, before the agent acted. The scripted experts ran the same "
        "seeds and orders once."
    )
    experts = sorted({t for es in _commands(entries).values() for e in es for t in _experts_for(e)})
    if experts:
        note += (
            f" In the agents' commands the scripted experts did {', '.join(experts)}, the "
            "subtasks their stream did not train: 'subtasks' and 'not yet done' are over the "
            "agents' own subtasks (the experts' row over the same ones), and the whole command "
            "needs those to succeed where the command puts them."
        )
    header = ["command", "order", "agent", "seeds", "whole command", "subtasks", "not yet done"]
    out = [Table("Long-horizon commands with the trained agents", header, rows, note)]
    agents = list(by([e for es in _commands(entries).values() for e in es], method_of))
    step_note = "Success per subtask, leaving out those already done at their first step."
    if experts:
        step_note += " expert: done by the scripted expert in that agent's commands."
    out.append(
        Table(
            "Per subtask",
            ["command", "subtask", *agents, "experts"],
            [c for c in per_step if len(c) == len(agents) + 3],
            step_note,
        )
    )
    return out


def _experts_for(e: Entry) -> list[str]:
    return list(e.extras["compose"].get("experts_for") or ())


def _long_horizon_headline(entries: list[Entry], scale: str) -> list[HeadlineRow]:
    rows = []
    for command, es in _commands(entries).items():
        for method, legion in by(es, method_of).items():
            if not method.startswith("legion"):
                continue
            est = aggregate_seeds([e.extras["compose"]["command_success_rate"] for e in legion])
            name = "LEGION" if method == "legion" else method
            experts = sorted({t for e in legion for t in _experts_for(e)})
            helped = f", the experts doing {len(experts)} untrained subtasks" if experts else ""
            rows.append(
                HeadlineRow(
                    "long-horizon",
                    f"{name} {command!r} ({legion[0].extras['compose']['order']} order{helped})",
                    "shown on a robot (videos); no rate",
                    ours(est, len(legion)),
                    "not comparable (the paper gives demonstrations, not a success rate)",
                )
            )
    return rows


# ---------------------------------------------------------------------- the registry

STREAM = ",".join(CPU_TASKS)
REVERSE = ",".join(CPU_TASKS[::-1])
#: fewshot's tasks at the cpu scale: the cpu stream's and handle-press, all learned to about
#: 0.8 within 50k steps by the CPU learner (docs/training.md's stream screen).
FEWSHOT_CPU = ",".join((*CPU_TASKS, "handle-press"))
RANDOM = ",".join((CPU_TASKS[1], CPU_TASKS[0], *CPU_TASKS[2:]))
CPU_COMMON = ["tensorboard=false"]
PAPER_COMMON = ["tensorboard=false"]
#: What every run of ``main`` and ``remedies`` measures besides training: the diagnostics of
#: forgetting (value error, action drift, gradient cosines) and LEGION's probe at every task
#: end. Both restore every random stream they draw from, so they leave training unchanged
#: (tests/test_diagnostics.py) and ``remedies`` can take its references from ``main``.
OBSERVE = ["diagnostics=true", "legion.probe_every_task=true"]
LIFELONG = ["finetune", "perfect-memory", "packnet", "ewc", "l2", "agem", "legion"]
#: The long-horizon recipe's methods: LEGION's best variant on the cpu stream (the remedies
#: recipe: behaviour cloning of earlier tasks, by knowledge component) and fine-tuning.
LONG_HORIZON_METHODS = {k: REMEDIES[k] for k in ("legion+clone", "finetune")}
#: The long-horizon recipe's streams: the subtasks of each scene's command.
SCENE_STREAMS = {
    "table": ",".join(TABLE_STREAM),
    "coffee": "coffee/coffee-push,coffee/coffee-button,coffee/coffee-pull",
}


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            "main",
            "Every lifelong method on the stream",
            "Table 1 (LEGION, easy-to-hard, 10 tasks x 1M steps, 5 seeds): final average "
            "success 0.84, forgetting 0.00, forward transfer 0.10; Fig. 4a for the baselines.",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"agent": LIFELONG, "seed": [0, 1, 2, 3, 4]},
                    "overrides": [f"stream={STREAM}", *OBSERVE, *CPU_COMMON],
                    "budget": "Not cut to 6 CPU-hours: a headline comparison takes five seeds "
                    "of each method. Run in parts (--only agent=... --only seed=...).",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"agent": LIFELONG, "seed": [0, 1, 2, 3, 4]},
                    "overrides": [*OBSERVE, *PAPER_COMMON],
                },
            },
            _main_tables,
            _main_headline,
            reference="legion",
            figures=_mechanism_figures(lambda e: e.agent),
            claim="P(T) 0.84, forgetting 0.00",
            references=(Reference("multitask", "agent", (MT_REFERENCE,)),),
        ),
        Experiment(
            "orders",
            "Task orders",
            "The authors' LEGION curves (their repository's lifelong data): final average "
            "success 0.82 easy-to-hard, 0.57 reverse, 0.71 random.",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"seed": [0, 1, 2]},
                    "variants": {
                        "legion": ["agent=legion", f"stream={STREAM}"],
                        "finetune": ["agent=finetune", f"stream={STREAM}"],
                        "legion-reverse": ["agent=legion", f"stream={REVERSE}"],
                        "legion-random": ["agent=legion", f"stream={RANDOM}"],
                        "finetune-reverse": ["agent=finetune", f"stream={REVERSE}"],
                        "finetune-random": ["agent=finetune", f"stream={RANDOM}"],
                    },
                    "overrides": CPU_COMMON,
                    "budget": "Not cut to 6 CPU-hours: both methods in all three orders on "
                    "three seeds is the least that tells an effect of the order on LEGION from "
                    "one on the SAC both share (fine-tuning learns every task from the "
                    "previous task's weights). The easy-to-hard trials are main's. Run in "
                    "parts (--only variant=...).",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"seed": [0, 1, 2]},
                    "variants": {
                        f"{agent}{suffix}": [f"agent={agent}", f"stream={order}"]
                        for agent in ("legion", "finetune")
                        for order, suffix in (
                            ("easy-to-hard", ""),
                            ("reverse", "-reverse"),
                            ("random", "-random"),
                        )
                    },
                    "overrides": PAPER_COMMON,
                },
            },
            _orders_tables,
            _orders_headline,
            claim="P(T) 0.82 / 0.57 / 0.71",
            borrows=(
                Borrow(
                    "main",
                    "agent",
                    {a: {"variant": a} for a in ("legion", "finetune")},
                    (("variant", "legion"), ("variant", "finetune")),
                ),
            ),
        ),
        Experiment(
            "fewshot",
            "Few-shot recall",
            "Extended Data Table 2: eq. (4)'s improvement averages 11.96 % from the first to "
            "the second loop and 21.36 % from the first to the third (five tasks x three loops, "
            "a buffer of the last three tasks).",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"agent": ["legion", "finetune", "perfect-memory"], "seed": [0, 1, 2]},
                    "overrides": [
                        f"stream={FEWSHOT_CPU}",
                        "loops=3",
                        "steps_per_task=10000",
                        "replay.policy=fifo",
                        "replay.capacity_tasks=3",
                        *CPU_COMMON,
                    ],
                    "budget": "Five tasks the CPU learner learns within 50k steps (the cpu "
                    "stream's four and handle-press; docs/training.md, 'The CPU stream') "
                    "instead of the paper's few-shot stream, whose push is not learned in "
                    "this budget; 10k steps a visit, so a task is only partly learned at its "
                    "first exposure.",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"agent": ["legion", "finetune", "perfect-memory"], "seed": [0, 1, 2]},
                    "overrides": [
                        "stream=few-shot",
                        "loops=3",
                        "replay.policy=fifo",
                        "replay.capacity_tasks=3",
                        *PAPER_COMMON,
                    ],
                },
            },
            _fewshot_tables,
            _fewshot_headline,
            claim="+11.96 % (1→2), +21.36 % (1→3)",
        ),
        Experiment(
            "loop-twice",
            "The stream twice",
            "Fig. 3f: on a second loop the knowledge space files each task's latents in the "
            "component of its first loop; no component is added.",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"agent": ["legion"], "seed": [0, 1, 2]},
                    "overrides": [f"stream={STREAM}", "loops=2", *CPU_COMMON],
                    "budget": "Cut to fit about 6 CPU-hours: LEGION only (the knowledge space's "
                    "reuse is what the paper shows), three seeds.",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"agent": ["legion", "finetune"], "seed": [0, 1, 2]},
                    "overrides": ["loops=2", *PAPER_COMMON],
                },
            },
            _loop_tables,
            _loop_headline,
            claim="components reused, K unchanged",
        ),
        Experiment(
            "ablations",
            "Ablations",
            "Supplementary 3.3-3.4: without the knowledge space, the language or the generative "
            "modules, and with hard assignment, lifelong learning is less stable (curves, no "
            "single number).",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"seed": [0, 1, 2]},
                    "variants": ABLATIONS,
                    "overrides": ["agent=legion", f"stream={STREAM}", *CPU_COMMON],
                    "budget": "Not cut to 6 CPU-hours: four ablations on three seeds, each "
                    "paired with main's full LEGION, is the least the comparison needs.",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"seed": [0, 1, 2]},
                    "variants": ABLATIONS,
                    "overrides": ["agent=legion", *PAPER_COMMON],
                },
            },
            _ablation_tables,
            _ablation_headline,
            reference="legion",
            claim="each ablation less stable (curves)",
            borrows=(
                Borrow("main", "agent", {"legion": {"variant": "full"}}, (("variant", "full"),)),
            ),
        ),
        Experiment(
            "remedies",
            "LEGION's remedies for forgetting",
            "Table 1: forgetting 0.00 for LEGION; the aim here is LEGION's best variant above "
            "PackNet and perfect memory in P(T), forgetting at most 0.05.",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"seed": [0, 1, 2, 3, 4]},
                    "variants": REMEDIES,
                    "overrides": [f"stream={STREAM}", *OBSERVE, *CPU_COMMON],
                    "budget": "Not cut to 6 CPU-hours: the goal is judged on five seeds. Run "
                    "in parts: each variant on seeds 0-2 first (--only seed=0,1,2), then the "
                    "best one and the references on seeds 3-4.",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"seed": [0, 1, 2, 3, 4]},
                    "variants": REMEDIES,
                    "overrides": [*OBSERVE, *PAPER_COMMON],
                },
            },
            _remedy_tables,
            _remedy_headline,
            reference="legion",
            figures=_mechanism_figures(variant_of),
            claim="forgetting 0.00",
            borrows=(
                Borrow(
                    "main",
                    "agent",
                    {a: {"variant": a} for a in REMEDY_REFERENCES},
                    tuple(("variant", a) for a in REMEDY_REFERENCES),
                ),
            ),
        ),
        Experiment(
            "multitask",
            "Multi-task",
            "Table 1's right column: LEGION trained on all ten tasks at once, final success "
            "0.94; MT-SAC, FiLM and CARE from the MTRL repository as baselines.",
            {
                "cpu": {
                    "preset": CPU_PRESET,
                    "grid": {"agent": ["legion", "mtsac", "film", "care"], "seed": [0, 1, 2, 3, 4]},
                    "overrides": ["mode=multitask", f"stream={STREAM}", *CPU_COMMON],
                    "budget": "Not cut to 6 CPU-hours: MT-SAC is the reference of every "
                    "lifelong method and takes five seeds. Run in parts: MT-SAC and LEGION "
                    "first (--only agent=mtsac,legion).",
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"agent": ["legion", "mtsac", "film", "care"], "seed": [0, 1, 2, 3, 4]},
                    "overrides": ["mode=multitask", *PAPER_COMMON],
                },
            },
            _multitask_tables,
            _multitask_headline,
            reference="legion",
            claim="LEGION 0.94",
        ),
        Experiment(
            "long-horizon",
            "Long-horizon commands",
            "Results, 'Long-horizon tasks': the deployed agent completes 'clean the table' "
            "(seven subtasks) in the given and in random orders, and 'make the coffee' in its "
            "strict order (Supplementary Videos 1-2, Section 3.2); demonstrations, no rate.",
            {
                "cpu": {
                    "preset": "table-stream",
                    "grid": {"stream": SCENE_STREAMS, "seed": [0, 1, 2]},
                    "variants": LONG_HORIZON_METHODS,
                    "overrides": [
                        "steps_per_task=15000",
                        "layout_mode=random",
                        "eval_protocol=heldout",
                        *CPU_COMMON,
                    ],
                },
                "paper": {
                    "preset": "paper",
                    "grid": {"stream": SCENE_STREAMS, "seed": [0, 1, 2, 3, 4]},
                    "variants": LONG_HORIZON_METHODS,
                    "overrides": PAPER_COMMON,
                },
            },
            _long_horizon_tables,
            _long_horizon_headline,
            notes=[
                "LEGION runs as its best variant on the cpu stream (legion+clone: the remedies "
                "recipe's behaviour cloning of earlier tasks, by knowledge component), beside "
                "fine-tuning.",
                "After training, every agent runs its scene's command ten times "
                "(legion.reproduce.commands: 'clean the table' in random orders, 'make the "
                "coffee' in its strict order, z recalled from the knowledge space).",
            ],
            after="compose",
            claim="demonstrated on a robot, no rate",
        ),
    )
}


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        hint = closest(name, EXPERIMENTS)
        raise LegionError(
            f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}"
            + (f" (closest: {', '.join(hint)})" if hint else "")
        )
    return EXPERIMENTS[name]
