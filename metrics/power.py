"""Paired cell comparisons and "how many episodes": common-random-numbers differences against a
reference cell, and power calculations from a pilot run.

Why paired: every cell of a suite drives the same (scenario, seed) episodes, whose SUMO seed (the
traffic) is the episode seed in every cell (common random numbers). Two cells' episodes of one
(scenario, seed) form a **pair**; the per-pair difference removes the variance the traffic puts
into both, so the interval of a difference of cells is far narrower than the two cells' own
intervals suggest. Episodes without a partner (a failed episode, a seed only one cell ran, a
(scenario, seed) that appears twice on one side) are left out, never paired with something else.

What is computed (docs/metrics.md, "Paired differences and episodes needed"):

* **DS difference** ``d_i = DS_cell,i - DS_ref,i`` over the n matched pairs: its mean, its sample
  SD ``s_d`` (ddof 1) and a 95 % **percentile bootstrap over pairs** (1000 resamples, seed 0; one
  index draw per replicate, used for both cells of a pair). Why a bootstrap rather than a
  t-interval: the summary's DS intervals are percentile bootstraps with the same resamples and seed,
  and a DS difference is far from normal (most pairs 0, a collision about -84), so the bootstrap
  makes no normality assumption. Its known weakness: with few pairs (below about 10) it is too
  narrow (it never reaches beyond the observed differences); ``method="t"`` gives the t-interval
  ``mean ± t(0.975, n-1) s_d / sqrt(n)`` instead. A difference constant over the pairs has a zero-width
  interval in both.
* **Collision-rate ratio** ``R = (k_cell / km_cell) / (k_ref / km_ref)`` of collisions per km over
  the matched pairs' episodes, with the **exact conditional 95 % interval**: given the total
  ``K = k_cell + k_ref``, ``k_cell ~ Binomial(K, p)`` with ``p = R km_cell / (R km_cell + km_ref)``,
  so the Clopper-Pearson bounds of p map to ``R = p / (1 - p) * km_ref / km_cell``. Why not the
  Wald log-ratio: it is undefined at zero collisions, the common case for the oracle; the exact
  interval stays honest there (``k_ref = 0`` gives ``R = inf`` with a finite lower bound,
  ``k_cell = 0`` a zero lower bound, ``K = 0`` no interval), like the Garwood rate intervals of the
  summary. It treats the two counts as independent Poisson counts; common random numbers correlate
  them positively, so it is conservative for paired cells.
* **Pairs needed for a DS difference** delta at two-sided alpha = 0.05 and power 0.8, from the
  pilot's paired SD, by the **normal approximation** of the paired test:
  ``n = ceil(((z_{1-alpha/2} + z_{power}) s_d / delta)^2)`` (at least 2), with
  ``z_{0.975} + z_{0.8} = 1.960 + 0.842 = 2.802``. A t-test needs about ``z_{1-alpha/2}^2 / 2 = 2``
  pairs more at small n. One pair is one episode in the cell and one in the reference (a sweep's
  reference episodes serve all its cells).
* **Episodes needed for a collision-rate ratio** R, by the normal approximation of the log rate
  ratio (Wald test on ``ln R``) with expected counts ``n c_ref`` and ``n c_cell``, ``c`` the
  collisions per episode: ``n = ceil((z_{1-alpha/2} + z_{power})^2 (1 / c_ref + 1 / c_cell) / (ln R)^2)``
  episodes per cell. For a **target** ratio (2 by default) the reference's pilot rate is the base:
  ``c_ref = k_ref / n_pilot``, ``c_cell = R c_ref km_cell / km_ref`` (the cell's km per episode from
  the pilot). For the **observed** ratio ``c_cell = k_cell / n_pilot``.

Undefined figures are None (shown as n/a), never a made-up number: fewer than 2 pairs (no SD, no
interval), a zero paired SD (the pilot shows no variance to plan with), a zero observed difference
(nothing to resolve), a reference without collisions in the pilot (no base rate for the ratio), a
ratio of 1.

numpy / scipy only; seeded, so the same records give the same numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
ALPHA = 0.05
POWER = 0.8
#: The fixed DS difference (points) and collision-rate ratio the summary plans for.
TARGET_DS = 5.0
TARGET_RATIO = 2.0
#: What identifies a common-random-numbers pair: the same scenario and seed (the same traffic).
PAIR_KEYS: tuple[str, ...] = ("scenario", "seed")
#: Caption text (tables of the suite summary and the report).
PAIRED_NOTE = (
    "Paired columns, against the reference cell over the (scenario, seed) pairs that both ran ok "
    "(common random numbers; unmatched episodes left out): 'DS diff' = mean of cell minus reference DS "
    "per pair with a 95 % percentile bootstrap over pairs (1000 resamples, seed 0); 'coll. ratio' = "
    "collisions per km of the cell over the reference's, exact conditional (Clopper-Pearson) 95 % CI; "
    "'pairs for ...' = pairs needed to resolve that DS difference (the observed one, and {ds:g} DS points) "
    "at two-sided alpha 0.05 and power 0.8, normal approximation n = ((1.96 + 0.84) SD_paired / delta)^2; "
    "'episodes for coll. ratio' / 'episodes for ratio {ratio:g}' = episodes per cell to resolve the observed "
    "collision-rate ratio / a ratio of {ratio:g} on the reference's pilot rate, n = (1.96 + 0.84)^2 "
    "(1/c_ref + 1/c_cell) / ln(R)^2 with c the collisions per episode. n/a: fewer than 2 pairs, zero paired variance, no difference, or no reference collision."
)


@dataclass(frozen=True)
class Pairs:
    """Matched records of two cells: ``cell[i]`` and ``ref[i]`` share ``keys[i]`` (scenario, seed)."""

    keys: tuple[tuple[Any, ...], ...]
    cell: tuple[Mapping[str, Any], ...]
    ref: tuple[Mapping[str, Any], ...]
    #: ok episodes of each side left without a partner (or whose key appears twice on that side)
    unmatched_cell: int
    unmatched_ref: int

    @property
    def n(self) -> int:
        return len(self.keys)


@dataclass(frozen=True)
class Difference:
    """A mean difference over n values with its SD and 95 % interval (None where undefined)."""

    n: int
    mean: float | None
    sd: float | None
    low: float | None
    high: float | None

    @property
    def ci(self) -> tuple[float, float] | None:
        return None if self.low is None or self.high is None else (self.low, self.high)


@dataclass(frozen=True)
class RateRatio:
    """Rate ratio (cell over reference) with its exact 95 % interval; ``math.inf`` where the
    reference has no event but the cell has; None where undefined (no event at all, no km)."""

    ratio: float | None
    low: float | None
    high: float | None
    events: tuple[int, int]
    km: tuple[float, float]


def _key(r: Mapping[str, Any]) -> tuple[Any, ...]:
    return tuple(r.get(k) for k in PAIR_KEYS)


def match(cell: Sequence[Mapping[str, Any]], ref: Sequence[Mapping[str, Any]]) -> Pairs:
    """The (scenario, seed) pairs that both cells ran ok, sorted by key.

    Only ``status == "ok"`` records take part. A key present twice on one side is ambiguous and
    not paired (counted as unmatched there), so a pair is never made up.
    """

    def index(recs: Sequence[Mapping[str, Any]]) -> tuple[dict[tuple[Any, ...], Mapping[str, Any]], int]:
        seen: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
        for r in recs:
            if r.get("status", "ok") == "ok":
                seen.setdefault(_key(r), []).append(r)
        unique = {k: v[0] for k, v in seen.items() if len(v) == 1}
        return unique, sum(len(v) for v in seen.values() if len(v) > 1)

    c, c_dup = index(cell)
    f, f_dup = index(ref)
    keys = sorted(set(c) & set(f), key=lambda k: tuple(str(x) for x in k))
    return Pairs(
        tuple(keys), tuple(c[k] for k in keys), tuple(f[k] for k in keys),
        c_dup + len(set(c) - set(f)), f_dup + len(set(f) - set(c)),
    )


def _values(recs: Sequence[Mapping[str, Any]], key: str) -> NDArray[np.float64]:
    return np.array([np.nan if r.get(key) is None else float(r[key]) for r in recs], dtype=np.float64)


def paired_difference(
    cell: Sequence[float] | NDArray[np.floating],
    ref: Sequence[float] | NDArray[np.floating],
    *,
    method: str = "bootstrap",
    n_boot: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = 0.95,
) -> Difference:
    """Mean of ``cell[i] - ref[i]`` with its sample SD and a 95 % interval over pairs.

    ``method``: ``"bootstrap"`` (percentile, resampling pairs) or ``"t"`` (t-interval). Pairs with
    a non-finite value on either side are dropped. No pair: everything None; one pair: the mean
    alone.
    """
    if method not in ("bootstrap", "t"):
        raise ValueError(f"method must be 'bootstrap' or 't', got {method!r}")
    x, y = np.asarray(cell, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"cell and ref must be 1-D of one length, got {x.shape} and {y.shape}")
    d = (x - y)[np.isfinite(x) & np.isfinite(y)]
    n = int(d.size)
    if n == 0:
        return Difference(0, None, None, None, None)
    mean = float(d.mean())
    if n < 2:
        return Difference(n, mean, None, None, None)
    sd = float(d.std(ddof=1))
    if sd <= 1e-9 * max(1.0, abs(mean)):  # a constant difference (up to float rounding)
        sd = 0.0
    a = (1.0 - confidence) / 2
    if method == "t":
        half = float(stats.t.ppf(1 - a, n - 1)) * sd / math.sqrt(n)
        return Difference(n, mean, sd, mean - half, mean + half)
    means = d[np.random.default_rng(seed).integers(n, size=(n_boot, n))].mean(axis=1)
    lo, hi = np.quantile(means, [a, 1 - a])
    if sd == 0.0:  # every replicate is the same mean: a zero-width interval, without rounding noise
        lo = hi = mean
    return Difference(n, mean, sd, float(lo), float(hi))


def unpaired_difference(
    cell: Sequence[float] | NDArray[np.floating],
    ref: Sequence[float] | NDArray[np.floating],
    *,
    n_boot: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = 0.95,
) -> Difference:
    """Difference of the two means with each side resampled on its own (what the interval would be
    without the pairing); ``sd`` is the SD of the difference of means, ``sqrt(s_c^2/n_c + s_r^2/n_r)``."""
    x, y = np.asarray(cell, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if x.size == 0 or y.size == 0:
        return Difference(0, None, None, None, None)
    mean = float(x.mean() - y.mean())
    n = int(min(x.size, y.size))
    if n < 2:
        return Difference(n, mean, None, None, None)
    rng = np.random.default_rng(seed)
    bx = x[rng.integers(x.size, size=(n_boot, x.size))].mean(axis=1)
    by = y[rng.integers(y.size, size=(n_boot, y.size))].mean(axis=1)
    a = (1.0 - confidence) / 2
    lo, hi = np.quantile(bx - by, [a, 1 - a])
    sd = math.sqrt(float(x.var(ddof=1)) / x.size + float(y.var(ddof=1)) / y.size)
    return Difference(n, mean, sd, float(lo), float(hi))


def rate_ratio(k_cell: float, km_cell: float, k_ref: float, km_ref: float, *, confidence: float = 0.95) -> RateRatio:
    """Events per km of the cell over the reference's, with the exact conditional interval."""
    events, km = (int(k_cell), int(k_ref)), (float(km_cell), float(km_ref))
    if km_cell <= 0 or km_ref <= 0 or k_cell + k_ref == 0:
        return RateRatio(None, None, None, events, km)
    k1, k0 = float(k_cell), float(k_ref)
    a = (1.0 - confidence) / 2
    p_lo = 0.0 if k1 == 0 else float(stats.beta.ppf(a, k1, k0 + 1))
    p_hi = 1.0 if k0 == 0 else float(stats.beta.ppf(1 - a, k1 + 1, k0))
    scale = km_ref / km_cell

    def odds(p: float) -> float:
        return math.inf if p >= 1.0 else p / (1.0 - p) * scale

    ratio = math.inf if k0 == 0 else (k1 / km_cell) / (k0 / km_ref)
    return RateRatio(ratio, odds(p_lo), odds(p_hi), events, km)


