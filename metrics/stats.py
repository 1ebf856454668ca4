"""Statistics of the report: exact Poisson rate intervals and rank correlations with intervals.

Why these: collisions are rare counts over a known exposure (km), for which the exact (Garwood)
interval is honest even at zero events; the IoU-vs-driving relation need not be linear, so rank
correlations (Spearman, Kendall) are used, with percentile bootstrap intervals from a fixed seed
so that the report is reproducible.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0


def poisson_rate_ci(
    events: float, exposure: float, *, per: float = 1.0, confidence: float = 0.95
) -> tuple[float | None, float | None, float | None]:
    """(rate, low, high) of ``events`` over ``exposure`` scaled by ``per``; exact Garwood bounds.

    None everywhere when the exposure is zero (no rate can be estimated).
    """
    if exposure <= 0:
        return None, None, None
    k = float(events)
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(stats.chi2.ppf(a / 2, 2 * k)) / 2
    hi = float(stats.chi2.ppf(1 - a / 2, 2 * k + 2)) / 2
    scale = per / exposure
    return k * scale, lo * scale, hi * scale


@dataclass(frozen=True)
class Correlation:
    """A rank correlation with its bootstrap interval and p-value (None where undefined)."""

    n: int
    rho: float | None
    low: float | None
    high: float | None
    p: float | None


def _corr(method: str, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # constant input: scipy warns and returns NaN
        if method == "spearman":
            r = stats.spearmanr(x, y)
        else:
            r = stats.kendalltau(x, y)
    return float(r.statistic), float(r.pvalue)


def _spearman_rows(xb: np.ndarray, yb: np.ndarray) -> np.ndarray:
    """Spearman rho of each row pair (B, n): Pearson of average ranks, as scipy computes it."""
    rx = stats.rankdata(xb, axis=1)
    ry = stats.rankdata(yb, axis=1)
    rx -= rx.mean(axis=1, keepdims=True)
    ry -= ry.mean(axis=1, keepdims=True)
    den = np.sqrt((rx * rx).sum(axis=1) * (ry * ry).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (rx * ry).sum(axis=1) / den


def _kendall_rows(xb: np.ndarray, yb: np.ndarray) -> np.ndarray:
    """Kendall tau-b of each row pair (B, n), from pairwise signs (ties handled as tau-b)."""
    b, n = xb.shape
    out = np.empty(b)
    chunk = max(1, 2_000_000 // max(1, n * n))
    for s in range(0, b, chunk):
        xs, ys = xb[s : s + chunk], yb[s : s + chunk]
        sx = np.sign(xs[:, :, None] - xs[:, None, :])
        sy = np.sign(ys[:, :, None] - ys[:, None, :])
        num = (sx * sy).sum(axis=(1, 2))
        den = np.sqrt(np.abs(sx).sum(axis=(1, 2)) * np.abs(sy).sum(axis=(1, 2)))
        with np.errstate(invalid="ignore", divide="ignore"):
            out[s : s + chunk] = num / den
    return out


def rank_correlation(
    x: Sequence[float],
    y: Sequence[float],
    method: str = "spearman",
    *,
    confidence: float = 0.95,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> Correlation:
    """Spearman or Kendall (tau-b) of paired samples with a percentile bootstrap CI (fixed seed).

    Fewer than 3 pairs, or a constant variable, give None (no correlation is defined). Resamples
    in which a variable is constant are dropped; with fewer than half left there is no interval.
    """
    if method not in ("spearman", "kendall"):
        raise ValueError(f"method must be 'spearman' or 'kendall', got {method!r}")
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"x and y must be 1-D of one length, got {xa.shape} and {ya.shape}")
    n = int(xa.size)
    if n < 3 or np.ptp(xa) == 0 or np.ptp(ya) == 0:
        return Correlation(n, None, None, None, None)
    rho, p = _corr(method, xa, ya)
    idx = np.random.default_rng(seed).integers(0, n, (n_resamples, n))
    rows = (_spearman_rows if method == "spearman" else _kendall_rows)(xa[idx], ya[idx])
    boots = rows[np.isfinite(rows)]
    if boots.size < n_resamples // 2:
        lo = hi = None
    else:
        a = (1.0 - confidence) / 2
        lo, hi = (float(v) for v in np.quantile(boots, [a, 1 - a]))
    return Correlation(n, None if math.isnan(rho) else rho, lo, hi, None if math.isnan(p) else p)


def linear_fit(x: Sequence[float], y: Sequence[float]) -> tuple[float, float] | None:
    """(slope, intercept) of the least-squares line, or None with fewer than 2 distinct x."""
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if xa.size < 2 or np.ptp(xa) == 0:
        return None
    slope, intercept = np.polyfit(xa, ya, 1)
    return float(slope), float(intercept)
