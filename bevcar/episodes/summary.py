"""The summary of a suite from its episode records: one row per cell (or per cell and scenario),
paired with the run's oracle cell, written as ``summary.{md,csv,tex,json}`` and, for several
cells, the dose-response, cell correlations and driving-vs-IoU figures.

Why from the records alone: ``--report-only`` and a resumed run rebuild the same tables from
``episodes.jsonl`` without running anything.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from bevcar.episodes.spec import episode_key, jsonable
from metrics.driving import IOU_AGGREGATION, IOU_DATASET_AGGREGATION, aggregate, cell_correlations
from metrics.power import PAIRED_NOTE, TARGET_DS, TARGET_RATIO, against_reference, paired_text
from reports.format import Column, Table, to_csv, to_latex, to_markdown
from reports.tables import PAIRED_COLUMNS, cell_correlation_table, dose_response_table, paired_column, write_table


SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("cell", "cell"),
    ("model", "model"),
    ("ok", "episodes"),
    ("failed", "failed"),
    ("driving_score_txt", "DS [95% CI]"),
    ("route_completion_txt", "RC [95% CI]"),
    ("success_txt", "SR [95% CI]"),
    ("collisions_per_1000km_txt", "coll./1000 km [95% CI]"),
    ("at_fault_per_1000km_txt", "at-fault/1000 km [95% CI]"),
    ("phantom_per_km_txt", "phantom/km [95% CI]"),
    ("missed_per_km_txt", "missed/km [95% CI]"),
    ("distance_km", "km"),
    ("iou_vehicle", "IoU veh"),
    ("iou_vehicle_dataset", "IoU veh (dataset)"),
    ("iou_corridor", "IoU corridor"),
    ("iou_drivable", "IoU drivable"),
    ("iou_map", "IoU map"),
    *PAIRED_COLUMNS,  # against the reference cell (the run's oracle), metrics.power
)
#: (key, decimals, scale) of the "value [low, high]" text columns of the summary.
CI_TEXT: tuple[tuple[str, int, float], ...] = (
    ("driving_score", 1, 1.0), ("route_completion", 1, 1.0), ("success", 1, 100.0),
    ("collisions_per_1000km", 0, 1.0), ("at_fault_per_1000km", 0, 1.0), ("phantom_per_km", 2, 1.0), ("missed_per_km", 2, 1.0),
)


def latest_records(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The last record of every episode (a resumed or re-run episode counts once), in file order."""
    latest: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in recs:
        latest.pop(episode_key(r), None)
        latest[episode_key(r)] = r
    return list(latest.values())


def summarize(records: list[dict[str, Any]], by_scenario: bool = False) -> list[dict[str, Any]]:
    """One row per cell (per (cell, scenario) with ``by_scenario``), oracle first, then cells in the
    order they first appear, scenarios sorted; deterministic.

    Every row also carries its ``paired_*`` comparison (:func:`metrics.power.against_reference`)
    with its **reference cell**: the run's oracle cell (the first oracle row; of the same scenario
    with ``by_scenario``), which drives every (scenario, seed) a cell drives (common random numbers).
    """
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in latest_records(records):
        key = (r["perception"], str(r.get("model", "")), r["corruption"], r["severity"], episode_key(r)[0])
        key += (str(r["scenario"]),) if by_scenario else ()
        groups.setdefault(key, []).append(r)
    first = {k[:5]: i for i, k in reversed(list(enumerate(groups)))}
    rows = []
    order = sorted(groups, key=lambda k: (k[0] != "oracle", first[k[:5]], k[5:]))
    refs: dict[tuple[Any, ...], tuple[Any, ...]] = {}
    for k in order:
        if k[0] == "oracle":
            refs.setdefault(k[5:], k)
    for key in order:
        eps = sorted(groups[key], key=lambda r: (r["scenario"], r["seed"]))
        row = {"cell": key[4], "perception": key[0], "model": key[1], "corruption": key[2], "severity": key[3]}
        if by_scenario:
            row["scenario"] = key[5]
        row.update(aggregate(eps))
        ref = refs.get(key[5:])
        row.update(against_reference(eps, groups[ref] if ref else None, ref[4] if ref else None, is_reference=ref == key))
        rows.append(jsonable(row))
    return rows


