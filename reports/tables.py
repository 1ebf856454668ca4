"""The report's tables as :class:`reports.format.Table` (rendered to Markdown, CSV, LaTeX there).

Every builder returns rows in a fixed order (model, then clean first, then corruption and
severity) so the same inputs always give the same text, which the golden tests rely on.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bevcontract import CONDITIONS, MAP_CLASSES
from metrics.intervals import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, INTERVAL_NOTE, ci_text, drop_text
from metrics.iou import RING_NAMES
from reports.format import Column, Table, to_csv, to_latex, to_markdown
from reports.loaders import CLEAN, Episode, RobustnessRun, Suite, run_key_order, split_run_key
from metrics.power import PAIRED_NOTE, TARGET_DS, TARGET_RATIO, compare, paired_text
from metrics.stats import poisson_rate_ci, rank_correlation

#: Perception metrics of closed-loop episodes, correlated against the driving outcomes.
PERCEPTION_METRICS: tuple[tuple[str, str], ...] = (
    ("iou_global", "global IoU"),
    ("iou_ring", "ring IoU (0-20 m)"),
    ("iou_corridor", "corridor IoU"),
    ("iou_map", "map IoU"),
)
#: Driving outcomes of the correlation table.
OUTCOMES: tuple[tuple[str, str], ...] = (
    ("driving_score", "driving score"),
    ("success", "success"),
    ("collisions_per_km", "collisions / km"),
    ("phantom_per_km", "phantom braking / km"),
    ("missed_per_km", "missed obstacles / km"),
)


def labelled_models(runs: Sequence[RobustnessRun]) -> list[tuple[str, RobustnessRun, str]]:
    """(label, run, model) per model; the label names the run dir when runs share a model."""
    counts: dict[str, int] = {}
    for r in runs:
        for m in r.models:
            counts[m] = counts.get(m, 0) + 1
    out = []
    for r in runs:
        for m in sorted(r.models):
            out.append((m if counts[m] == 1 else f"{r.path.name}/{m}", r, m))
    return out


def _runs_of(run: RobustnessRun, model: str) -> list[tuple[str, dict[str, Any]]]:
    res = run.results[model]
    return [(k, res[k]) for k in sorted(res, key=run_key_order)]


def _drop(run: RobustnessRun, model: str, key: str, r: Mapping[str, Any], metric: str) -> str | None:
    """Clean minus this run in IoU points with its paired interval (None for clean or undefined)."""
    clean = run.results.get(model, {}).get(CLEAN, {})
    if key == CLEAN or clean.get(metric) is None or r.get(metric) is None:
        return None
    return drop_text(clean[metric] - r[metric], ((r.get("intervals") or {}).get("drop") or {}).get(metric))


def iou_table(runs: Sequence[RobustnessRun]) -> Table:
    """IoU per model x corruption x severity: vehicle, each map class, map mIoU (ours, official)."""
    rows = []
    for label, run, model in labelled_models(runs):
        for key, r in _runs_of(run, model):
            name, sev = split_run_key(key)
            row: dict[str, Any] = {
                "model": label,
                "corruption": name,
                "severity": None if name == CLEAN else sev,
                "frames": r.get("n_frames"),
                "vehicle": r.get("vehicle_iou"),
                "vehicle_ci": ci_text((r.get("intervals") or {}).get("vehicle_iou")),
                "vehicle_drop": _drop(run, model, key, r, "vehicle_iou"),
            }
            per_class = r.get("map_iou") or {}
            if not isinstance(per_class, dict):
                per_class = dict(zip(MAP_CLASSES, per_class, strict=False))
            for cls in MAP_CLASSES:
                row[cls] = per_class.get(cls)
            row["map_miou"] = r.get("map_miou")
            row["map_miou_ci"] = ci_text((r.get("intervals") or {}).get("map_miou"))
            row["map_miou_drop"] = _drop(run, model, key, r, "map_miou")
            row["map_miou_official"] = r.get("map_miou_official")
            rows.append(row)
    cols = [Column("model"), Column("corruption"), Column("severity", "sev"), Column("frames")]
    cols += [Column("vehicle", decimals=1), Column("vehicle_ci", "veh 95% CI"), Column("vehicle_drop", "veh drop [95% CI]")]
    cols += [Column(c, decimals=1) for c in MAP_CLASSES]
    cols += [
        Column("map_miou", "map mIoU", decimals=1),
        Column("map_miou_ci", "mIoU 95% CI"),
        Column("map_miou_drop", "mIoU drop [95% CI]"),
        Column("map_miou_official", "mIoU (official)", decimals=1),
    ]
    return Table(
        cols,
        rows,
        caption="BEV IoU (%) clean and per corruption x severity. "
        "map mIoU: mean over the defined classes (n/a, never 0: a class the model does not predict, "
        "or with no true and no predicted cell in the evaluated frames); "
        "mIoU (official): mean over classes with non-zero IoU. "
        f"Intervals: {INTERVAL_NOTE.format(n=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED)}; drops are clean minus "
        "corrupted in IoU points; n/a where fewer than 2 scenes carry the figure.",
        label="tab:iou",
    )


def robustness_table(runs: Sequence[RobustnessRun]) -> Table:
    """mRR, mCE (when the run had a baseline) and the mean relative drop per corruption."""
    corruptions = sorted({c for r in runs for c in r.corruptions})
    rows = []
    for label, run, model in labelled_models(runs):
        block = run.robustness.get(model, {})
        for metric, title in (("vehicle_iou", "vehicle IoU"), ("map_miou", "map mIoU")):
            b = block.get(metric)
            if not b:
                continue
            row: dict[str, Any] = {
                "model": label,
                "metric": title,
                "clean": b["clean"],
                "mRR": b["mRR"],
                "mRR_ci": ci_text(b.get("mRR_ci")),
                "mCE": b.get("mCE"),
                "mCE_ci": ci_text(b.get("mCE_ci")),
            }
            for c in corruptions:
                row[f"drop_{c}"] = b["mean_relative_drop"].get(c)
            rows.append(row)
    cols = [
        Column("model"),
        Column("metric"),
        Column("clean", decimals=1),
        Column("mRR", decimals=1),
        Column("mRR_ci", "mRR 95% CI"),
    ]
    cols += [Column("mCE", decimals=1), Column("mCE_ci", "mCE 95% CI")] + [
        Column(f"drop_{c}", f"drop {c} (%)", decimals=1) for c in corruptions
    ]
    return Table(
        cols,
        rows,
        caption="Robustness: clean IoU (%), "
        "mRR (%) = mean over corruptions and severities of corrupted / clean, "
        "mCE (%) against the run's baseline, and mean relative drop (%) per corruption. "
        "Intervals: 95 % scene bootstrap; the mCE's draws the same scenes for both models "
        "(n/a without a baseline or when the two did not see the same frames).",
        label="tab:robustness",
    )


def rings_table(runs: Sequence[RobustnessRun]) -> Table:
    """Vehicle IoU per distance ring (Chebyshev squares around the reference camera)."""
    rows = []
    for label, run, model in labelled_models(runs):
        for key, r in _runs_of(run, model):
            rings = r.get("vehicle_iou_rings") or {}
            rows.append(
                {"model": label, "run": key, **{ring: rings.get(ring) for ring in RING_NAMES}}
            )
    cols = [Column("model"), Column("run")] + [Column(ring, decimals=1) for ring in RING_NAMES]
    return Table(cols, rows, caption="Vehicle IoU (%) per distance ring.", label="tab:rings")


def conditions_table(runs: Sequence[RobustnessRun]) -> Table:
    """Vehicle IoU and map mIoU split by scene condition (day / rain / night)."""
    rows = []
    for label, run, model in labelled_models(runs):
        for key, r in _runs_of(run, model):
            row: dict[str, Any] = {"model": label, "run": key}
            conds = r.get("conditions") or {}
            for c in CONDITIONS:
                block = conds.get(c) or {}
                row[f"veh_{c}"] = block.get("vehicle_iou")
                row[f"map_{c}"] = block.get("map_miou")
                row[f"n_{c}"] = block.get("n_frames")
            rows.append(row)
    cols = [Column("model"), Column("run")]
    cols += [Column(f"n_{c}", f"frames {c}", align="r") for c in CONDITIONS]
    cols += [Column(f"veh_{c}", f"vehicle {c}", decimals=1, align="r") for c in CONDITIONS]
    cols += [Column(f"map_{c}", f"mIoU {c}", decimals=1, align="r") for c in CONDITIONS]
    return Table(
        cols,
        rows,
        caption="IoU (%) by scene condition; n/a where the run held no frame of that condition (undefined, not 0).",
        label="tab:conditions",
    )


# ----------------------------------------------------------------------------- closed loop

#: Paired columns against the reference cell (``paired_*`` fields of metrics.power), with their titles.
PAIRED_COLUMNS: tuple[tuple[str, str], ...] = (
    ("paired_reference_txt", "vs"),
    ("paired_n", "pairs"),
    ("paired_ds_diff_txt", "DS diff [95% CI]"),
    ("paired_ds_n_needed", "pairs for DS diff"),
    ("paired_ds_n_needed_target", f"pairs for {TARGET_DS:g} DS"),
    ("paired_collision_ratio_txt", "coll. ratio [95% CI]"),
    ("paired_collision_n_needed", "episodes for coll. ratio"),
    ("paired_collision_n_needed_target", f"episodes for ratio {TARGET_RATIO:g}"),
)


def paired_column(key: str, title: str) -> Column:
    """A paired column; the counts right-aligned even when every row is n/a."""
    return Column(key, title, align=None if key.endswith("_txt") else "r")


def _mean_std(values: list[float]) -> tuple[float, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else float("nan")


def _present(eps: list[Episode], key: str) -> list[float]:
    return [v for e in eps if (v := e.values.get(key)) is not None]


def closed_loop_groups(suites: Sequence[Suite]) -> dict[tuple[str, str], list[Episode]]:
    """Episodes of all suites grouped by (perception mode, condition), in report order."""
    groups: dict[tuple[str, str], list[Episode]] = {}
    for s in suites:
        for e in s.episodes:
            groups.setdefault((e.group, e.condition), []).append(e)
    return {k: groups[k] for k in sorted(groups, key=lambda g: (g[0], run_key_order(g[1])))}


def _pair_record(e: Episode) -> dict[str, Any]:
    """An episode in the record keys :func:`metrics.power.compare` reads."""
    v = e.values
    return {"scenario": e.scenario, "seed": e.seed, "status": "ok" if e.ok else "failed",
            "driving_score": v.get("driving_score"), "collision": v.get("collisions"), "distance_km": v.get("km")}


def _reference_group(groups: Mapping[tuple[str, str], list[Episode]], cond: str) -> tuple[str, str] | None:
    """The reference row of a closed-loop row: the oracle row of its condition, else the clean oracle row."""
    oracle = [k for k, eps in groups.items() if eps and eps[0].perception == "oracle"]
    return next((k for k in oracle if k[1] == cond), next((k for k in oracle if k[1] == CLEAN), None))


def closed_loop_table(suites: Sequence[Suite]) -> Table:
    """Driving metrics per perception mode x corruption; failed episodes counted, not averaged;
    paired columns against the row's oracle reference (:func:`_reference_group`)."""
    rows = []
    full = _full_route(e for s in suites for e in s.episodes if e.ok)
    groups = closed_loop_groups(suites)
    for (group, cond), eps in groups.items():
        ok = [e for e in eps if e.ok]
        km = sum(_present(ok, "km"))
        coll = sum(_present(ok, "collisions"))
        rate, lo, hi = poisson_rate_ci(coll, km, per=1000.0)
        ttc = _present(ok, "min_ttc_s")
        succ = [v for e in ok if (v := _success(e, full)) is not None]
        rows.append(
            {
                "perception": group,
                "condition": cond,
                "episodes": len(eps),
                "failed": len(eps) - len(ok),
                "driving_score": _mean_std(_present(ok, "driving_score")),
                "route_completion": _mean_std(_present(ok, "route_completion")),
                "success": 100.0 * sum(succ) / len(succ) if succ else None,
                "km": km,
                "collisions": int(coll),
                "coll_per_1000km": rate,
                "coll_lo": lo,
                "coll_hi": hi,
                "phantom_per_km": sum(_present(ok, "phantom_braking")) / km if km > 0 else None,
                "missed_per_km": sum(_present(ok, "missed_obstacles")) / km if km > 0 else None,
                "min_ttc": min(ttc) if ttc else None,
                "mean_min_ttc": float(np.mean(ttc)) if ttc else None,
            }
        )
        ref = _reference_group(groups, cond)
        if ref is None or ref == (group, cond):
            paired: dict[str, Any] = {"paired_role": "reference" if ref else "no reference"}
        else:
            paired = {"paired_role": "compared", "paired_reference": " ".join(ref),
                      **compare([_pair_record(e) for e in eps], [_pair_record(e) for e in groups[ref]])}
        rows[-1].update({**paired, **paired_text(paired)})
    cols = [
        Column("perception"),
        Column("condition"),
        Column("episodes"),
        Column("failed"),
        Column("driving_score", "driving score", decimals=1, best="max"),
        Column("route_completion", "route completion", decimals=1),
        Column("success", "success (%)", decimals=0),
        Column("km", decimals=2),
        Column("collisions"),
        Column("coll_per_1000km", "coll. / 1000 km", decimals=1, best="min"),
        Column("coll_lo", "95% CI low", decimals=1),
        Column("coll_hi", "95% CI high", decimals=1),
        Column("phantom_per_km", "phantom brakes / km", decimals=2),
        Column("missed_per_km", "missed obstacles / km", decimals=2),
        Column("min_ttc", "min TTC (s)", decimals=2),
        Column("mean_min_ttc", "mean min TTC (s)", decimals=2),
        *[paired_column(k, t) for k, t in PAIRED_COLUMNS],
    ]
    return Table(
        cols,
        rows,
        caption="Closed loop per perception mode and corruption "
        "(mean and std over the episodes that ran, i.e. did not fail, whatever their driving outcome). "
        "Success: the suite's flag, else no collision and >= 95% of the route. "
        "Collisions per 1000 km with exact Poisson (Garwood) 95% intervals; "
        "min TTC: lowest over episodes. Reference row ('vs'): the oracle row of the same condition, "
        "else the clean oracle row. " + PAIRED_NOTE.format(ds=TARGET_DS, ratio=TARGET_RATIO),
        label="tab:closed_loop",
    )


