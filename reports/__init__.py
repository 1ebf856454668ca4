"""The robustness report: ``python -m reports build RUN_DIR... --out DIR``.

Turns robustness runs (``python -m bevcar.robustness``) and closed-loop suites
(``python -m bevcar.suite``) into tables (Markdown, CSV, LaTeX booktabs), figures (PNG, GIF), a
Markdown index and one self-contained HTML page. ``python -m reports demo --out DIR`` produces
small runs with the shipped model first, then the report.

Why a separate package: the report only reads result files, so it must import without torch or
traci; the one helper that re-runs models for the qualitative BEV panels imports torch lazily.
"""

from __future__ import annotations


class ReportError(ValueError):
    """Bad input to the report (missing files, wrong run dir); printed as one line, exit code 2."""


__all__ = ["ReportError"]
