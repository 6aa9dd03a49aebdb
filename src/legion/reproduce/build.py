"""From a recipe's gathered summaries to its report, and its compute plan before it runs.

* :func:`build` — the experiment's tables and headline (``legion.reproduce.experiments``)
  on top of the ordinary ``legion report`` of the same summaries, written into
  ``docs/results/NAME/`` as ``report.html``, ``report.md``, ``figures/`` and
  ``headline.json``. Only the committed summaries are read, so it rebuilds without training.
* :func:`plan` — every trial's env steps and the CPU-hours they cost at the seconds per env
  step measured by committed summaries of the same method and network size (named in the
  plan), so that a recipe's cost is known, and cut, before it starts.
"""

from __future__ import annotations

import csv
import glob
import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from legion.atomic import atomic_write_json
from legion.errors import LegionError
from legion.report.tables import Table
from legion.reproduce.experiments import (
    HEADLINE_HEADER,
    Entry,
    Experiment,
    HeadlineRow,
)
from legion.sweep.spec import SweepSpec
from legion.train.recipes import override_text


def read_index(results: Path) -> list[tuple[dict[str, Any], Path]]:
    """The finished trials of a gathered sweep: (grid settings, summary file) from
    ``index.json``."""
    return [(settings, summary) for settings, summary, _ in _index_rows(results)]


def _index_rows(results: Path) -> list[tuple[dict[str, Any], Path, dict[str, Path]]]:
    """(grid settings, summary file, record files by kind) of every finished trial."""
    index_file = Path(results) / "index.json"
    if not index_file.is_file():
        raise LegionError(f"{results}: no index.json (gather a sweep into it first)")
    index = json.loads(index_file.read_text())
    return [
        (
            dict(t["settings"]),
            Path(results) / t["summary"],
            {k: Path(results) / v for k, v in (t.get("records") or {}).items()},
        )
        for t in index["trials"]
        if t.get("summary")
    ]


#: The measurements after training a recipe can make (:attr:`Experiment.after`).
AFTER_KINDS = ("compose",)


def read_records(path: Path) -> Any:
    """A gathered record: ``TRIAL.KIND.csv`` as rows (numbers as floats), ``TRIAL.KIND.json``
    as its data."""
    if path.suffix == ".json":
        return json.loads(path.read_text())
    with open(path, newline="") as fh:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _number(text: str) -> Any:
    try:
        return float(text)
    except ValueError:
        return text


def load_entries(results: Path) -> list[Entry]:
    """The finished trials of a gathered sweep with their run summaries, and as their extras
    what was measured after training (``TRIAL.KIND.json`` beside ``TRIAL.json``) and the
    run's records that the index names (``TRIAL.KIND.csv`` or ``.json``,
    :data:`legion.sweep.run.RECORDS`)."""
    entries = []
    for settings, f, records in _index_rows(results):
        extras: dict[str, Any] = {
            kind: json.loads(g.read_text())
            for kind in AFTER_KINDS
            if (g := f.parent / f"{f.stem}.{kind}.json").is_file()
        }
        for kind, g in records.items():
            extras[kind] = read_records(g)
        entries.append(Entry(settings, json.loads(f.read_text()), extras, str(f)))
    return entries


def lender_results(results: Path, lender: str, scale: str) -> Path:
    """Where a lender's gathered summaries are, beside the borrower's
    (``results/reproduce/NAME-SCALE``)."""
    return Path(results).parent / f"{lender}-{scale}"


def missing_lenders(experiment: Experiment, scale: str, results: Path) -> list[Path]:
    """The lenders' and references' results folders beside ``results`` that hold no gathered
    sweep yet."""
    names = [b.experiment for b, _ in experiment.borrowed(scale)]
    names += [r.experiment for r in experiment.references]
    return [
        folder
        for name in dict.fromkeys(names)
        if not ((folder := lender_results(results, name, scale)) / "index.json").is_file()
    ]