def _full_route(eps: Iterable[Episode]) -> float:
    """100 when route completion is given in percent (as sim.closedloop.recorder does), else 1."""
    rcs = _present(list(eps), "route_completion")
    return 100.0 if rcs and max(rcs) > 1.5 else 1.0


def _success(e: Episode, full: float) -> float | None:
    if e.values.get("success") is not None:
        return e.values["success"]
    coll, rc = e.values.get("collisions"), e.values.get("route_completion")
    if coll is None or rc is None:
        return None
    return float(coll == 0 and rc >= 0.95 * full)


def episode_outcomes(suites: Sequence[Suite]) -> list[dict[str, Any]]:
    """Per non-oracle episode that ran (did not fail): perception metrics and driving outcomes.

    Oracle episodes are left out: their IoU is 100 by construction and says nothing about how
    perception quality relates to driving.

    Success, when the suite does not report it, is "no collision and >= 95% of the route".
    """
    eps = [e for s in suites for e in s.episodes if e.ok and e.perception != "oracle"]
    full = _full_route(eps)
    out = []
    for e in eps:
        km = e.values.get("km")
        row: dict[str, Any] = {k: e.values.get(k) for k, _ in PERCEPTION_METRICS}
        row["group"] = e.group
        row["driving_score"] = e.values.get("driving_score")
        row["success"] = _success(e, full)
        for key, src in (
            ("collisions_per_km", "collisions"),
            ("phantom_per_km", "phantom_braking"),
            ("missed_per_km", "missed_obstacles"),
        ):
            v = e.values.get(src)
            row[key] = v / km if v is not None and km else None
        out.append(row)
    return out