def _z(alpha: float, power: float) -> float:
    return float(stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power))


def pairs_for_difference(delta: float | None, sd: float | None, *, alpha: float = ALPHA, power: float = POWER) -> int | None:
    """Pairs needed to resolve a mean paired difference ``delta`` with paired SD ``sd`` (normal
    approximation, two-sided ``alpha``): ``ceil(((z_{1-alpha/2} + z_power) sd / delta)^2)``, at
    least 2. None when ``sd`` is unknown or 0, or ``delta`` is unknown or 0."""
    if delta is None or sd is None or not math.isfinite(delta) or not math.isfinite(sd) or delta == 0 or sd <= 0:
        return None
    return max(2, math.ceil((_z(alpha, power) * sd / abs(delta)) ** 2 - 1e-9))


def episodes_for_rate_ratio(
    ratio: float | None, per_episode_ref: float | None, per_episode_cell: float | None, *, alpha: float = ALPHA, power: float = POWER
) -> int | None:
    """Episodes per cell to resolve a rate ratio ``ratio`` when an episode holds on average
    ``per_episode_ref`` / ``per_episode_cell`` events (Wald test on the log ratio, normal
    approximation): ``ceil((z_{1-alpha/2} + z_power)^2 (1/c_ref + 1/c_cell) / ln(ratio)^2)``.
    None when a rate is unknown or 0, or the ratio is unknown, infinite or 1."""
    vals = (ratio, per_episode_ref, per_episode_cell)
    if any(v is None or not math.isfinite(v) or v <= 0 for v in vals) or ratio == 1.0:
        return None
    assert ratio is not None and per_episode_ref is not None and per_episode_cell is not None
    return max(2, math.ceil(_z(alpha, power) ** 2 * (1 / per_episode_ref + 1 / per_episode_cell) / math.log(ratio) ** 2 - 1e-9))