def _read_from(
    folder: Path, source: str, key: str, values: set[str], seeds: set[str], cells: dict
) -> list[Entry]:
    """Another experiment's gathered entries (in ``folder``, none if not gathered) whose
    ``key`` is one of ``values`` on ``seeds``, relabelled with ``cells[value]`` (the reader's
    settings of that trial) and where they come from."""
    if not (folder / "index.json").is_file():
        return []
    out = []
    for e in load_entries(folder):
        value, seed = e.settings.get(key), e.settings.get("seed")
        if value in values and seed in seeds:
            settings = {**cells[value], "seed": seed, "from": source}
            out.append(Entry(settings, e.summary, e.extras, e.path))
    return out


def collect(experiment: Experiment, scale: str, results: Path) -> list[Entry]:
    """The experiment's entries: first those it borrows (:class:`Borrow`) from the lenders'
    gathered summaries beside ``results``, relabelled as its cells, then its own (none where
    ``results`` holds no gathered sweep; an own entry of a cell now borrowed is left out),
    then its references (:class:`Reference`) on its seeds."""
    borrowed = []
    for b, only in experiment.borrowed(scale):
        folder = lender_results(results, b.experiment, scale)
        borrowed += _read_from(folder, b.experiment, b.key, only[b.key], only["seed"], b.cells)
    own = load_entries(results) if (Path(results) / "index.json").is_file() else []
    own = [e for e in own if not experiment.replaced & set(e.settings.items())]
    seeds = set(experiment.seeds(scale)) if scale in experiment.grids else set()
    references = []
    for r in experiment.references:
        folder = lender_results(results, r.experiment, scale)
        cells = {v: {r.key: v} for v in r.values}
        references += _read_from(folder, r.experiment, r.key, set(r.values), seeds, cells)
    return borrowed + own + references


def cell_name(entry: Entry, spec: SweepSpec | None = None) -> str:
    """The entry's cell of the experiment's grid, seed left out (``legion+clone``;
    ``legion/reverse`` where the grid has two keys); a named grid value by its name
    (``legion+clone/table``, not the scene's whole stream)."""
    names: dict[str, dict[str, str]] = {}
    if spec is not None:
        for key in spec.grid:
            named = [(n, override_text(v)) for n, v in spec.axis(key) if n is not None]
            names[key] = {text: n for n, text in named}
    return "/".join(
        names.get(k, {}).get(str(v), str(v))
        for k, v in entry.settings.items()
        if k not in ("seed", "from")
    )


def measure_after(experiment: Experiment, scale: str, root: Path, log=print) -> list[Path]:
    """The experiment's measurement after training (:attr:`Experiment.after`) of every
    finished trial of its sweep in ``root`` that has none yet, into ``root/results``."""
    if experiment.after is None:
        return []
    if experiment.after not in AFTER_KINDS:
        raise LegionError(f"{experiment.name}: unknown measurement {experiment.after!r}")
    from legion.reproduce.commands import measure_trials
    from legion.sweep.trials import finished

    trials = experiment.spec(scale).trials(Path(root))
    done = [(t.name, t.out) for t in trials if finished(t)]
    (root / "results").mkdir(parents=True, exist_ok=True)
    return measure_trials(done, root / "results", log)


def headline_table(rows: list[HeadlineRow]) -> Table:
    return Table(
        "Against the paper",
        HEADLINE_HEADER,
        [r.cells() for r in rows],
        "reproduced: the paper's value lies inside our 95 % interval (at the paper's scale); "
        "not comparable: another stream or budget.",
    )


