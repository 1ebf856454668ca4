"""The robustness report: ``python -m reports build RUN_DIR... --out DIR``.

Turns robustness runs (``python -m bevcar.robustness``) and closed-loop suites
(``python -m bevcar.suite``) into tables (Markdown, CSV, LaTeX booktabs), figures (PNG, GIF), a
Markdown index and one self-contained HTML page. ``python -m reports demo --out DIR`` produces
small runs with the shipped model first, then the report.

Why a separate package: the report only reads result files, so it imports without torch (torch
and timm take seconds to import); only :mod:`reports.qualitative`, which re-runs the models for
the BEV panels, needs them, and :mod:`reports.build` imports it only when the panels are asked for.
"""

from __future__ import annotations

from bevcontract.errors import FileFormatError


class ReportError(FileFormatError):
    """Bad input to the report (missing files, wrong run dir); printed as one line, exit code 2."""


__all__ = ["ReportError"]