def correlation_table(suites: Sequence[Suite]) -> Table:
    """Spearman and Kendall of each perception metric against each driving outcome, with CIs."""
    data = episode_outcomes(suites)
    rows = []
    present = [(k, t) for k, t in PERCEPTION_METRICS if any(d[k] is not None for d in data)]
    for pkey, ptitle in present:
        for okey, otitle in OUTCOMES:
            pairs = [
                (d[pkey], d[okey]) for d in data if d[pkey] is not None and d[okey] is not None
            ]
            x = [p[0] for p in pairs]
            y = [p[1] for p in pairs]
            sp = rank_correlation(x, y, "spearman")
            kt = rank_correlation(x, y, "kendall")
            rows.append(
                {
                    "metric": ptitle,
                    "outcome": otitle,
                    "n": len(pairs),
                    "spearman": sp.rho,
                    "sp_lo": sp.low,
                    "sp_hi": sp.high,
                    "sp_p": sp.p,
                    "kendall": kt.rho,
                    "kt_lo": kt.low,
                    "kt_hi": kt.high,
                    "kt_p": kt.p,
                }
            )
    cols = [
        Column("metric", "perception metric"),
        Column("outcome"),
        Column("n"),
        Column("spearman", "Spearman rho", decimals=3),
        Column("sp_lo", "rho CI low", decimals=3),
        Column("sp_hi", "rho CI high", decimals=3),
        Column("sp_p", "rho p", decimals=3),
        Column("kendall", "Kendall tau", decimals=3),
        Column("kt_lo", "tau CI low", decimals=3),
        Column("kt_hi", "tau CI high", decimals=3),
        Column("kt_p", "tau p", decimals=3),
    ]
    return Table(
        cols,
        rows,
        caption="Rank correlation of per-episode perception IoU with driving outcomes "
        "over all non-oracle episodes that ran (did not fail), whatever their outcome"
        "; 95% percentile bootstrap intervals (1000 resamples, seed 0). '-': undefined "
        "(fewer than 3 episodes or a constant variable).",
        label="tab:correlation",
    )


