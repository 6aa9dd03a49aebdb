"""The opening table of ``docs/results.md``: every experiment, the paper's figure, ours.

Each recipe's build writes ``docs/results/NAME[-paper]/headline.json``
(:func:`legion.reproduce.build.build`); :func:`overview_table` gathers them in the registry's
order, one line per measured quantity and a "not run yet" line for an experiment with no
headline at either scale, and :func:`update_page` writes that table between two marker
comments of the page, leaving the rest of the page as it is. It reads only committed files,
so the same headlines give the same page, byte for byte.
"""

from __future__ import annotations

import json
from pathlib import Path

from legion.errors import LegionError
from legion.reproduce.experiments import EXPERIMENTS, HEADLINE_HEADER, SCALES

START = "<!-- legion reproduce: overview (rebuilt by `legion reproduce --overview`) -->"
END = "<!-- /legion reproduce: overview -->"


def headline_file(docs_results: Path, name: str, scale: str) -> Path:
    """Where the build of ``name`` at ``scale`` writes its headline."""
    return Path(docs_results) / (name if scale == "cpu" else f"{name}-{scale}") / "headline.json"


def overview_rows(docs_results: Path) -> list[list[str]]:
    """One row per headline quantity of every experiment and scale that has been built, and
    one "not run yet" row per experiment that has not."""
    rows = []
    for name, exp in EXPERIMENTS.items():
        found = False
        for scale in SCALES:
            f = headline_file(docs_results, name, scale)
            if not f.is_file():
                continue
            found = True
            for r in json.loads(f.read_text())["rows"]:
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


def update_page(page: Path, docs_results: Path) -> bool:
    """Write the overview between :data:`START` and :data:`END` of ``page`` (after its first
    heading if the markers are not there yet); True if the page changed."""
    page = Path(page)
    text = page.read_text() if page.is_file() else "# Results\n"
    block = f"{START}\n\n{overview_table(docs_results)}\n{END}"
    if START in text:
        if END not in text:
            raise LegionError(f"{page}: the overview's start marker has no end marker {END!r}")
        head, rest = text.split(START, 1)
        _, tail = rest.split(END, 1)
        new = head + block + tail
    else:
        first, _, rest = text.partition("\n")
        new = f"{first}\n\n{block}\n{rest}" if first.startswith("#") else f"{block}\n\n{text}"
    if new == text:
        return False
    page.write_text(new)
    return True