def compare(
    cell: Sequence[Mapping[str, Any]],
    ref: Sequence[Mapping[str, Any]],
    *,
    target_ds: float = TARGET_DS,
    target_ratio: float = TARGET_RATIO,
    ds_key: str = "driving_score",
    collision_key: str = "collision",
    km_key: str = "distance_km",
) -> dict[str, Any]:
    """The paired comparison of a cell's episode records against its reference cell's (the
    ``paired_*`` fields of the suite summary; None where undefined, see the module docstring)."""
    p = match(cell, ref)
    ds = paired_difference(_values(p.cell, ds_key), _values(p.ref, ds_key))
    out: dict[str, Any] = {
        "paired_n": p.n,
        "paired_unmatched": p.unmatched_cell,
        "paired_ds_diff": ds.mean,
        "paired_ds_diff_ci": ds.ci,
        "paired_ds_sd": ds.sd,
        "paired_ds_target": float(target_ds),
        "paired_ds_n_needed": pairs_for_difference(ds.mean, ds.sd),
        "paired_ds_n_needed_target": pairs_for_difference(target_ds, ds.sd),
    }
    k1 = float(np.nansum(_values(p.cell, collision_key))) if p.n else 0.0
    k0 = float(np.nansum(_values(p.ref, collision_key))) if p.n else 0.0
    km1 = float(np.nansum(_values(p.cell, km_key))) if p.n else 0.0
    km0 = float(np.nansum(_values(p.ref, km_key))) if p.n else 0.0
    rr = rate_ratio(k1, km1, k0, km0)
    c0 = k0 / p.n if p.n else None
    c1 = k1 / p.n if p.n else None
    c1_target = None if c0 is None or km0 <= 0 else target_ratio * c0 * km1 / km0
    out.update({
        "paired_collision_events": list(rr.events),
        "paired_km": list(rr.km),
        "paired_collision_ratio": rr.ratio,
        "paired_collision_ratio_ci": None if rr.low is None else (rr.low, rr.high),
        "paired_collision_ratio_target": float(target_ratio),
        "paired_collision_n_needed": episodes_for_rate_ratio(rr.ratio, c0, c1),
        "paired_collision_n_needed_target": episodes_for_rate_ratio(target_ratio, c0, c1_target),
    })
    return out


