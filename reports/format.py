"""Result tables for the robustness CLI and the reports: Markdown, CSV, LaTeX (booktabs), text.

One :class:`Table` (columns, rows of dicts, caption) renders to every format with the same,
deterministic cell formatting, so a number reads identically in the console, the README and the
paper:

* floats with a fixed number of decimals (per column or per table); ``-0.0`` prints as ``0.0``;
* ``None`` and NaN print as the table's ``missing`` marker, ``n/a`` unless the table says
  otherwise, in every format (an undefined figure is never shown as 0 nor left blank);
* a ``(mean, std)`` pair prints as ``mean ± std`` (``$\\pm$`` in LaTeX), for seed statistics;
  a missing std prints the mean alone;
* numeric columns are right-aligned, text columns left-aligned, unless a column says otherwise;
* a column may mark its best value (``best="max"`` or ``"min"``) in bold (Markdown and LaTeX).

Plain Python only (no numpy or pandas needed; numpy scalars are accepted as numbers).
"""

from __future__ import annotations

import csv
import io
import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

Align = Literal["l", "r", "c"]
Format = Literal["markdown", "csv", "latex", "text"]

_LATEX_SPECIAL: dict[str, str] = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}
_SUFFIX_FORMAT: dict[str, Format] = {
    ".md": "markdown",
    ".csv": "csv",
    ".tex": "latex",
    ".txt": "text",
}


@dataclass(frozen=True)
class Column:
    """One table column.

    Attributes:
        key: the row-dict key it reads.
        header: the printed header (default: the key).
        decimals: decimals for floats in this column (default: the table's).
        align: "l", "r" or "c"; default right for numeric columns, left otherwise.
        best: "max" or "min" marks the best numeric value(s) in bold (Markdown, LaTeX).
    """

    key: str
    header: str | None = None
    decimals: int | None = None
    align: Align | None = None
    best: Literal["max", "min"] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.key, str) or not self.key:
            raise ValueError(f"Column.key must be a non-empty string, got {self.key!r}")
        if self.decimals is not None and (not isinstance(self.decimals, int) or self.decimals < 0):
            raise ValueError(
                f"Column {self.key!r}: decimals must be an int >= 0, got {self.decimals!r}"
            )
        if self.align not in (None, "l", "r", "c"):
            raise ValueError(
                f"Column {self.key!r}: align must be 'l', 'r' or 'c', got {self.align!r}"
            )
        if self.best not in (None, "max", "min"):
            raise ValueError(
                f"Column {self.key!r}: best must be 'max', 'min' or None, got {self.best!r}"
            )

    @property
    def title(self) -> str:
        """The printed header."""
        return self.key if self.header is None else self.header


ColumnSpec = Column | str | tuple[str, str]


def _as_column(spec: ColumnSpec) -> Column:
    if isinstance(spec, Column):
        return spec
    if isinstance(spec, str):
        return Column(spec)
    if isinstance(spec, tuple) and len(spec) == 2 and all(isinstance(s, str) for s in spec):
        return Column(spec[0], spec[1])
    raise ValueError(
        f"a column must be a Column, a key string or a (key, header) pair, got {spec!r}"
    )


@dataclass
class Table:
    """Columns, rows (dicts keyed by column key) and an optional caption / LaTeX label.

    Row keys that no column names are ignored; a missing key prints as ``missing``.
    """

    columns: list[Column]
    rows: list[Mapping[str, Any]] = field(default_factory=list)
    caption: str | None = None
    label: str | None = None
    decimals: int = 2
    missing: str = "n/a"

    def __post_init__(self) -> None:
        self.columns = [_as_column(c) for c in self.columns]
        if not self.columns:
            raise ValueError("a Table needs at least one column")
        keys = [c.key for c in self.columns]
        dupes = sorted({k for k in keys if keys.count(k) > 1})
        if dupes:
            raise ValueError(f"duplicate column keys: {dupes}")
        if not isinstance(self.decimals, int) or self.decimals < 0:
            raise ValueError(f"Table.decimals must be an int >= 0, got {self.decimals!r}")
        self.rows = list(self.rows)
        for i, row in enumerate(self.rows):
            if not isinstance(row, Mapping):
                raise ValueError(
                    f"row {i} must be a mapping of column key to value, got {type(row).__name__}"
                )

    @classmethod
    def from_rows(
        cls,
        rows: Iterable[Mapping[str, Any]],
        columns: Sequence[ColumnSpec] | None = None,
        *,
        caption: str | None = None,
        label: str | None = None,
        decimals: int = 2,
        missing: str = "n/a",
    ) -> Table:
        """Build a table from row dicts; without ``columns``, keys in order of first appearance."""
        row_list = list(rows)
        if columns is None:
            seen: dict[str, None] = {}
            for i, row in enumerate(row_list):
                if not isinstance(row, Mapping):
                    raise ValueError(f"row {i} must be a mapping, got {type(row).__name__}")
                for k in row:
                    seen.setdefault(str(k), None)
            if not seen:
                raise ValueError("cannot infer columns from no rows; pass columns=[...]")
            columns = list(seen)
        return cls(
            [_as_column(c) for c in columns],
            row_list,
            caption=caption,
            label=label,
            decimals=decimals,
            missing=missing,
        )


