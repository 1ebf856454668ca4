"""Assemble the report: load run dirs, write tables and figures, then index.md and index.html.

Why one function: the CLI's ``build`` and ``demo`` and the tests all go through
:func:`build_report`, so they produce the same layout::

    OUT/index.md  OUT/index.html  OUT/tables/NAME.{md,csv,tex}  OUT/figures/*.png|gif
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bevcontract import records
from bevcontract.errors import UsageError
from reports import ReportError
from reports.episode import pick_episode, recorded_episodes, write_gif, write_strip
from reports.figures import MIN_FIT_POINTS, driving_vs_iou, iou_vs_severity, report_palette
from reports.html import Figure, Section, to_index_html, to_index_markdown
from reports.format import Table
from reports.loaders import Inputs, add_model_mce, load_inputs, run_weights_text
from reports.tables import (
    closed_loop_table,
    conditions_table,
    correlation_table,
    episode_outcomes,
    iou_table,
    rings_table,
    robustness_table,
    write_table,
)

TITLE = "BEVCar robustness report"


def _source_of(args: dict[str, Any]) -> str:
    """'sim highway,urban_grid' or 'nuscenes drn': where a run's frames came from."""
    data = args.get("data", "sim")
    where = ",".join(args.get("scenarios", [])) if data == "sim" else args.get("split", "")
    return f"{data} {where}"


def _with_weights(table: Table, weights: str) -> Table:
    """The table with the weights that made its numbers appended to its caption."""
    table.caption = f"{table.caption or ''} Weights: {weights}.".strip()
    return table


def _robustness_sections(inputs: Inputs, out: Path, qualitative: bool) -> list[Section]:
    runs = inputs.robustness
    tdir, fdir = out / "tables", out / "figures"
    weights = " | ".join(run_weights_text(r) for r in runs)
    notes = [
        f"{r.path.name}: models {', '.join(r.models)}; {r.args.get('frames', '?')} frames of "
        f"{_source_of(r.args)}; "
        f"results from {r.source}" + ("" if r.complete else " (INCOMPLETE: some frames missing)")
        + f". Weights: {run_weights_text(r).split(': ', 1)[1]}"
        for r in runs
    ]
    notes += [f"SANITY FLAG ({r.path.name}): {line}" for r in runs for line in r.sanity]
    iou = Section("Open-loop IoU per corruption and severity", notes=notes)
    for name, table in (("iou", iou_table(runs)),):
        _with_weights(table, weights)
        write_table(table, tdir, name)
        iou.tables.append((name, table))
    fig = iou_vs_severity(runs, fdir / "iou_vs_severity.png", report_palette(runs, inputs.suites))
    if fig is not None:
        iou.figures.append(
            Figure(
                fig,
                "Dataset-level IoU (%) against corruption severity (0 = clean), one panel per corruption; "
                "bars: 95 % scene-bootstrap intervals (absent where fewer than 2 scenes carry the figure). "
                "Dashed lines with square markers are models whose name says camera-only, solid lines the others; "
                "a model has one colour in every figure of this report. PDF and SVG beside the PNG.",
            )
        )
    rob = Section("Robustness: mRR and mCE")
    rt = _with_weights(robustness_table(runs), weights)
    if rt.rows:
        write_table(rt, tdir, "robustness")
        rob.tables.append(("robustness", rt))
    else:
        rob.notes.append("No robustness figures: the runs hold no clean result or no corruption.")
    blocks = [b for r in runs for m in r.robustness.values() for b in m.values()]
    bases = sorted({b["mCE_baseline"] for b in blocks if "mCE_baseline" in b})
    if bases:
        rob.notes.append(
            f"mCE against the model {', '.join(bases)} of the same run (--mce-baseline)."
        )
    elif not any("mCE" in b for b in blocks):
        rob.notes.append(
            "mCE needs a baseline: pass --mce-baseline MODEL (a model of the run) or run "
            "bevcar.robustness with --baseline SUMMARY.json."
        )
    rings = Section("Distance rings")
    rt_rings = _with_weights(rings_table(runs), weights)
    write_table(rt_rings, tdir, "rings")
    rings.tables.append(("rings", rt_rings))
    cond = Section("Day / rain / night")
    ct = _with_weights(conditions_table(runs), weights)
    write_table(ct, tdir, "conditions")
    cond.tables.append(("conditions", ct))
    sections = [iou, rob, rings, cond]
    qual = Section("Qualitative BEV panels")
    if qualitative:
        # Imported here, not at the top: it is the one module of the report that needs torch
        # (seconds to import), and a report built with --no-qualitative must not pay for it.
        from reports.qualitative import qualitative_panels

        path, note = qualitative_panels(runs[0], fdir / "qualitative_bev.png")
        qual.notes.append(note)
        if path is not None:
            qual.figures.append(
                Figure(
                    path,
                    "GT, baseline (camera-only) and model (camera+radar) BEV, "
                    "and the vehicle error map.",
                )
            )
    else:
        qual.notes.append("qualitative panels skipped (--no-qualitative)")
    sections.append(qual)
    return sections