# ----------------------------------------------------------------------------- sweeps (per cell)

#: Open-loop metrics of a sweep cell (x of the cross-cell correlations), with their titles.
CELL_OPEN_LOOP: tuple[tuple[str, str], ...] = (
    ("iou_vehicle", "vehicle IoU"),
    ("iou_vehicle_0-20m", "vehicle IoU 0-20 m"),
    ("iou_vehicle_20-35m", "vehicle IoU 20-35 m"),
    ("iou_vehicle_35-50m", "vehicle IoU 35-50 m"),
    ("iou_corridor", "corridor IoU"),
    ("iou_drivable", "drivable IoU"),
    ("iou_map", "map mIoU"),
)
#: Driving metrics of a sweep cell (y), with their titles.
CELL_DRIVING: tuple[tuple[str, str], ...] = (
    ("driving_score", "DS"),
    ("route_completion", "RC"),
    ("success", "success"),
    ("collisions_per_1000km", "collisions / 1000 km"),
    ("at_fault_per_1000km", "at-fault collisions / 1000 km"),
    ("phantom_per_km", "phantom braking / km"),
    ("missed_per_km", "missed obstacles / km"),
)
_CELL_IOU_CAPTION = (
    "IoU columns: mean over episodes of per-episode means of per-frame IoU (official thresholds, "
    "metrics.iou.frame_iou); 'veh (dataset)': dataset-level vehicle IoU over the cell's scored frames "
    "(summed intersections / unions, metrics.iou rules)."
)


