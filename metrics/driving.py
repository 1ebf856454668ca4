"""Closed-loop driving aggregates over episode records: means, a bootstrap CI, per-km event rates.

Why pure functions over records: the suite summary, the report builder and ad-hoc analyses read
the same ``episodes.jsonl`` records (:mod:`sim.closedloop.recorder` writes one per episode), so
the aggregation must not depend on the simulator. Numpy only.

The IoU keys (``iou_*``) of an episode are per-episode means of per-frame IoU; their mean here is
a **mean over episodes of per-episode means of per-frame IoU**, not a dataset-level IoU
(:class:`metrics.iou.IoUAccumulator`). Tables showing them must say so.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Metrics averaged by :func:`aggregate` (mean over ok episodes, NaN-skipping).
MEAN_KEYS: tuple[str, ...] = (
    "route_completion", "driving_score", "infraction_penalty", "cls", "ep", "success", "collision",
    "collision_at_fault", "min_ttc_s", "comfortable", "iou_vehicle", "iou_vehicle_0-20m",
    "iou_vehicle_20-35m", "iou_vehicle_35-50m", "iou_corridor", "iou_map",
)
#: Event counts turned into rates per km driven by :func:`per_km_rates`.
RATE_KEYS: tuple[str, ...] = ("phantom_events", "missed_events", "perception_collisions", "collision")
#: Caption fragment for tables of the IoU means above.
IOU_AGGREGATION = "IoU: mean over episodes of per-episode means of per-frame IoU (official thresholds)"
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


def aggregate(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Means (and the DS bootstrap CI) plus per-km event rates over the ok episodes of one condition."""
    ok = [r for r in records if r.get("status") == "ok"]
    out: dict[str, Any] = {"episodes": len(records), "ok": len(ok), "failed": len(records) - len(ok)}
    if not ok:
        return out
    for k in MEAN_KEYS:
        a = np.array([np.nan if r.get(k) is None else r.get(k) for r in ok], dtype=np.float64)
        out[k] = float(np.nanmean(a)) if np.isfinite(a).any() else math.nan
    out["driving_score_ci"] = bootstrap_ci(np.array([r["driving_score"] for r in ok], dtype=np.float64))
    out["distance_km"] = float(sum(r.get("distance_km", 0.0) for r in ok))
    out.update(per_km_rates(ok))
    return out
