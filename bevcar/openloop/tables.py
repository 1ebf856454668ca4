"""The tables of an open-loop summary: ``summary.{json,md,csv,tex}`` and the sanity lines.

Why apart from the summary: the numbers (:mod:`bevcar.openloop.summary`) are what runs compare
and resume into; how they are shown (columns, captions, interval texts) may change on its own.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bevcontract import MAP_CLASSES
from bevcar.models import registry
from bevcar.openloop.config import CLEAN
from metrics.intervals import ci_text, drop_text, flag_text
from reports.format import Column, Table, to_csv, to_latex, to_markdown


def evaluated_text(ev: dict[str, Any], args: dict[str, Any]) -> str:
    """The caption phrase that says what was evaluated."""
    conds = ", ".join(f"{c} {n}" for c, n in ev.get("conditions", {}).items())
    if "scenarios" in ev:
        parts = []
        for name, g in ev["scenarios"].items():
            seeds = ", ".join(str(s) for s in g.get("episode_seeds", []))
            parts.append(f"{Path(name).name} {g['frames']} (episode seeds {seeds})")
        where = "; ".join(parts)
    else:
        where = f"{len(ev.get('scenes', {}))} scenes of {args.get('version')}/{args.get('split')}"
    return f"Evaluated {ev.get('frames', 0)} frames: {where}; conditions {conds}."


def _drop_cell(key: str, clean: Mapping[str, Any], res: Mapping[str, Any], iv: Mapping[str, Any], metric: str) -> str | None:
    """``"9.2 [6.1, 12.0]"``: clean minus this run in IoU points, with its paired interval."""
    if key == CLEAN or clean.get(metric) is None or res.get(metric) is None:
        return None
    return drop_text(clean[metric] - res[metric], (iv.get("drop") or {}).get(metric))


def summary_table(summary: dict[str, Any]) -> Table:
    """One row per (model, run): vehicle IoU, rings, conditions, each map class, mIoU both ways."""
    preset = summary.get("preset") or {}
    labels = {key: label for label, key in preset.get("runs", {}).items()}
    rows = []
    for m, runs in summary["results"].items():
        for key, r in runs.items():
            row: dict[str, Any] = {"model": m, "run": key}
            if labels:
                row[preset.get("benchmark", "benchmark")] = labels.get(key, "clean" if key == CLEAN else "")
            iv = r.get("intervals") or {}
            row.update({"frames": r["n_frames"], "vehicle": r["vehicle_iou"], "veh 95% CI": ci_text(iv.get("vehicle_iou"))})
            clean = runs.get(CLEAN, {})
            # the clean row's drop is n/a; the column sits beside the figure it is the drop of
            row["veh drop [95% CI]"] = _drop_cell(key, clean, r, iv, "vehicle_iou")
            for ring, v in r["vehicle_iou_rings"].items():
                row[f"veh {ring}"] = v
            for cond in ("day", "rain", "night"):
                c = r["conditions"].get(cond)
                row[f"veh {cond}"] = None if c is None else c["vehicle_iou"]
            for cls, v in zip(MAP_CLASSES, r["map_iou"].values() if isinstance(r["map_iou"], dict) else r["map_iou"]):
                row[cls] = v
            row["map mIoU"] = r["map_miou"]
            row["mIoU 95% CI"] = ci_text(iv.get("map_miou"))
            row["mIoU drop [95% CI]"] = _drop_cell(key, clean, r, iv, "map_miou")
            row["map classes"] = r.get("map_n_defined", len(MAP_CLASSES))
            row["map mIoU (official)"] = r["map_miou_official"]
            rows.append(row)
    cols = list(dict.fromkeys(k for row in rows for k in row)) if rows else ["model", "run"]
    models = "; ".join(registry.provenance_line(p) for p in summary.get("weights", {}).values())
    return Table(
        columns=[Column(c, decimals=(0 if c in ("frames", "map classes") else 1)) for c in cols],
        rows=rows,
        caption="BEV IoU (%) clean and under corruptions. map mIoU: mean over the defined classes "
        "(their number in 'map classes'); (official): mean over classes with non-zero IoU, as the "
        "official eval.py. n/a: undefined, never 0: a channel the model does not predict, a class "
        "or ring with no true and no predicted cell in the evaluated frames, or a condition "
        f"with no frames. Intervals: {summary.get('intervals', 'none')}; n/a with fewer than 2 scenes. "
        f"{evaluated_text(summary.get('evaluated', {}), summary.get('args', {}))} Models: {models}.",
        label="tab:robustness",
    )


def sanity_lines(summary: Mapping[str, Any]) -> list[str]:
    """Wrong-way figures (metrics.intervals.severity_flags), one line each."""
    return [flag_text(m, f) for m, flags in (summary.get("sanity") or {}).items() for f in flags]


def write_outputs(summary: dict[str, Any], out: Path) -> Table:
    table = summary_table(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    flags = sanity_lines(summary)
    sanity = "".join(f"\n- {line}" for line in flags)
    (out / "summary.md").write_text(to_markdown(table) + (f"\nSanity flags (a figure that rises with severity beyond its interval):{sanity}\n" if flags else ""))
    (out / "summary.csv").write_text(to_csv(table))
    (out / "summary.tex").write_text(to_latex(table))
    return table