def _ci_cell(row: Any, key: str, decimals: int, scale: float = 1.0) -> str:
    v = row.get(key)
    if v is None or not np.isfinite(float(v)):
        return ""
    ci = row.get(f"{key}_ci")
    txt = f"{float(v) * scale:.{decimals}f}"
    if not ci or any(c is None or not np.isfinite(float(c)) for c in ci):
        return txt
    return f"{txt} [{float(ci[0]) * scale:.{decimals}f}, {float(ci[1]) * scale:.{decimals}f}]"


def dose_response_table(rows: Sequence[Any]) -> Table:
    """One row per sweep cell (``metrics.driving.aggregate`` rows): driving with CIs next to IoU."""
    out = []
    for r in rows:
        out.append(
            {
                "cell": r.get("cell") or r.get("model"),
                "scenario": r.get("scenario"),
                "episodes": r.get("ok"),
                "km": r.get("distance_km"),
                "ds": _ci_cell(r, "driving_score", 1),
                "rc": _ci_cell(r, "route_completion", 1),
                "sr": _ci_cell(r, "success", 1, 100.0),
                "coll": _ci_cell(r, "collisions_per_1000km", 0),
                "fault": _ci_cell(r, "at_fault_per_1000km", 0),
                "phantom": _ci_cell(r, "phantom_per_km", 2),
                "missed": _ci_cell(r, "missed_per_km", 2),
                **{k: r.get(k) for k, _ in CELL_OPEN_LOOP},
                "iou_vehicle_dataset": r.get("iou_vehicle_dataset"),
                **{k: r.get(k) for k, _ in PAIRED_COLUMNS if not k.endswith("_txt")},
                **paired_text(r),
            }
        )
    per_scenario = any(r.get("scenario") is not None for r in rows)
    cols = [
        Column("cell"), *([Column("scenario")] if per_scenario else []), Column("episodes"), Column("km", decimals=1),
        Column("ds", "DS [95% CI]"), Column("rc", "RC [95% CI]"), Column("sr", "success % [95% CI]"),
        Column("coll", "coll./1000 km [95% CI]"), Column("fault", "at-fault/1000 km [95% CI]"),
        Column("phantom", "phantom/km [95% CI]"), Column("missed", "missed/km [95% CI]"),
        *[Column(k, t.replace("vehicle IoU", "veh").replace(" IoU", ""), decimals=1) for k, t in CELL_OPEN_LOOP],
        Column("iou_vehicle_dataset", "veh (dataset)", decimals=1),
        *[paired_column(k, t) for k, t in PAIRED_COLUMNS],
    ]
    return Table(
        cols,
        out,
        caption=("Per cell and scenario" if per_scenario else "Dose-response per sweep cell")
        + " over ok episodes. DS, RC and success: per-episode means with 95 % "
        "percentile bootstrap CIs (1000 resamples, seed 0). Collisions, at-fault collisions, phantom braking and "
        "missed obstacles: dataset-level rates (summed events over summed km) with exact Poisson (Garwood) 95 % "
        "CIs. " + _CELL_IOU_CAPTION + " Reference cell ('vs'): the run's oracle cell"
        + (" of the same scenario. " if per_scenario else ". ") + PAIRED_NOTE.format(ds=TARGET_DS, ratio=TARGET_RATIO),
        label="tab:by_scenario" if per_scenario else "tab:dose_response",
    )