TableLike = Table | Sequence[Mapping[str, Any]]


def as_table(obj: TableLike) -> Table:
    """A Table as is, or a list of row dicts turned into one (columns inferred)."""
    if isinstance(obj, Table):
        return obj
    if isinstance(obj, (str, bytes)) or not isinstance(obj, Sequence):
        raise ValueError(f"expected a Table or a list of row dicts, got {type(obj).__name__}")
    return Table.from_rows(obj)


# --- cell formatting ------------------------------------------------------------------------------


def _is_missing(v: Any) -> bool:
    return v is None or (
        isinstance(v, numbers.Real) and not isinstance(v, numbers.Integral) and math.isnan(float(v))
    )


def _is_pair(v: Any) -> bool:
    return (
        isinstance(v, tuple)
        and len(v) == 2
        and all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in v)
    )


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def format_number(value: float, decimals: int) -> str:
    """Fixed-decimal text of a real number; ``-0.00`` becomes ``0.00``, infinities ``inf``."""
    if isinstance(value, numbers.Integral):
        return str(int(value))
    f = float(value)
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    text = f"{f:.{decimals}f}"
    if text.startswith("-") and text.strip("-0.") == "":
        text = text[1:]
    return text


def _cell_text(v: Any, decimals: int, missing: str, pm: str) -> str:
    """Unescaped text of one cell."""
    if _is_missing(v):
        return missing
    if _is_pair(v):
        if _is_missing(v[0]):
            return missing
        if _is_missing(v[1]):  # one seed or unknown spread: the mean alone
            return format_number(v[0], decimals)
        return f"{format_number(v[0], decimals)}{pm}{format_number(v[1], decimals)}"
    if isinstance(v, bool):
        return str(v)
    if _is_number(v):
        return format_number(v, decimals)
    return str(v)


def _sort_value(v: Any) -> float | None:
    """The number a cell is ranked by for ``best`` (a pair ranks by its mean)."""
    if _is_missing(v):
        return None
    if _is_pair(v):
        return None if _is_missing(v[0]) else float(v[0])
    if _is_number(v):
        return float(v)
    return None


def _align(table: Table, col: Column) -> Align:
    if col.align is not None:
        return col.align
    values = [row.get(col.key) for row in table.rows]
    present = [v for v in values if not _is_missing(v)]
    if present and all((_is_number(v) or _is_pair(v)) for v in present):
        return "r"
    return "l"


def _best_rows(table: Table, col: Column, decimals: int) -> set[int]:
    """Rows holding the column's best value, compared as printed (so ties look like ties)."""
    if col.best is None:
        return set()
    ranked: list[tuple[int, float]] = []
    for i, row in enumerate(table.rows):
        v = _sort_value(row.get(col.key))
        if v is not None and not math.isnan(v):
            ranked.append((i, round(v, decimals)))
    if not ranked:
        return set()
    target = max(v for _, v in ranked) if col.best == "max" else min(v for _, v in ranked)
    return {i for i, v in ranked if v == target}


def _grid(table: Table, pm: str, missing: str) -> tuple[list[str], list[list[str]], list[set[int]]]:
    """Headers, cell texts (rows x columns) and, per column, the rows to bold."""
    headers = [c.title for c in table.columns]
    cells: list[list[str]] = []
    for row in table.rows:
        cells.append(
            [
                _cell_text(
                    row.get(c.key),
                    table.decimals if c.decimals is None else c.decimals,
                    missing,
                    pm,
                )
                for c in table.columns
            ]
        )
    best = [
        _best_rows(table, c, table.decimals if c.decimals is None else c.decimals)
        for c in table.columns
    ]
    return headers, cells, best


def _pad(text: str, width: int, align: Align) -> str:
    if align == "r":
        return text.rjust(width)
    if align == "c":
        return text.center(width)
    return text.ljust(width)


# --- renderers ------------------------------------------------------------------------------------


