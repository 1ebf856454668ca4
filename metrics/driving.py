"""Closed-loop driving aggregates over episode records: means with bootstrap CIs, per-km rates
with exact Poisson CIs, dataset-level IoU of the shadow recorder, and cross-cell correlations.

Why pure functions over records: the suite summary, the report builder and ad-hoc analyses read
the same ``episodes.jsonl`` records (:mod:`sim.closedloop.recorder` writes one per episode), so
the aggregation must not depend on the simulator. Numpy (and scipy through :mod:`metrics.stats`).

Two IoU aggregations appear, and every table names the one it shows:

* the ``iou_*`` keys of an episode are per-episode means of per-frame IoU; their mean here is a
  **mean over episodes of per-episode means of per-frame IoU** (``IOU_AGGREGATION``);
* ``iou_vehicle_dataset`` / ``iou_corridor_dataset`` are **dataset-level** over the cell: the
  summed intersection and union cells of every scored frame, one ratio, with the official epsilon
  of :data:`metrics.iou.VEHICLE_EPS` (``IOU_DATASET_AGGREGATION``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metrics.iou import VEHICLE_EPS
from metrics.stats import poisson_rate_ci, rank_correlation

#: Metrics averaged by :func:`aggregate` (mean over ok episodes, NaN-skipping).
MEAN_KEYS: tuple[str, ...] = (
    "route_completion", "driving_score", "infraction_penalty", "cls", "ep", "success", "collision",
    "collision_at_fault", "min_ttc_s", "comfortable", "iou_vehicle", "iou_vehicle_0-20m",
    "iou_vehicle_20-35m", "iou_vehicle_35-50m", "iou_corridor", "iou_drivable", "iou_map",
)
#: Means that also get a 95 % percentile bootstrap interval (``<key>_ci``).
CI_MEAN_KEYS: tuple[str, ...] = ("driving_score", "route_completion", "success", "collision")
#: Event counts turned into rates per km driven by :func:`per_km_rates`.
RATE_KEYS: tuple[str, ...] = ("phantom_events", "missed_events", "perception_collisions", "collision", "collision_at_fault")
#: Rates with exact Poisson (Garwood) 95 % intervals: (record key, output key, per km).
POISSON_RATES: tuple[tuple[str, str, float], ...] = (
    ("collision", "collisions_per_1000km", 1000.0),
    ("collision_at_fault", "at_fault_per_1000km", 1000.0),
    ("phantom_events", "phantom_per_km", 1.0),
    ("missed_events", "missed_per_km", 1.0),
)
#: Open-loop metrics of a cell (x of the correlations) and driving metrics (y).
OPEN_LOOP_KEYS: tuple[str, ...] = (
    "iou_vehicle", "iou_vehicle_0-20m", "iou_vehicle_20-35m", "iou_vehicle_35-50m", "iou_corridor",
    "iou_drivable", "iou_map",
)
DRIVING_KEYS: tuple[str, ...] = (
    "driving_score", "route_completion", "success", "collisions_per_1000km", "at_fault_per_1000km",
    "phantom_per_km", "missed_per_km",
)
#: Caption fragments for tables of the IoU figures above.
IOU_AGGREGATION = "IoU: mean over episodes of per-episode means of per-frame IoU (official thresholds, metrics.iou.frame_iou)"
IOU_DATASET_AGGREGATION = "dataset-level IoU over the cell's scored frames (summed I / U, official thresholds and epsilon, metrics.iou)"
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0


def bootstrap_ci(
    values: NDArray[np.floating] | Sequence[float], n_boot: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float]:
    """95 % percentile bootstrap CI of the mean (seeded, NaN values dropped; NaN if < 2 values)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) < 2:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = v[rng.integers(len(v), size=(n_boot, len(v)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def per_km_rates(records: Sequence[Mapping[str, Any]], keys: Sequence[str] = RATE_KEYS) -> dict[str, float]:
    """``<key>_per_km``: summed events over summed ``distance_km`` (NaN when nothing was driven)."""
    km = float(sum(r.get("distance_km", 0.0) or 0.0 for r in records))
    return {f"{k}_per_km": float(sum(r.get(k, 0) or 0 for r in records) / km) if km > 0 else math.nan for k in keys}


def poisson_rates(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Event rates over the driven distance with exact 95 % intervals (``<name>``, ``<name>_ci``).

    Why Poisson over the exposure: collisions are rare counts over km, and the Garwood interval
    stays honest at zero events, where a bootstrap of a mean of zeros collapses to [0, 0].
    """
    km = float(sum(r.get("distance_km", 0.0) or 0.0 for r in records))
    out: dict[str, Any] = {}
    for key, name, per in POISSON_RATES:
        k = float(sum(r.get(key, 0) or 0 for r in records))
        rate, lo, hi = poisson_rate_ci(k, km, per=per)
        out[f"{name}_events"] = int(k)
        out[name] = math.nan if rate is None else rate
        out[f"{name}_ci"] = (math.nan, math.nan) if lo is None else (lo, hi)
    return out


def dataset_iou(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Dataset-level vehicle and corridor IoU (%) over the episodes' summed scored-frame counts."""
    out = {}
    for name in ("vehicle", "corridor"):
        i = sum(float(r.get(f"iou_{name}_i") or 0) for r in records)
        u = sum(float(r.get(f"iou_{name}_u") or 0) for r in records)
        have = any(r.get(f"iou_{name}_u") is not None for r in records)
        out[f"iou_{name}_dataset"] = 100.0 * i / (u + VEHICLE_EPS) if have and u > 0 else math.nan
    return out


def aggregate(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Means (with bootstrap CIs), Poisson rates and dataset IoU over the ok episodes of one cell."""
    ok = [r for r in records if r.get("status") == "ok"]
    out: dict[str, Any] = {"episodes": len(records), "ok": len(ok), "failed": len(records) - len(ok)}
    if not ok:
        return out
    for k in MEAN_KEYS:
        a = np.array([np.nan if r.get(k) is None else r.get(k) for r in ok], dtype=np.float64)
        out[k] = float(np.nanmean(a)) if np.isfinite(a).any() else math.nan
    for k in CI_MEAN_KEYS:
        out[f"{k}_ci"] = bootstrap_ci(np.array([np.nan if r.get(k) is None else r.get(k) for r in ok], dtype=np.float64))
    out["distance_km"] = float(sum(r.get("distance_km", 0.0) for r in ok))
    out.update(per_km_rates(ok))
    out.update(poisson_rates(ok))
    if not all(r.get("perception") == "oracle" for r in ok):
        out.update(dataset_iou(ok))
    return out


def cell_correlations(
    rows: Sequence[Mapping[str, Any]],
    x_keys: Sequence[str] = OPEN_LOOP_KEYS,
    y_keys: Sequence[str] = DRIVING_KEYS,
    *,
    min_episodes: int = 1,
) -> list[dict[str, Any]]:
    """Spearman and Kendall (tau-b) of each open-loop metric against each driving metric across cells.

    ``rows`` are :func:`aggregate` rows (one per cell). Oracle cells are left out: their IoU is
    100 by construction, not measured. Intervals are 95 % percentile bootstraps over cells
    (1000 resamples, seed 0, :func:`metrics.stats.rank_correlation`).
    """
    cells = [r for r in rows if r.get("perception") != "oracle" and (r.get("ok") or 0) >= min_episodes]
    out = []
    for xk in x_keys:
        for yk in y_keys:
            pairs = [(r.get(xk), r.get(yk)) for r in cells]
            pairs = [(float(x), float(y)) for x, y in pairs if _finite(x) and _finite(y)]
            row: dict[str, Any] = {"open_loop": xk, "driving": yk, "cells": len(pairs)}
            for method in ("spearman", "kendall"):
                c = rank_correlation([p[0] for p in pairs], [p[1] for p in pairs], method)
                row[method] = c.rho
                row[f"{method}_ci"] = (c.low, c.high)
                row[f"{method}_p"] = c.p
            out.append(row)
    return out


def _finite(v: Any) -> bool:
    return v is not None and isinstance(v, int | float) and math.isfinite(float(v))