def build(
    experiment: Experiment, scale: str, results: Path, out: Path, command: str
) -> dict[str, Path]:
    """Write the experiment's report from the summaries in ``results`` into ``out``."""
    from legion.report.build import ReportOptions, make_report
    from legion.report.render import Section, render_tables_markdown, write_report
    from legion.report.runs import load_runs

    entries = collect(experiment, scale, results)
    if not entries:
        raise LegionError(f"{results}: no finished trial to build {experiment.name} from")
    spec = experiment.spec(scale)
    rows = experiment.headline(entries, scale)
    tables = [headline_table(rows), *experiment.tables(entries)]
    options = ReportOptions(
        tsne_snapshots=0,
        progress=False,
        title=f"{experiment.title} ({experiment.name}, {scale} scale)",
        reference=experiment.reference,
        names={e.path: cell_name(e, spec) for e in entries},
    )
    report = make_report(load_runs([Path(e.path) for e in entries]), options)
    missing = [
        f"Not gathered yet: {folder} (run `legion reproduce {folder.name.rsplit('-', 1)[0]}`); "
        "its trials are missing from the tables."
        for folder in missing_lenders(experiment, scale, results)
    ]
    lent = [
        f"{b.experiment}'s trials of the same seeds as its "
        + ", ".join("/".join(v for v in cell.values()) for cell in b.cells.values())
        + " (the same training configuration, so they run once)"
        for b in experiment.borrows
    ]
    lent += [
        f"{r.experiment}'s trials of {', '.join(r.values)} on the same seeds, shown as a "
        "reference (another training; nothing of it runs in this sweep)"
        for r in experiment.references
    ]
    report.sections.insert(
        0,
        Section(
            experiment.title,
            [
                f"Paper: {experiment.paper}",
                f"Measured: {len(entries)} finished trial(s) of the sweep {spec.name} (preset "
                f"{spec.preset}){''.join(f'; with {t}' for t in lent)}; rebuilt with "
                f"`{command}`.",
                *missing,
                *([note] if (note := experiment.budget(scale)) else []),
                *experiment.notes,
            ],
            tables=tables,
            figures=experiment.figures(entries) if experiment.figures else [],
        ),
    )
    written = write_report(report, Path(out))
    head = Path(out) / "headline.json"
    atomic_write_json(
        head, {"experiment": experiment.name, "scale": scale, "rows": [asdict(r) for r in rows]}
    )
    # the experiment's own tables alone, for its section of docs/results.md (overview.py)
    own = Path(out) / "tables.md"
    own.write_text(
        f"*Built by `{command}` from `{results}` ({len(entries)} trials).*\n\n"
        + render_tables_markdown(tables[1:]),
        encoding="utf-8",
    )
    return {**written, "headline": head, "tables": own}


def copy_results(sweep_results: Path, results: Path) -> None:
    """The gathered summaries, records and index of a sweep, copied to where they are
    committed. A trial that the results folder already holds as finished, and that the
    sweep folder has not finished (a sweep folder started afresh, or one that runs only
    some of the cells), keeps its committed entry: gathering never drops a result."""
    results.mkdir(parents=True, exist_ok=True)
    old_index = results / "index.json"
    kept = {}
    if old_index.is_file():
        kept = {
            t["trial"]: t
            for t in json.loads(old_index.read_text())["trials"]
            if t["state"] == "done" and t.get("summary") and (results / t["summary"]).is_file()
        }
    for f in [*Path(sweep_results).glob("*.json"), *Path(sweep_results).glob("*.csv")]:
        if f.name != "index.json":
            shutil.copyfile(f, results / f.name)
    index = json.loads((Path(sweep_results) / "index.json").read_text())
    index["trials"] = [
        t if t["state"] == "done" else kept.get(t["trial"], t) for t in index["trials"]
    ]
    atomic_write_json(old_index, index)


# ---------------------------------------------------------------------- the plan


#: The last fields of :func:`_shape` for a run without cloning, heads or diagnostics.
PLAIN = (False, 0, False)


def _shape(cfg: dict[str, Any]) -> tuple:
    """What the seconds per env step depend on most: method, mode, networks, evaluation, and
    the LEGION switches that add work to every update (cloning, heads) or to the run
    (diagnostics), so that a variant is priced only from runs of the same variant."""
    sac = cfg.get("sac", {})
    legion = cfg.get("legion", {}) if cfg.get("agent") == "legion" else {}
    return (
        cfg.get("agent"),
        cfg.get("mode", "lifelong"),
        sac.get("hidden"),
        sac.get("layers"),
        cfg.get("eval_protocol", "training"),
        bool(legion.get("clone_weight", 0.0) or legion.get("clone_critic_weight", 0.0)),
        int(legion.get("heads", 0)),
        bool(cfg.get("diagnostics", False)),
    )