def _md_escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def to_markdown(table: TableLike) -> str:
    """GitHub/pandoc Markdown with padded columns; the caption as a ``Table:`` line above."""
    t = as_table(table)
    headers, cells, best = _grid(t, " ± ", t.missing)
    aligns = [_align(t, c) for c in t.columns]
    head = [_md_escape(h) for h in headers]
    body = [
        [f"**{_md_escape(x)}**" if i in best[j] else _md_escape(x) for j, x in enumerate(row)]
        for i, row in enumerate(cells)
    ]
    widths = [max(3, len(head[j]), *(len(r[j]) for r in body)) for j in range(len(head))]
    rules = []
    for w, a in zip(widths, aligns, strict=True):
        if a == "r":
            rules.append("-" * (w - 1) + ":")
        elif a == "c":
            rules.append(":" + "-" * (w - 2) + ":")
        else:
            rules.append(":" + "-" * (w - 1))
    lines = []
    if t.caption:
        lines += [f"Table: {_md_escape(t.caption)}", ""]
    lines.append(
        "| "
        + " | ".join(_pad(h, w, a) for h, w, a in zip(head, widths, aligns, strict=True))
        + " |"
    )
    lines.append("|" + "|".join(f" {r} " for r in rules) + "|")
    for r in body:
        lines.append(
            "| "
            + " | ".join(_pad(x, w, a) for x, w, a in zip(r, widths, aligns, strict=True))
            + " |"
        )
    return "\n".join(lines) + "\n"


def to_csv(table: TableLike) -> str:
    """RFC 4180 CSV (``\\n`` line ends): header row of column titles, missing cells as ``missing``.

    Numbers keep the table's fixed decimals, so a CSV diff shows only real changes.
    """
    t = as_table(table)
    headers, cells, _ = _grid(t, " ± ", t.missing)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(headers)
    writer.writerows(cells)
    return buf.getvalue()


def latex_escape(text: str) -> str:
    """Escape LaTeX's special characters for text mode (one pass, so nothing is escaped twice)."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text).replace("\n", " ")


def to_latex(table: TableLike, *, placement: str = "t") -> str:
    """A booktabs ``tabular``; wrapped in a ``table`` float with caption/label when either is set.

    Needs ``\\usepackage{booktabs}``. Bold best values use ``\\textbf``.
    """
    t = as_table(table)
    headers, cells, best = _grid(t, "\x00", t.missing)  # placeholder survives escaping

    def cell(x: str, bold: bool) -> str:
        esc = latex_escape(x).replace("\x00", r" $\pm$ ")
        return rf"\textbf{{{esc}}}" if bold else esc

    aligns = "".join(_align(t, c) for c in t.columns)
    body = [
        "\\begin{tabular}{" + aligns + "}",
        "\\toprule",
        " & ".join(latex_escape(h) for h in headers) + " \\\\",
        "\\midrule",
    ]
    for i, row in enumerate(cells):
        body.append(" & ".join(cell(x, i in best[j]) for j, x in enumerate(row)) + " \\\\")
    body += ["\\bottomrule", "\\end{tabular}"]
    if not t.caption and not t.label:
        return "\n".join(body) + "\n"
    lines = [f"\\begin{{table}}[{placement}]", "\\centering"]
    if t.caption:
        lines.append(f"\\caption{{{latex_escape(t.caption)}}}")
    if t.label:
        lines.append(f"\\label{{{t.label}}}")
    lines += body
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


def to_text(table: TableLike) -> str:
    """A console table: caption line, headers, a dashed rule, two spaces between columns."""
    t = as_table(table)
    headers, cells, _ = _grid(t, " ± ", t.missing)
    aligns = [_align(t, c) for c in t.columns]
    widths = [max(len(headers[j]), *(len(r[j]) for r in cells)) for j in range(len(headers))]
    lines = []
    if t.caption:
        lines.append(t.caption)
    lines.append(
        "  ".join(_pad(h, w, a) for h, w, a in zip(headers, widths, aligns, strict=True)).rstrip()
    )
    lines.append("  ".join("-" * w for w in widths))
    for r in cells:
        lines.append(
            "  ".join(_pad(x, w, a) for x, w, a in zip(r, widths, aligns, strict=True)).rstrip()
        )
    return "\n".join(lines) + "\n"


def render(table: TableLike, fmt: Format) -> str:
    """Render in one of "markdown", "csv", "latex", "text"."""
    renderers = {"markdown": to_markdown, "csv": to_csv, "latex": to_latex, "text": to_text}
    if fmt not in renderers:
        raise ValueError(f"unknown table format {fmt!r}; choose one of {sorted(renderers)}")
    return renderers[fmt](table)


def write(table: TableLike, path: str | Path, fmt: Format | None = None) -> Path:
    """Write a table to ``path``; the format follows its suffix (.md .csv .tex .txt) by default."""
    p = Path(path)
    if fmt is None:
        if p.suffix not in _SUFFIX_FORMAT:
            raise ValueError(
                f"cannot tell the table format from suffix {p.suffix!r}; use one of "
                f"{sorted(_SUFFIX_FORMAT)} or pass fmt="
            )
        fmt = _SUFFIX_FORMAT[p.suffix]
    p.write_text(render(table, fmt), encoding="utf-8")
    return p