def _suite_sections(inputs: Inputs, out: Path) -> list[Section]:
    suites = inputs.suites
    tdir, fdir = out / "tables", out / "figures"
    n_eps = sum(len(s.episodes) for s in suites)
    n_fail = sum(not e.ok for s in suites for e in s.episodes)
    cl = Section(
        "Closed loop per perception mode and corruption",
        notes=[
            (
                f"{', '.join(s.path.name for s in suites)}: {n_eps} episodes, {n_fail} failed "
                "(excluded from the metrics)."
            )
        ],
    )
    failed = sorted(
        {
            f"{e.scenario} seed {e.seed}: {e.reason or 'no reason given'}"
            for s in suites
            for e in s.episodes
            if not e.ok
        }
    )
    if failed:
        cl.notes.append(
            "failed episodes: " + "; ".join(failed[:10]) + (" ..." if len(failed) > 10 else "")
        )
    t = closed_loop_table(suites)
    write_table(t, tdir, "closed_loop")
    cl.tables.append(("closed_loop", t))
    corr = Section("Perception metrics vs driving outcomes")
    ct = correlation_table(suites)
    write_table(ct, tdir, "correlation")
    corr.tables.append(("correlation", ct))
    fig = driving_vs_iou(suites, fdir / "driving_vs_iou.png", report_palette(inputs.robustness, suites))
    if fig is not None:
        n_eps = len(episode_outcomes(suites))
        corr.figures.append(
            Figure(
                fig,
                f"Driving score (0-100) against each per-episode IoU (%), one point per episode that ran "
                f"({n_eps}; oracle episodes left out: their IoU is 100 by construction), coloured by row group "
                f"as in the other figures; Spearman rho and n in each title. The black line is the least-squares "
                f"fit, drawn over the IoU range of the data only and only from {MIN_FIT_POINTS} episodes on. "
                "PDF and SVG beside the PNG.",
            )
        )
    else:
        corr.notes.append("no episode has both a driving score and an IoU: no scatter plot")
    return [cl, corr]


def _episode_section(inputs: Inputs, out: Path) -> Section:
    """The strip and GIF of the most telling recorded episode of the reported suite runs."""
    sec = Section("Closed-loop episode")
    rec = pick_episode(recorded_episodes([s.path for s in inputs.suites]))
    if rec is None:
        sec.notes.append(
            "no episode pictures: these suite runs hold no episode snapshots (the suite records the first "
            "episode of each cell since its snapshots were added; rerun the suite to get them)"
        )
        return sec
    sec.notes.append(
        f"Episode {rec.title}, from {rec.path.parent.parent.name}/{rec.path.parent.name}/{rec.path.name}: chosen "
        "among the recorded episodes (the first of each cell) as the most telling one: a collision first, then "
        "phantom braking, then missed obstacles, then any non-oracle episode."
    )
    sec.figures.append(
        Figure(
            write_strip(rec, out / "figures" / "episode_strip.png"),
            "Evenly spaced snapshots (1 s apart when recorded): the front camera as perception saw it (only when "
            "perception renders cameras), the perceived BEV (probability > 0.5; vehicles dark blue, drivable area "
            "grey, forward up) and the true BEV. Under each column: time, speed, the planner's acceleration "
            "(m/s^2) with the term that set it, and what the same planner commands on the true BEV. "
            "PDF and SVG beside the PNG.",
        )
    )
    sec.figures.append(
        Figure(
            write_gif(rec, out / "figures" / "episode.gif"),
            "The same episode, every snapshot, animated (camera | perceived | true).",
        )
    )
    return sec


#: The job that owns a report folder (records.RUN_FILE); records.JOB_OUTPUTS knows its index.html.
REPORT_JOB = "reports"


def build_report(
    run_dirs: Sequence[Path],
    out: Path,
    *,
    qualitative: bool = True,
    episode: bool = True,
    notes: Sequence[str] = (),
    mce_baseline: str | None = None,
) -> Path:
    """Write the whole report for ``run_dirs`` into ``out``; returns the HTML index path.

    ``mce_baseline`` names a model of the robustness runs (e.g. ``tiny-camera-only``) against
    which the other models' mCE is computed.
    """
    inputs = load_inputs([Path(p) for p in run_dirs])
    if mce_baseline is not None:
        found = [add_model_mce(r, mce_baseline) for r in inputs.robustness]
        if not any(found):
            raise UsageError(f"--mce-baseline {mce_baseline!r}: no robustness run holds that model")
    records.check_owner(out, REPORT_JOB)  # never into a run folder (nor another job's)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ReportError(f"--out {out}: cannot create it ({err.strerror})") from None
    records.write_json_atomic(out / records.RUN_FILE, {"job": REPORT_JOB, "runs": [str(p) for p in run_dirs]})
    all_notes = list(notes)
    for warning in inputs.warnings:  # torn record lines: counted out, and said so
        print(f"reports: warning: {warning}", file=sys.stderr)
        all_notes.append(f"warning: {warning}")
    sections: list[Section] = []
    if inputs.robustness:
        sections += _robustness_sections(inputs, out, qualitative)
    else:
        all_notes.append("No robustness run given: open-loop tables are absent.")
    if inputs.suites:
        sections += _suite_sections(inputs, out)
    else:
        all_notes.append(
            "No closed-loop suite given: closed-loop and correlation tables are absent."
        )
    if episode:
        sections.append(_episode_section(inputs, out))
    (out / "index.md").write_text(
        to_index_markdown(TITLE, sections, out, all_notes), encoding="utf-8"
    )
    index = out / "index.html"
    index.write_text(to_index_html(TITLE, sections, all_notes), encoding="utf-8")
    return index
