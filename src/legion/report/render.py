"""Writing a report as a self-contained HTML page (images embedded as base64 PNG) and as a
Markdown twin (images as PNG files in ``figures/`` next to it)."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

from legion.report.tables import Table

__all__ = [
    "FigureItem",
    "Report",
    "Section",
    "render_html",
    "render_markdown",
    "render_tables_markdown",
    "write_report",
]


@dataclass(frozen=True)
class FigureItem:
    """One figure: ``name`` is its file name (``figures/<name>``), ``png`` its bytes."""

    name: str
    title: str
    caption: str
    png: bytes


@dataclass
class Section:
    """A part of the report: a heading, paragraphs, tables and figures, and sub-sections."""

    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[FigureItem] = field(default_factory=list)
    children: list[Section] = field(default_factory=list)
    items: list[str] = field(default_factory=list)
    """A bullet list after the paragraphs (e.g. the run files)."""

    @property
    def anchor(self) -> str:
        keep = [c.lower() if c.isalnum() else "-" for c in self.title]
        return "-".join(p for p in "".join(keep).split("-") if p)


@dataclass
class Report:
    """The whole report: title, opening paragraphs, a bullet list (the runs), sections."""

    title: str
    paragraphs: list[str]
    sections: list[Section]
    items: list[str] = field(default_factory=list)

    def figures(self) -> list[FigureItem]:
        out: list[FigureItem] = []

        def walk(sections: list[Section]) -> None:
            for s in sections:
                out.extend(s.figures)
                walk(s.children)

        walk(self.sections)
        return out


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 2rem auto;
       max-width: 1150px; padding: 0 1rem; color: #1f2328; line-height: 1.45; }
h1 { border-bottom: 2px solid #d0d7de; padding-bottom: .3rem; }
h2 { border-bottom: 1px solid #d0d7de; padding-bottom: .2rem; margin-top: 2.2rem; }
h3 { margin-top: 1.6rem; }
table { border-collapse: collapse; margin: .6rem 0; font-size: .88rem;
        font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #d0d7de; padding: .25rem .55rem; text-align: right; }
th { background: #f6f8fa; }
td:nth-child(-n+2), th:nth-child(-n+2) { text-align: left; }
tr:last-child td { font-weight: 600; }
table.plain tr:last-child td { font-weight: normal; }
figure { margin: 1rem 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eaeef2; }
figcaption, .note { color: #57606a; font-size: .85rem; }
nav ul { columns: 2; }
code { background: #f6f8fa; padding: 0 .2rem; }
"""


def _html_table(table: Table) -> str:
    plain = "" if table.rows and table.rows[-1][:2] == ["", "Average"] else ' class="plain"'
    head = "".join(f"<th>{html.escape(h)}</th>" for h in table.header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in table.rows
    )
    note = f'<p class="note">{html.escape(table.note)}</p>' if table.note else ""
    return (
        f"<h4>{html.escape(table.title)}</h4><table{plain}><thead><tr>{head}</tr></thead>"
        f"<tbody>{body}</tbody></table>{note}"
    )


def _html_figure(fig: FigureItem) -> str:
    data = base64.b64encode(fig.png).decode("ascii")
    return (
        f'<figure><img alt="{html.escape(fig.title)}" src="data:image/png;base64,{data}">'
        f"<figcaption><b>{html.escape(fig.title)}.</b> {html.escape(fig.caption)}</figcaption>"
        "</figure>"
    )


def _html_section(section: Section, level: int) -> str:
    parts = [f'<h{level} id="{section.anchor}">{html.escape(section.title)}</h{level}>']
    parts += [f"<p>{html.escape(p)}</p>" for p in section.paragraphs]
    if section.items:
        parts.append(
            "<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in section.items) + "</ul>"
        )
    parts += [_html_table(t) for t in section.tables]
    parts += [_html_figure(f) for f in section.figures]
    parts += [_html_section(c, min(level + 1, 6)) for c in section.children]
    return "\n".join(parts)


def render_html(report: Report) -> str:
    """The whole report as one HTML document with every image embedded."""
    nav = "".join(
        f'<li><a href="#{s.anchor}">{html.escape(s.title)}</a></li>' for s in report.sections
    )
    body = "\n".join(_html_section(s, 2) for s in report.sections)
    paragraphs = "".join(f"<p>{html.escape(p)}</p>" for p in report.paragraphs)
    if report.items:
        paragraphs += "<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in report.items)
        paragraphs += "</ul>"
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(report.title)}</title><style>{_CSS}</style></head>\n<body>\n"
        f"<h1>{html.escape(report.title)}</h1>{paragraphs}<nav><ul>{nav}</ul></nav>\n{body}\n"
        "</body></html>\n"
    )


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def _md_table(table: Table) -> list[str]:
    lines = [f"**{table.title}**", ""]
    lines.append("| " + " | ".join(_md_cell(h) for h in table.header) + " |")
    lines.append("|" + "|".join("---" for _ in table.header) + "|")
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in table.rows]
    if table.note:
        lines += ["", f"*{table.note}*"]
    return lines + [""]


def render_tables_markdown(tables: list[Table]) -> str:
    """Tables alone as Markdown, each with its bold title and its note."""
    return "\n".join(line for t in tables for line in _md_table(t)).rstrip() + "\n"


def _md_section(section: Section, level: int, figure_dir: str) -> list[str]:
    lines = ["#" * level + " " + section.title, ""]
    for p in section.paragraphs:
        lines += [p, ""]
    if section.items:
        lines += [f"- {i}" for i in section.items] + [""]
    for t in section.tables:
        lines += _md_table(t)
    for f in section.figures:
        lines += [f"![{f.title}]({figure_dir}/{f.name})", "", f"*{f.title}.* {f.caption}", ""]
    for c in section.children:
        lines += _md_section(c, min(level + 1, 6), figure_dir)
    return lines


def render_markdown(report: Report, figure_dir: str = "figures") -> str:
    """The report as Markdown; images are linked as ``figure_dir/<name>``."""
    lines = [f"# {report.title}", ""]
    for p in report.paragraphs:
        lines += [p, ""]
    if report.items:
        lines += [f"- {i}" for i in report.items] + [""]
    for s in report.sections:
        lines += _md_section(s, 2, figure_dir)
    return "\n".join(lines).rstrip() + "\n"


def write_report(report: Report, out: Path) -> dict[str, Path]:
    """Write ``report.html``, ``report.md`` and ``figures/*.png`` into ``out``; returns the
    paths by kind (``html``, ``markdown``, ``figures``). Figures an earlier report left in
    ``figures/`` (same naming, ``NN-*.png``) are removed."""
    out.mkdir(parents=True, exist_ok=True)
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    names = {f.name for f in report.figures()}
    for old in figures.glob("[0-9][0-9]-*.png"):  # figures of an earlier report
        if old.name not in names:
            old.unlink()
    for f in report.figures():
        (figures / f.name).write_bytes(f.png)
    (out / "report.html").write_text(render_html(report), encoding="utf-8")
    (out / "report.md").write_text(render_markdown(report), encoding="utf-8")
    return {"html": out / "report.html", "markdown": out / "report.md", "figures": figures}
