"""The opening table of ``docs/results.md``: every experiment, the paper's figure, ours.

Each recipe's build writes ``docs/results/NAME[-paper]/headline.json``
(:func:`legion.reproduce.build.build`); :func:`overview_table` gathers them in the registry's
order, one line per measured quantity and a "not run yet" line for an experiment with no
headline at either scale, and :func:`update_page` writes that table between two marker
comments of the page, leaving the rest of the page as it is. The same function refreshes
every block of an experiment's own tables that a section of the page holds
(:func:`tables_start` … :func:`tables_end`, filled from ``docs/results/NAME/tables.md``), so
the tables a section discusses are always the committed report's. It reads only committed
files, so the same headlines and tables give the same page, byte for byte.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from legion.errors import LegionError
from legion.reproduce.experiments import EXPERIMENTS, HEADLINE_HEADER, SCALES

START = "<!-- legion reproduce: overview (rebuilt by `legion reproduce --overview`) -->"
END = "<!-- /legion reproduce: overview -->"
_TABLES = re.compile(r"<!-- legion reproduce: tables of ([\w-]+) \((\w+)\) -->")


def tables_start(name: str, scale: str) -> str:
    """The marker that opens a block of ``name``'s tables at ``scale`` in a page."""
    return f"<!-- legion reproduce: tables of {name} ({scale}) -->"


def tables_end(name: str, scale: str) -> str:
    """The marker that closes it."""
    return f"<!-- /legion reproduce: tables of {name} ({scale}) -->"


def headline_file(docs_results: Path, name: str, scale: str) -> Path:
    """Where the build of ``name`` at ``scale`` writes its headline."""
    return Path(docs_results) / (name if scale == "cpu" else f"{name}-{scale}") / "headline.json"


def overview_rows(docs_results: Path) -> list[list[str]]:
    """One row per headline quantity of every experiment and scale that has been built, and
    one "not run yet" row per experiment that has none (not built, or built from trials that
    measure none of its headline quantities yet, e.g. multitask without LEGION)."""
    rows = []
    for name, exp in EXPERIMENTS.items():
        found = False
        for scale in SCALES:
            f = headline_file(docs_results, name, scale)
            if not f.is_file():
                continue
            lines = json.loads(f.read_text())["rows"]
            found = found or bool(lines)
            for r in lines:
                rows.append([f"`{name}` ({scale})", r["quantity"], r["paper"], r["ours"]])
                rows[-1].append(r["verdict"])
        if not found:
            rows.append([f"`{name}`", exp.title, exp.claim, "not run yet", "not measured"])
    return rows


def overview_table(docs_results: Path) -> str:
    """The Markdown table of :func:`overview_rows`, with a line on how to rebuild it."""
    lines = [
        "| " + " | ".join(HEADLINE_HEADER) + " |",
        "|" + "---|" * len(HEADLINE_HEADER),
    ]
    lines += [
        "| " + " | ".join(c.replace("|", "\\|") for c in r) + " |"
        for r in overview_rows(docs_results)
    ]
    lines += [
        "",
        "Each line comes from `docs/results/NAME/headline.json`, which `legion reproduce NAME` "
        "builds from the summaries committed under `results/reproduce/NAME-SCALE/`; "
        "reproduced: the paper's value lies inside our 95 % interval at the paper's scale; "
        "not comparable: another stream or budget (every `cpu`-scale line).",
    ]
    return "\n".join(lines) + "\n"


def _replace_block(page: Path, text: str, start: str, end: str, content: str) -> str:
    head, rest = text.split(start, 1)
    if end not in rest:
        raise LegionError(f"{page}: the marker {start!r} has no end marker {end!r}")
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n\n{content}\n{end}{tail}"


def refresh_tables(page: Path, text: str, docs_results: Path) -> str:
    """``text`` with every block of an experiment's tables filled from its built
    ``tables.md``; a block whose experiment has not been built is an error naming the
    command that builds it."""
    for name, scale in dict.fromkeys(_TABLES.findall(text)):
        source = headline_file(docs_results, name, scale).with_name("tables.md")
        if not source.is_file():
            raise LegionError(
                f"{page} shows the tables of {name} ({scale}), but {source} does not exist: "
                f"run `legion reproduce {name} --scale {scale} --build-only`"
            )
        content = source.read_text(encoding="utf-8")
        text = _replace_block(
            page, text, tables_start(name, scale), tables_end(name, scale), content
        )
    return text


def update_page(page: Path, docs_results: Path) -> bool:
    """Write the overview between :data:`START` and :data:`END` of ``page`` (after its first
    heading if the markers are not there yet) and refresh its blocks of experiments' tables
    (:func:`refresh_tables`); True if the page changed."""
    page = Path(page)
    text = page.read_text() if page.is_file() else "# Results\n"
    if START in text:
        new = _replace_block(page, text, START, END, overview_table(docs_results))
    else:
        block = f"{START}\n\n{overview_table(docs_results)}\n{END}"
        first, _, rest = text.partition("\n")
        new = f"{first}\n\n{block}\n{rest}" if first.startswith("#") else f"{block}\n\n{text}"
    new = refresh_tables(page, new, docs_results)
    if new == text:
        return False
    page.write_text(new)
    return True
