"""The study's own page, ``OUT/report/study.{md,html}``: open-loop IoU, dose-response, cell
correlations and the surrogate validation of one study folder.

Why apart from the job: it is a report built from the stages' outputs (``reports build`` has no
section for the last three), not orchestration; the job calls it when its report stage ends.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from reports.format import Column, Table
from reports.html import Section, to_index_html, to_index_markdown
from reports.loaders import load_inputs, run_weights_text
from reports.tables import cell_correlation_table, dose_response_table, iou_table, write_table

#: The fitted profiles of a study, in ``OUT/profiles/``.
PROFILES_FILE = "surrogate_profiles.json"
#: The cells of the study page's validation table (every cell: tables/surrogate_validation_all).
VALIDATION_CELLS = {"vehicle 0-50m", "vehicle 0-20m", "vehicle 20-35m", "vehicle 35-50m", "map (official mean)", "vehicle FP cells / frame"}


def _validation_table(profiles: dict[str, Any], cells: set[str] | None) -> Table:
    """Per measured profile and cell: the open-loop target, the fit goal and what the surrogate achieves."""
    rows = [{"profile": n, **r} for n, p in sorted(profiles.items()) for r in p.get("report", []) if cells is None or r["cell"] in cells]
    fit = next(iter(profiles.values()), {}).get("fit", {})
    fit_at, held_at = (", ".join((fit.get(k) or {}).get("scenarios", [])) or "none" for k in ("fit_frames", "validation_frames"))
    cols = [Column("profile"), Column("cell"), Column("target"), Column("fit_goal", "fit goal"),
            Column("fit", "achieved (fit frames)"), Column("held_out", "achieved (held-out)")]  # fmt: skip
    return Table(cols, rows, decimals=1, label="tab:surrogate-validation", caption=(
        "Surrogate validation (IoU %; FP cells per frame): per measured profile, the model's open-loop value (target), what "
        f"the fit aimed for, and what the surrogate achieves on the fit frames ({fit_at}) and on held-out frames of "
        f"scenarios the fit never saw ({held_at}), at the parameters the closed loop loads."))  # fmt: skip


def write_study_page(out: Path) -> Path:
    """OUT/report/study.{md,html}: open-loop IoU, dose-response, cell correlations and the surrogate
    validation on one page (``reports build`` has no section for the last three); returns the HTML."""
    rep, cl = out / "report", out / "closed_loop"
    runs = load_inputs([out / "open_loop"]).robustness
    iou = iou_table(runs)
    iou.caption = f"{iou.caption or ''} Weights: {' | '.join(run_weights_text(r) for r in runs)}."  # as reports build
    corr, profiles = cl / "cell_correlations.json", json.loads((out / "profiles" / PROFILES_FILE).read_text())["profiles"]
    write_table(_validation_table(profiles, None), rep / "tables", "surrogate_validation_all")
    new = [
        Section("Closed-loop dose-response", tables=[("dose_response", dose_response_table(json.loads((cl / "summary.json").read_text())))]),
        Section("Open-loop IoU vs driving across cells", notes=[] if corr.is_file() else ["fewer than two non-oracle cells: no correlations"],
                tables=[("cell_correlations", cell_correlation_table(json.loads(corr.read_text())))] if corr.is_file() else []),
        Section("Surrogate validation", notes=["Every fitted cell: tables/surrogate_validation_all.md."],
                tables=[("surrogate_validation", _validation_table(profiles, VALIDATION_CELLS))]),
    ]  # fmt: skip
    for sec in new:
        for name, table in sec.tables:
            write_table(table, rep / "tables", name)
    sections = [Section("Open loop", notes=["The full report: index.html (rings, conditions, mRR, figures)."], tables=[("iou", iou)]), *new]
    study = json.loads((out / "study.json").read_text())
    config = study["config"]
    title, notes = f"Study of {config['model']}", [f"python -m {study['job']} configuration: {json.dumps(config)}"]
    (rep / "study.md").write_text(to_index_markdown(title, sections, rep, notes), encoding="utf-8")
    (rep / "study.html").write_text(to_index_html(title, sections, notes), encoding="utf-8")
    return rep / "study.html"
