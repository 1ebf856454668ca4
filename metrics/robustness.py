"""Robustness over a corruption suite: CE / mCE, relative CE, RR / mRR, relative drop, RRA / mRRA,
mPC / rPC and the fusion gain (formulas in ``docs/corruptions.md``, "Robustness metrics").

Inputs are plain ``{corruption: {severity: score}}`` mappings of scores in percent (an IoU as
:class:`metrics.iou.IoUAccumulator` reports it), so results loaded from JSON work directly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

# --- robustness over a corruption suite -----------------------------------------------------------

Severity = int | str
SuiteScores = Mapping[str, Mapping[Any, float]]


def _severity_key(s: Any, where: str) -> Severity:
    """Severity keys are ints; int-like strings (JSON round trips) become ints."""
    if isinstance(s, bool):
        raise ValueError(f"{where}: severity must be an int or a string label, got {s!r}")
    if isinstance(s, (int, np.integer)):
        return int(s)
    if isinstance(s, str):
        t = s.strip()
        return int(t) if t.lstrip("+-").isdigit() else t
    raise ValueError(f"{where}: severity must be an int or a string label, got {s!r}")


def _score(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: score must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{where}: score must be finite, got {f}")
    return f


def _suite(scores: SuiteScores, what: str) -> dict[str, dict[Severity, float]]:
    """Validate ``{corruption: {severity: score}}`` and normalise the severity keys."""
    if not isinstance(scores, Mapping) or not scores:
        raise ValueError(
            f"{what}: expected a non-empty mapping {{corruption: {{severity: score}}}}"
        )
    out: dict[str, dict[Severity, float]] = {}
    for c, sev in scores.items():
        if not isinstance(c, str):
            raise ValueError(f"{what}: corruption names must be strings, got {c!r}")
        if not isinstance(sev, Mapping) or not sev:
            raise ValueError(
                f"{what}[{c!r}]: expected a non-empty mapping {{severity: score}}, got {sev!r}"
            )
        d: dict[Severity, float] = {}
        for s, v in sev.items():
            key = _severity_key(s, f"{what}[{c!r}]")
            if key in d:
                raise ValueError(f"{what}[{c!r}]: severity {key!r} is given twice")
            d[key] = _score(v, f"{what}[{c!r}][{s!r}]")
        out[c] = d
    return out


def _clean(v: Any, what: str) -> float:
    f = _score(v, what)
    if f <= 0.0:
        raise ValueError(f"{what} must be > 0 to normalise by it, got {f}")
    return f


def _paired(
    a: dict[str, dict[Severity, float]],
    b: dict[str, dict[Severity, float]],
    name_a: str,
    name_b: str,
    corruptions: Iterable[str] | None,
) -> list[str]:
    """Corruptions to compare: all (keys must match) or the chosen ones (must be in both).

    Severities must match per corruption, otherwise sums over severities are not comparable.
    """
    if corruptions is None:
        only_a = [c for c in a if c not in b]
        only_b = [c for c in b if c not in a]
        if only_a or only_b:
            raise ValueError(
                f"corruption keys differ: {name_b} lacks {only_a}, {name_a} lacks {only_b} "
                "(pass corruptions=[...] to compare a subset)"
            )
        chosen = list(a)
    else:
        chosen = list(corruptions)
        if not chosen:
            raise ValueError("corruptions must name at least one corruption")
        for src, name in ((a, name_a), (b, name_b)):
            missing = [c for c in chosen if c not in src]
            if missing:
                raise ValueError(f"{name} has no scores for corruption(s) {missing}")
    for c in chosen:
        if set(a[c]) != set(b[c]):
            raise ValueError(
                f"severities of {c!r} differ: {name_a} has {sorted(map(str, a[c]))}, "
                f"{name_b} has {sorted(map(str, b[c]))}"
            )
    return chosen


def _select(
    a: dict[str, dict[Severity, float]], corruptions: Iterable[str] | None, what: str
) -> list[str]:
    if corruptions is None:
        return list(a)
    chosen = list(corruptions)
    if not chosen:
        raise ValueError("corruptions must name at least one corruption")
    missing = [c for c in chosen if c not in a]
    if missing:
        raise ValueError(f"{what} has no scores for corruption(s) {missing}")
    return chosen


def _mean(values: Iterable[float]) -> float:
    vals = list(values)
    return sum(vals) / len(vals)


def corruption_error(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    max_score: float = 100.0,
    corruptions: Iterable[str] | None = None,
) -> dict[str, float]:
    """Corruption error per corruption, in percent (baseline model = 100).

    ``CE_c = 100 * sum_s (max - M_{c,s}) / sum_s (max - M_{c,s}^base)`` with M in percent
    (``max_score=100``; use 1.0 for fractions). This is ImageNet-C / RoboBEV's CE with the error
    ``1 - M``. The baseline is a named model (ours: the official BEVCar DINOv2 checkpoint). Lower is
    better. Because BEV IoUs are far from 100, plain CE is dominated by clean accuracy; report
    :func:`relative_corruption_error` next to it.
    """
    m = _suite(model_scores, "model_scores")
    b = _suite(baseline_scores, "baseline_scores")
    out: dict[str, float] = {}
    for c in _paired(m, b, "model_scores", "baseline_scores", corruptions):
        for name, d in (("model_scores", m), ("baseline_scores", b)):
            above = [s for s, v in d[c].items() if v > max_score]
            if above:
                raise ValueError(
                    f"{name}[{c!r}] has scores above max_score={max_score} at severities {above}"
                )
        num = sum(max_score - v for v in m[c].values())
        den = sum(max_score - v for v in b[c].values())
        if den == 0.0:
            raise ValueError(f"baseline error of {c!r} is zero (perfect baseline): CE is undefined")
        out[c] = 100.0 * num / den
    return out


def mce(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    max_score: float = 100.0,
    corruptions: Iterable[str] | None = None,
) -> float:
    """Mean corruption error in percent: the plain mean of :func:`corruption_error` over c.

    Pass ``corruptions`` to get a group's mCE (camera photometric, radar, ...).
    """
    return _mean(
        corruption_error(
            model_scores, baseline_scores, max_score=max_score, corruptions=corruptions
        ).values()
    )


def relative_corruption_error(
    model_scores: SuiteScores,
    model_clean: float,
    baseline_scores: SuiteScores,
    baseline_clean: float,
    *,
    corruptions: Iterable[str] | None = None,
) -> dict[str, float]:
    """Relative CE per corruption, in percent: the drop from clean, relative to the baseline's drop.

    ``relCE_c = 100 * sum_s (M_clean - M_{c,s}) / sum_s (M_clean^base - M_{c,s}^base)``. Unlike
    CE it does not charge a model for its clean accuracy. A baseline without any net drop on c
    makes it undefined (ValueError); a negative value means one of the two improved.
    """
    m = _suite(model_scores, "model_scores")
    b = _suite(baseline_scores, "baseline_scores")
    mc = _score(model_clean, "model_clean")
    bc = _score(baseline_clean, "baseline_clean")
    out: dict[str, float] = {}
    for c in _paired(m, b, "model_scores", "baseline_scores", corruptions):
        num = sum(mc - v for v in m[c].values())
        den = sum(bc - v for v in b[c].values())
        if den == 0.0:
            raise ValueError(f"baseline has no net drop on {c!r}: relative CE is undefined")
        out[c] = 100.0 * num / den
    return out


def mean_relative_corruption_error(
    model_scores: SuiteScores,
    model_clean: float,
    baseline_scores: SuiteScores,
    baseline_clean: float,
    *,
    corruptions: Iterable[str] | None = None,
) -> float:
    """Mean of :func:`relative_corruption_error` over corruptions, in percent."""
    return _mean(
        relative_corruption_error(
            model_scores, model_clean, baseline_scores, baseline_clean, corruptions=corruptions
        ).values()
    )


def resilience_rate(
    scores: SuiteScores, clean: float, *, corruptions: Iterable[str] | None = None
) -> dict[str, float]:
    """Resilience rate per corruption, in percent: how much of the clean score survives.

    ``RR_c = 100 * (1/S) * sum_s M_{c,s} / M_clean`` (RoboBEV's RR, MultiCorrupt's RA_c). It needs
    no baseline model, so it compares models of different clean accuracy fairly.
    """
    d = _suite(scores, "scores")
    cl = _clean(clean, "clean")
    return {
        c: 100.0 * _mean(v / cl for v in d[c].values()) for c in _select(d, corruptions, "scores")
    }


def mrr(scores: SuiteScores, clean: float, *, corruptions: Iterable[str] | None = None) -> float:
    """Mean resilience rate in percent: mean of :func:`resilience_rate` over corruptions (= mRA)."""
    return _mean(resilience_rate(scores, clean, corruptions=corruptions).values())


def relative_drop(scores: SuiteScores, clean: float) -> dict[str, dict[Severity, float]]:
    """Relative drop per corruption and severity in percent: ``100 * (M_clean - M_cs) / M_clean``.

    The Dong et al. style figure; positive = worse than clean. Severity keys are normalised
    (int-like strings become ints).
    """
    d = _suite(scores, "scores")
    cl = _clean(clean, "clean")
    return {c: {s: 100.0 * (cl - v) / cl for s, v in sev.items()} for c, sev in d.items()}


def mean_relative_drop(scores: SuiteScores, clean: float) -> dict[str, float]:
    """Per corruption, the mean over severities of :func:`relative_drop` (= 100 - RR_c)."""
    return {c: _mean(sev.values()) for c, sev in relative_drop(scores, clean).items()}


def relative_robustness_accuracy(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    corruptions: Iterable[str] | None = None,
) -> dict[str, float]:
    """RRA per corruption, in percent: ``100 * (sum_s M_{c,s} / sum_s M_{c,s}^base - 1)``.

    MultiCorrupt's form: how much better (positive) or worse than the baseline model a model
    scores under corruption c, summed over severities.
    """
    m = _suite(model_scores, "model_scores")
    b = _suite(baseline_scores, "baseline_scores")
    out: dict[str, float] = {}
    for c in _paired(m, b, "model_scores", "baseline_scores", corruptions):
        den = sum(b[c].values())
        if den == 0.0:
            raise ValueError(f"baseline scores of {c!r} sum to zero: RRA is undefined")
        out[c] = 100.0 * (sum(m[c].values()) / den - 1.0)
    return out


def mrra(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    corruptions: Iterable[str] | None = None,
) -> float:
    """Mean of :func:`relative_robustness_accuracy` over corruptions, in percent."""
    return _mean(
        relative_robustness_accuracy(
            model_scores, baseline_scores, corruptions=corruptions
        ).values()
    )


def mpc(scores: SuiteScores, *, corruptions: Iterable[str] | None = None) -> float:
    """Mean performance under corruption (Michaelis et al.): mean over c of the mean over s."""
    d = _suite(scores, "scores")
    return _mean(_mean(d[c].values()) for c in _select(d, corruptions, "scores"))


def rpc(scores: SuiteScores, clean: float, *, corruptions: Iterable[str] | None = None) -> float:
    """Relative performance under corruption in percent: ``100 * mPC / M_clean``."""
    return 100.0 * mpc(scores, corruptions=corruptions) / _clean(clean, "clean")


def fusion_gain(
    fusion_scores: SuiteScores,
    camera_scores: SuiteScores,
    *,
    camera_clean: float | None = None,
) -> dict[str, dict[Severity, float]]:
    """Fusion gain in IoU points: ``G_{c,s} = M_{c,s}^{camera+radar} - M_{c,s}^{camera-only}``.

    Same corruption, same severity. A radar corruption leaves the camera-only model untouched, so
    for corruptions missing from ``camera_scores`` the camera-only clean score ``camera_clean`` is
    used at every severity (if given; otherwise that is an error). G < 0 means the fused model is
    worse than not having radar at all.
    """
    f = _suite(fusion_scores, "fusion_scores")
    cam = _suite(camera_scores, "camera_scores") if camera_scores else {}
    cam_clean = None if camera_clean is None else _score(camera_clean, "camera_clean")
    extra = [c for c in cam if c not in f]
    if extra:
        raise ValueError(f"camera_scores has corruption(s) {extra} that fusion_scores lacks")
    out: dict[str, dict[Severity, float]] = {}
    for c, sev in f.items():
        if c in cam:
            if set(cam[c]) != set(sev):
                raise ValueError(
                    f"severities of {c!r} differ: fusion_scores has {sorted(map(str, sev))}, "
                    f"camera_scores has {sorted(map(str, cam[c]))}"
                )
            out[c] = {s: v - cam[c][s] for s, v in sev.items()}
        elif cam_clean is not None:
            out[c] = {s: v - cam_clean for s, v in sev.items()}
        else:
            raise ValueError(
                f"camera_scores has no scores for {c!r}; pass camera_clean= if the camera-only "
                "model is unaffected by it (radar corruptions)"
            )
    return out


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1) over corruption seeds (>= 3, docs/corruptions.md).

    A single value gets std 0.0 so that tables still render; report the seed count with it.
    """
    vals = [_score(v, "values") for v in values]
    if not vals:
        raise ValueError("mean_std needs at least one value")
    m = sum(vals) / len(vals)
    if len(vals) == 1:
        return m, 0.0
    var = sum((v - m) ** 2 for v in vals) / (len(vals) - 1)
    return m, math.sqrt(var)


