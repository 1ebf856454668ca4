"""The report index: Markdown (next to the files it links) and one self-contained HTML page.

Why self-contained: the HTML is mailed around and opened from anywhere, so images are embedded
as base64 data URIs and tables are inline HTML; it loads nothing from the network.
"""

from __future__ import annotations

import base64
import csv
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

from reports.format import Table, to_csv, to_markdown

_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}

CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1200px; color: #222; padding: 0 1em; }
h1 { border-bottom: 2px solid #446; }
h2 { margin-top: 2em; color: #335; }
table { border-collapse: collapse; font-size: 12px; margin: 0.5em 0 1.5em; }
caption { caption-side: top; text-align: left; font-style: italic; padding-bottom: 0.3em; }
th, td { border-bottom: 1px solid #ccc; padding: 3px 8px; }
th { background: #eef; border-top: 2px solid #446; border-bottom: 1px solid #446; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; } figcaption { font-size: 13px; color: #555; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { background: #fff8e0; border-left: 4px solid #e0b000; padding: 0.4em 0.8em; }
.files { font-size: 12px; color: #666; }
"""


@dataclass
class Figure:
    """An image file of the report with its caption."""

    path: Path
    caption: str


@dataclass
class Section:
    """A titled part of the report: notes, tables (with the base name of their files), figures."""

    title: str
    notes: list[str] = field(default_factory=list)
    tables: list[tuple[str, Table]] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def to_index_markdown(title: str, sections: list[Section], root: Path, notes: list[str]) -> str:
    """The Markdown index: tables inline, figures as relative links, table files listed."""
    lines = [f"# {title}", ""]
    lines += [f"> {n}" for n in notes] + ([""] if notes else [])
    for s in sections:
        lines += [f"## {s.title}", ""]
        for n in s.notes:
            lines += [f"> {n}", ""]
        for name, t in s.tables:
            lines += [
                to_markdown(t),
                (
                    f"Files: [md](tables/{name}.md), [csv](tables/{name}.csv), "
                    f"[tex](tables/{name}.tex)"
                ),
                "",
            ]
        for f in s.figures:
            lines += [f"![{f.caption}]({_rel(f.path, root)})", "", f"*{f.caption}*", ""]
    return "\n".join(lines).rstrip() + "\n"


def table_html(table: Table) -> str:
    """An HTML table with the same cell text as the CSV (one formatting rule for every output)."""
    rows = list(csv.reader(io.StringIO(to_csv(table))))
    head, body = rows[0], rows[1:]
    numeric = []
    for j in range(len(head)):
        vals = [r[j] for r in body if r[j] != ""]
        numeric.append(bool(vals) and all(_looks_numeric(v) for v in vals))
    out = ["<table>"]
    if table.caption:
        out.append(f"<caption>{html.escape(table.caption)}</caption>")
    out.append(
        "<thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr></thead><tbody>"
    )
    for r in body:
        cells = []
        for j, v in enumerate(r):
            cls = ' class="num"' if numeric[j] else ""
            cells.append(f"<td{cls}>{html.escape(v if v != '' else table.missing)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _looks_numeric(v: str) -> bool:
    try:
        float(v.split(" ± ")[0])
    except ValueError:
        return False
    return True


def data_uri(path: Path) -> str:
    """The file as a base64 data URI (PNG, GIF or JPEG)."""
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        raise ValueError(f"cannot embed {path.name}: unknown image type {path.suffix!r}")
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def to_index_html(title: str, sections: list[Section], notes: list[str]) -> str:
    """One HTML page that needs no other file: CSS inline, images as data URIs."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    parts += [f'<p class="note">{html.escape(n)}</p>' for n in notes]
    parts.append(
        "<ul>"
        + "".join(
            f'<li><a href="#s{i}">{html.escape(s.title)}</a></li>' for i, s in enumerate(sections)
        )
        + "</ul>"
    )
    for i, s in enumerate(sections):
        parts.append(f'<h2 id="s{i}">{html.escape(s.title)}</h2>')
        parts += [f'<p class="note">{html.escape(n)}</p>' for n in s.notes]
        for name, t in s.tables:
            parts.append(table_html(t))
            parts.append(f'<p class="files">tables/{html.escape(name)}.md · .csv · .tex</p>')
        for f in s.figures:
            parts.append(
                f'<figure><img src="{data_uri(f.path)}" alt="{html.escape(f.caption)}">'
                f"<figcaption>{html.escape(f.caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