def write_by_scenario(records: list[dict[str, Any]], out_dir: Path) -> None:
    """by_scenario.{md,csv,tex}: the summary split per scenario (which scenario a cell fails on)."""
    write_table(dose_response_table(summarize(records, by_scenario=True)), out_dir, "by_scenario")


def ci_text(value: Any, ci: Any, decimals: int, scale: float = 1.0) -> str:
    """``12.3 [10.1, 14.2]`` (empty when the value is missing; ``[-]`` without an interval)."""
    if value is None or not math.isfinite(float(value)):
        return ""
    txt = f"{float(value) * scale:.{decimals}f}"
    if ci is None or len(ci) != 2 or any(c is None or not math.isfinite(float(c)) for c in ci):
        return txt + " [-]"
    return f"{txt} [{float(ci[0]) * scale:.{decimals}f}, {float(ci[1]) * scale:.{decimals}f}]"


def write_summary(rows: list[dict[str, Any]], out_dir: Path) -> str:
    """Write summary.{md,csv,tex,json}; returns the Markdown table."""
    cols = [paired_column(k, h) if k.startswith("paired_") else Column(k, h) for k, h in SUMMARY_COLUMNS]
    caption = (
        "Closed-loop suite summary: DS, RC and SR (%) are per-episode means over ok episodes with 95 % "
        "percentile bootstrap CIs (1000 resamples, seed 0); collisions, at-fault collisions, phantom "
        "braking and missed obstacles are dataset-level rates (summed events over summed km) with exact "
        f"Poisson 95 % CIs. IoU columns: {IOU_AGGREGATION}; 'IoU veh (dataset)': {IOU_DATASET_AGGREGATION}. "
        "Reference cell ('vs'): the run's oracle cell. " + PAIRED_NOTE.format(ds=TARGET_DS, ratio=TARGET_RATIO)
    )
    shown = []
    for r in rows:
        d = dict(r)
        for key, dec, scale in CI_TEXT:
            d[f"{key}_txt"] = ci_text(r.get(key), r.get(f"{key}_ci"), dec, scale)
        d.update(paired_text(r))
        shown.append(d)
    table = Table(cols, shown, caption=caption, label="tab:closed-loop", decimals=2)
    md = to_markdown(table)
    (out_dir / "summary.md").write_text(md + "\n")
    (out_dir / "summary.csv").write_text(to_csv(table))
    (out_dir / "summary.tex").write_text(to_latex(table) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")
    if sum(r["perception"] != "oracle" for r in rows) >= 2:  # several cells: dose-response and correlations
        from reports.figures import driving_vs_iou_cells  # noqa: PLC0415 - matplotlib only when drawing
        write_table(dose_response_table(rows), out_dir, "dose_response")
        corrs = jsonable(cell_correlations(rows))
        (out_dir / "cell_correlations.json").write_text(json.dumps(corrs, indent=1, sort_keys=True) + "\n")
        write_table(cell_correlation_table(corrs), out_dir, "cell_correlations")
        driving_vs_iou_cells(rows, out_dir / "driving_vs_iou.png")
        driving_vs_iou_cells(rows, out_dir / "driving_vs_corridor_iou.png", x_key="iou_corridor")
        driving_vs_iou_cells(rows, out_dir / "driving_vs_drivable_iou.png", x_key="iou_drivable")
    return md


def failed_episodes(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The episodes whose latest record failed (SUMO fault, crash): the suite's exit code is 1."""
    return [r for r in latest_records(recs) if r.get("status") != "ok"]