def cell_correlation_table(corrs: Sequence[Any]) -> Table:
    """Spearman and Kendall across cells (``metrics.driving.cell_correlations`` rows)."""
    titles = dict(CELL_OPEN_LOOP) | dict(CELL_DRIVING)

    def ci(c: Any) -> str:
        lo, hi = c if c else (None, None)
        return "" if lo is None or hi is None else f"[{lo:.2f}, {hi:.2f}]"

    out = [
        {
            "open_loop": titles.get(c["open_loop"], c["open_loop"]),
            "driving": titles.get(c["driving"], c["driving"]),
            "cells": c["cells"],
            "spearman": c["spearman"],
            "sp_ci": ci(c.get("spearman_ci")),
            "kendall": c["kendall"],
            "kt_ci": ci(c.get("kendall_ci")),
            "kt_p": c.get("kendall_p"),
        }
        for c in corrs
    ]
    cols = [
        Column("open_loop", "open-loop metric"), Column("driving", "driving metric"), Column("cells"),
        Column("spearman", "Spearman rho", decimals=2), Column("sp_ci", "rho 95% CI"),
        Column("kendall", "Kendall tau-b", decimals=2), Column("kt_ci", "tau 95% CI"), Column("kt_p", "tau p", decimals=3),
    ]
    return Table(
        cols,
        out,
        caption="Which open-loop metric predicts driving: rank correlations across sweep cells (one point per "
        "non-oracle cell: its mean IoU against its driving metric; the oracle is left out, its IoU is 100 by "
        "construction). 95 % percentile bootstrap over cells (1000 resamples, seed 0); '-': undefined. "
        + _CELL_IOU_CAPTION,
        label="tab:cell_correlation",
    )


# ----------------------------------------------------------------------------- writing


def write_table(table: Table, out_dir: Path, name: str) -> dict[str, Path]:
    """Write ``name``.md/.csv/.tex into ``out_dir``; returns the paths by format."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for ext, fn in ((".md", to_markdown), (".csv", to_csv), (".tex", to_latex)):
        p = out_dir / f"{name}{ext}"
        p.write_text(fn(table), encoding="utf-8")
        paths[ext[1:]] = p
    return paths