def _num(v: float) -> str:
    return "inf" if math.isinf(v) else f"{v:.2f}"


def _signed(v: float, decimals: int) -> str:
    """``+1.2`` / ``-3.4``; zero (also -0.04 at one decimal) prints unsigned as ``0.0``."""
    r = round(v, decimals)
    return f"{0.0:.{decimals}f}" if r == 0 else f"{r:+.{decimals}f}"


def difference_text(mean: Any, ci: Any, decimals: int = 1) -> str | None:
    """``-12.3 [-20.1, -4.2]`` (a signed difference; ``[-]`` without an interval; None if undefined)."""
    if mean is None or not math.isfinite(float(mean)):
        return None
    txt = _signed(float(mean), decimals)
    if not ci or any(c is None or not math.isfinite(float(c)) for c in ci):
        return txt + " [-]"
    lo, hi = (_signed(float(c), decimals).lstrip("+") for c in ci)
    return f"{txt} [{lo}, {hi}]"


def ratio_text(ratio: Any, ci: Any) -> str | None:
    """``2.10 [0.80, 6.30]``; ``inf [1.20, inf]`` when the reference had no event; None if undefined.

    In summary.json an infinite ratio or bound is null: the ``paired_collision_events`` say which.
    """
    if ci is None:
        return None if ratio is None else _num(float(ratio))
    lo, hi = (math.inf if c is None else float(c) for c in ci)
    r = math.inf if ratio is None else float(ratio)
    return f"{_num(r)} [{_num(lo)}, {_num(hi)}]"