def robustness_summary(
    scores: SuiteScores,
    clean: float,
    *,
    baseline_scores: SuiteScores | None = None,
    baseline_clean: float | None = None,
    max_score: float = 100.0,
    corruptions: Iterable[str] | None = None,
) -> dict[str, Any]:
    """Every suite metric of one model in one JSON-serialisable dict (for the CLI and reports).

    ``per_corruption[c]`` holds ``mean`` (mean score over severities), ``rr`` and ``drop``; with a
    baseline also ``ce``, ``rel_ce`` (needs ``baseline_clean``) and ``rra``. Aggregates: ``mpc``,
    ``rpc``, ``mrr`` and, with a baseline, ``mce``, ``mrce`` and ``mrra``.
    """
    d = _suite(scores, "scores")
    chosen = _select(d, corruptions, "scores")
    sub = {c: d[c] for c in chosen}
    rr = resilience_rate(sub, clean)
    drop = mean_relative_drop(sub, clean)
    per: dict[str, dict[str, float]] = {
        c: {"mean": _mean(sub[c].values()), "rr": rr[c], "drop": drop[c]} for c in chosen
    }
    out: dict[str, Any] = {
        "clean": _score(clean, "clean"),
        "corruptions": chosen,
        "mpc": mpc(sub),
        "rpc": rpc(sub, clean),
        "mrr": _mean(rr.values()),
    }
    if baseline_scores is not None:
        ce = corruption_error(sub, baseline_scores, max_score=max_score, corruptions=chosen)
        rra = relative_robustness_accuracy(sub, baseline_scores, corruptions=chosen)
        for c in chosen:
            per[c]["ce"] = ce[c]
            per[c]["rra"] = rra[c]
        out["mce"] = _mean(ce.values())
        out["mrra"] = _mean(rra.values())
        if baseline_clean is not None:
            rce = relative_corruption_error(
                sub, clean, baseline_scores, baseline_clean, corruptions=chosen
            )
            for c in chosen:
                per[c]["rel_ce"] = rce[c]
            out["mrce"] = _mean(rce.values())
    out["per_corruption"] = per
    return out


def robustness_rows(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One row per corruption of a :func:`robustness_summary`, then a ``mean`` row of aggregates.

    Keys: ``corruption``, ``mean`` (score), ``rr``, ``drop`` and, where computed, ``ce``,
    ``rel_ce``, ``rra``. The last row holds mPC, mRR, mean drop, mCE, mRCE and mRRA.
    """
    if "per_corruption" not in summary:
        raise ValueError("robustness_rows expects the dict returned by robustness_summary()")
    keys = ("mean", "rr", "drop", "ce", "rel_ce", "rra")
    per = summary["per_corruption"]
    rows = [{"corruption": c, **{k: per[c][k] for k in keys if k in per[c]}} for c in per]
    agg: dict[str, Any] = {"corruption": "mean", "mean": summary["mpc"], "rr": summary["mrr"]}
    agg["drop"] = _mean(per[c]["drop"] for c in per)
    for key, src in (("ce", "mce"), ("rel_ce", "mrce"), ("rra", "mrra")):
        if src in summary:
            agg[key] = summary[src]
    rows.append(agg)
    return rows
