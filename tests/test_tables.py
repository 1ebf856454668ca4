"""Golden-string tests of reports.format (Markdown, CSV, LaTeX booktabs, console text); a missing
value prints as n/a in every format (undefined, never 0 and never an empty cell)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reports.format import (
    Column,
    Table,
    as_table,
    format_number,
    latex_escape,
    render,
    to_csv,
    to_latex,
    to_markdown,
    to_text,
    write,
)


def sample_table() -> Table:
    rows = [
        {"model": "BEVCar", "vehicle": 58.4321, "map": (54.3, 0.25), "seeds": 3},
        {"model": "cam_only & x", "vehicle": -0.0001, "map": None, "seeds": 2},
        {"model": "ResNet", "vehicle": 57.3, "map": (53.0, math.nan), "seeds": 3},
    ]
    cols = [
        Column("model"),
        Column("vehicle", "Vehicle IoU", decimals=1, best="max"),
        Column("map", "Map mIoU"),
        Column("seeds", "n"),
    ]
    return Table(cols, rows, caption="Clean results (50% IoU)", label="tab:clean")


def test_markdown_golden():
    expected = (
        "Table: Clean results (50% IoU)\n"
        "\n"
        "| model        | Vehicle IoU |     Map mIoU |   n |\n"
        "| :----------- | ----------: | -----------: | --: |\n"
        "| BEVCar       |    **58.4** | 54.30 ± 0.25 |   3 |\n"
        "| cam_only & x |         0.0 |          n/a |   2 |\n"
        "| ResNet       |        57.3 |        53.00 |   3 |\n"
    )
    assert to_markdown(sample_table()) == expected


def test_csv_golden():
    expected = (
        "model,Vehicle IoU,Map mIoU,n\n"
        "BEVCar,58.4,54.30 ± 0.25,3\n"
        "cam_only & x,0.0,n/a,2\n"
        "ResNet,57.3,53.00,3\n"
    )
    assert to_csv(sample_table()) == expected


def test_latex_golden():
    expected = (
        "\\begin{table}[t]\n"
        "\\centering\n"
        "\\caption{Clean results (50\\% IoU)}\n"
        "\\label{tab:clean}\n"
        "\\begin{tabular}{lrrr}\n"
        "\\toprule\n"
        "model & Vehicle IoU & Map mIoU & n \\\\\n"
        "\\midrule\n"
        "BEVCar & \\textbf{58.4} & 54.30 $\\pm$ 0.25 & 3 \\\\\n"
        "cam\\_only \\& x & 0.0 & n/a & 2 \\\\\n"
        "ResNet & 57.3 & 53.00 & 3 \\\\\n"
        "\\bottomrule\n"
        "\\end{tabular}\n"
        "\\end{table}\n"
    )
    assert to_latex(sample_table()) == expected


def test_text_golden():
    expected = (
        "Clean results (50% IoU)\n"
        "model         Vehicle IoU      Map mIoU  n\n"
        "------------  -----------  ------------  -\n"
        "BEVCar               58.4  54.30 ± 0.25  3\n"
        "cam_only & x          0.0           n/a  2\n"
        "ResNet               57.3         53.00  3\n"
    )
    assert to_text(sample_table()) == expected


def test_plain_rows_and_bare_tabular():
    rows = [{"corruption": "fog", "mCE": 101.25}, {"corruption": "snow", "RR": 80.0, "mCE": 99.5}]
    assert to_markdown(rows) == (
        "| corruption |    mCE |    RR |\n"
        "| :--------- | -----: | ----: |\n"
        "| fog        | 101.25 |   n/a |\n"
        "| snow       |  99.50 | 80.00 |\n"
    )
    assert to_latex(rows) == (
        "\\begin{tabular}{lrr}\n"
        "\\toprule\n"
        "corruption & mCE & RR \\\\\n"
        "\\midrule\n"
        "fog & 101.25 & n/a \\\\\n"
        "snow & 99.50 & 80.00 \\\\\n"
        "\\bottomrule\n"
        "\\end{tabular}\n"
    )


def test_latex_escaping_is_single_pass():
    assert latex_escape(r"a_b & 5% $x$ #1 {y} ~ ^ \z") == (
        r"a\_b \& 5\% \$x\$ \#1 \{y\} \textasciitilde{} \textasciicircum{} \textbackslash{}z"
    )


def test_markdown_escapes_pipes():
    t = Table.from_rows([{"name": "a|b", "v": 1.0}])
    assert "| a\\|b |" in to_markdown(t)


def test_number_formatting_is_deterministic():
    assert format_number(-0.0001, 2) == "0.00"
    assert format_number(-0.006, 2) == "-0.01"
    assert format_number(2.675, 2) == f"{2.675:.2f}"
    assert format_number(float("inf"), 1) == "inf"
    assert format_number(np.float32(0.5), 3) == "0.500"
    assert format_number(np.int64(7), 3) == "7"
    t = Table.from_rows([{"x": np.float64(1.23456), "b": True, "s": None}], decimals=3)
    assert to_csv(t) == "x,b,s\n1.235,True,n/a\n"


def test_best_marks_ties_as_printed():
    t = Table(
        [Column("v", best="min", decimals=1)], [{"v": 1.04}, {"v": 1.01}, {"v": 2.0}, {"v": None}]
    )
    md = to_markdown(t)
    assert md.count("**1.0**") == 2 and "**2.0**" not in md


def test_alignment_override_and_text_column():
    t = Table([Column("a", align="c"), "b"], [{"a": 1, "b": "x"}, {"a": 22, "b": 3}])
    assert to_markdown(t).splitlines()[1] == "| :-: | :-- |"
    assert to_latex(t).splitlines()[0] == "\\begin{tabular}{cl}"


def test_render_and_write(tmp_path):
    t = sample_table()
    assert render(t, "csv") == to_csv(t)
    path = write(t, tmp_path / "clean.tex")
    assert path.read_text(encoding="utf-8") == to_latex(t)
    with pytest.raises(ValueError, match="suffix"):
        write(t, tmp_path / "clean.xlsx")
    with pytest.raises(ValueError, match="unknown table format"):
        render(t, "html")  # type: ignore[arg-type]


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="duplicate column"):
        Table(["a", "a"], [])
    with pytest.raises(ValueError, match="at least one column"):
        Table([], [])
    with pytest.raises(ValueError, match="row 0"):
        Table(["a"], [[1, 2]])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="infer columns"):
        Table.from_rows([])
    with pytest.raises(ValueError, match="decimals"):
        Column("a", decimals=-1)
    with pytest.raises(ValueError, match="Table or a list"):
        as_table("not a table")  # type: ignore[arg-type]