#: The ``paired_*`` fields :func:`compare` fills (None on the reference row and where no reference exists).
PAIRED_FIELDS: tuple[str, ...] = (
    "paired_n", "paired_unmatched", "paired_ds_diff", "paired_ds_diff_ci", "paired_ds_sd", "paired_ds_target",
    "paired_ds_n_needed", "paired_ds_n_needed_target", "paired_collision_events", "paired_km",
    "paired_collision_ratio", "paired_collision_ratio_ci", "paired_collision_ratio_target",
    "paired_collision_n_needed", "paired_collision_n_needed_target",
)


def against_reference(
    cell: Sequence[Mapping[str, Any]], ref: Sequence[Mapping[str, Any]] | None, ref_name: str | None, *, is_reference: bool = False
) -> dict[str, Any]:
    """:func:`compare` plus ``paired_reference`` (the reference cell's name; None on the reference
    row itself and where the run has no reference cell, whose ``paired_*`` fields are all None)."""
    if is_reference or ref is None:
        return {"paired_reference": None, "paired_role": "reference" if is_reference else "no reference", **dict.fromkeys(PAIRED_FIELDS)}
    return {"paired_reference": ref_name, "paired_role": "compared", **compare(cell, ref)}


def paired_text(row: Mapping[str, Any]) -> dict[str, Any]:
    """The text columns of the paired fields of a summary row (``*_txt``; None prints n/a)."""
    role = row.get("paired_role")
    return {
        "paired_reference_txt": {"reference": "(reference)", "no reference": "none"}.get(str(role), row.get("paired_reference")),
        "paired_ds_diff_txt": difference_text(row.get("paired_ds_diff"), row.get("paired_ds_diff_ci")),
        "paired_collision_ratio_txt": ratio_text(row.get("paired_collision_ratio"), row.get("paired_collision_ratio_ci")),
    }