def measured_costs(roots: list[str]) -> dict[tuple, tuple[float, list[str], bool]]:
    """Median seconds per env step of committed run summaries, by :func:`_shape`, the files
    behind each, and whether they are CPU time. A summary's process CPU time (``cpu_seconds``)
    is the measure where it has one, since it does not grow when the run shares the machine;
    where no summary of a shape has it, its wall time (training + evaluation)."""
    found: dict[tuple, list[tuple[bool, float, str]]] = {}
    for root in roots:
        for f in sorted(glob.glob(str(Path(root) / "**" / "*.json"), recursive=True)):
            try:
                d = json.loads(Path(f).read_text())
                cfg = d["config"]["config"]
                cpu = d.get("cpu_seconds")
                seconds = cpu if cpu else d["train_seconds"] + d["eval_seconds"]
                s = seconds / d["global_step"]
            except (KeyError, TypeError, ValueError, ZeroDivisionError, json.JSONDecodeError):
                continue
            found.setdefault(_shape(cfg), []).append((bool(cpu), float(s), f))
    out = {}
    for shape, rows in found.items():
        best = [r for r in rows if r[0]] or rows
        cpu = bool(best[0][0])
        out[shape] = (float(np.median([s for _, s, _ in best])), [f for _, _, f in best], cpu)
    return out


def plan(
    experiment: Experiment,
    scale: str,
    roots: list[str],
    only: dict[str, set[str]] | None = None,
) -> tuple[list[list[str]], str]:
    """One row per trial (those matching ``only``, :func:`legion.sweep.spec.select`), first
    the cells it borrows from other experiments' sweeps (named ``LENDER/TRIAL``): name, env
    steps, seconds per step (measured), CPU-hours; and a closing line with the total."""
    from legion.sweep.spec import select

    costs = measured_costs(roots)
    rows, total, unknown, bounds, uppers, lent = [], 0.0, 0, 0, 0, 0
    for part, sel in experiment.parts(scale, only):
        prefix, spec = ("" if part is experiment else f"{part.name}/"), part.spec(scale)
        for trial in select(spec.trials(Path(".")), sel):
            steps, per_step, text, hours = _price(spec, trial, costs)
            rows.append([prefix + trial.name, steps, per_step, text])
            lent += bool(prefix)
            if hours is None:
                unknown += 1
                continue
            total += hours
            bounds += per_step.startswith("≥")
            uppers += per_step.startswith("≤")
    line = f"{len(rows)} trials, {total:.1f} CPU-hours measured"
    if lent:
        line += (
            f" ({lent} of them trials of another experiment's sweep that this one shares, "
            "run once for both)"
        )
    if bounds:
        line += (
            f" ({bounds} trial(s) priced at their plain method's cost, a lower bound: their "
            "variant adds work no committed summary has timed)"
        )
    if uppers:
        line += (
            f" ({uppers} trial(s) priced at the CPU time of the same runs with the "
            "diagnostics, an upper bound: no committed summary times them without)"
        )
    if unknown:
        line += f" + {unknown} trial(s) whose method and size no committed summary has timed"
    return rows, line


def _price(spec, trial, costs) -> tuple[str, str, str, float | None]:
    """A trial's env steps, seconds per step and CPU-hours as text, and the hours (None where
    no committed summary times its method and size)."""
    from legion.tasks.streams import parse_stream
    from legion.train.config import resolve_config

    cfg = resolve_config(spec.preset, spec.overrides + trial.overrides())
    stream = parse_stream(cfg.stream, cfg.steps_per_task, cfg.loops or None, cfg.seed)
    steps = stream.total_steps
    if cfg.mode == "multitask":
        steps = cfg.steps_per_task * len(stream.unique_tasks)
    shape = _shape(cfg.to_dict())
    cost, bound = costs.get(shape), ""
    observed = costs.get(shape[:-1] + (True,))
    if not shape[-1] and observed and observed[2] and not (cost and cost[2]):
        # timed only by wall time, which grows with the machine's load, or not at all: the
        # CPU time of the same runs with the diagnostics, which add work, an upper bound
        cost, bound = observed, "≤ "
    if cost is None and shape[5:7] != PLAIN[:2]:
        # a variant with extra work never timed: its plain method's cost, a lower bound
        plain = costs.get(shape[:5] + PLAIN[:2] + shape[-1:]) or costs.get(shape[:5] + PLAIN)
        cost, bound = plain, "≥ "
    if cost is None:
        return f"{steps:,}", "not measured", "?", None
    hours = steps * cost[0] * spec.threads / 3600
    return f"{steps:,}", f"{bound}{cost[0] * 1000:.1f} ms", f"{bound}{hours:.2f}", hours
