"""Paired (common random numbers) cell differences and "how many episodes" (metrics.power), and
their place in the suite summary and the report's closed-loop table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from metrics.power import (
    against_reference,
    compare,
    difference_text,
    episodes_for_rate_ratio,
    match,
    paired_difference,
    pairs_for_difference,
    rate_ratio,
    ratio_text,
    unpaired_difference,
)

#: z_{0.975} + z_{0.8}, by hand: 1.959964 + 0.841621
Z = 2.801585


def _rec(scenario: str, seed: int, ds: float, *, status: str = "ok", collision: int = 0, km: float = 0.5) -> dict:
    return {"scenario": scenario, "seed": seed, "status": status, "driving_score": ds, "collision": collision, "distance_km": km}


# --- power calculations: the formulas by hand ------------------------------------------------------


def test_pairs_needed_matches_the_normal_approximation_by_hand() -> None:
    assert Z == pytest.approx(stats.norm.ppf(0.975) + stats.norm.ppf(0.8), abs=1e-6)
    # SD 10, delta 5: (2.801585 * 10 / 5)^2 = 31.40 -> 32 pairs
    assert pairs_for_difference(5.0, 10.0) == 32
    assert pairs_for_difference(-5.0, 10.0) == 32  # the sign of the difference does not matter
    # synthetic pilot pairs with a known paired SD: differences -5, -15 alternating (mean -10)
    diffs = np.array([-5.0, -15.0] * 10)
    ref = np.linspace(40.0, 100.0, diffs.size)
    d = paired_difference(ref + diffs, ref)
    sd = float(np.std(diffs, ddof=1))  # 5.130
    assert d.n == 20 and d.mean == pytest.approx(-10.0) and d.sd == pytest.approx(sd)
    assert pairs_for_difference(d.mean, d.sd) == math.ceil((Z * sd / 10.0) ** 2)  # 2.07 -> 3
    assert pairs_for_difference(2.0, d.sd) == math.ceil((Z * sd / 2.0) ** 2) == 52
    assert pairs_for_difference(50.0, 1.0) == 2  # never fewer than 2 pairs (an SD needs two)


def test_episodes_for_a_rate_ratio_match_the_log_ratio_formula_by_hand() -> None:
    # ratio 2, 0.1 collisions per reference episode, 0.2 per cell episode:
    # 2.801585^2 (1/0.1 + 1/0.2) / ln(2)^2 = 7.8489 * 15 / 0.48045 = 245.04 -> 246
    assert episodes_for_rate_ratio(2.0, 0.1, 0.2) == 246
    assert episodes_for_rate_ratio(0.5, 0.2, 0.1) == 246  # a halving is as hard to resolve as a doubling
    for bad in ((1.0, 0.1, 0.1), (2.0, 0.0, 0.2), (2.0, None, 0.2), (math.inf, 0.1, 0.2), (None, 0.1, 0.1)):
        assert episodes_for_rate_ratio(*bad) is None, bad


def test_compare_plans_the_target_ratio_on_the_reference_rate() -> None:
    # 20 pairs; the reference collides in 2 (0.1 per episode), the cell in 4; km per episode 0.5 and 0.4
    ref = [_rec("a", s, 90.0, collision=int(s < 2), km=0.5) for s in range(20)]
    cell = [_rec("a", s, 80.0 + s % 3, collision=int(s < 4), km=0.4) for s in range(20)]
    out = compare(cell, ref)
    assert out["paired_n"] == 20 and out["paired_collision_events"] == [4, 2]
    assert out["paired_collision_ratio"] == pytest.approx((4 / 8.0) / (2 / 10.0))
    # target ratio 2 on the reference's pilot rate: c_ref = 0.1, c_cell = 2 * 0.1 * 0.4 / 0.5 = 0.16
    want = math.ceil(Z**2 * (1 / 0.1 + 1 / 0.16) / math.log(2.0) ** 2)
    assert out["paired_collision_n_needed_target"] == want
    # the observed ratio 2.5: c_ref = 0.1, c_cell = 0.2
    assert out["paired_collision_n_needed"] == math.ceil(Z**2 * (1 / 0.1 + 1 / 0.2) / math.log(2.5) ** 2)
    assert out["paired_ds_n_needed_target"] == pairs_for_difference(5.0, out["paired_ds_sd"])


# --- intervals ---------------------------------------------------------------------------------------


def test_a_constant_difference_has_a_zero_width_interval() -> None:
    ref = np.array([100.0, 16.0, 55.5, 72.25, 90.0, 33.3])
    for method in ("bootstrap", "t"):
        d = paired_difference(ref - 7.5, ref, method=method)
        assert d.mean == pytest.approx(-7.5) and d.sd == 0.0
        assert d.low == d.high == d.mean
    # zero paired variance: the pilot gives nothing to plan with, not a made-up n
    assert pairs_for_difference(-7.5, 0.0) is None
    out = compare([_rec("a", s, v - 7.5) for s, v in enumerate(ref)], [_rec("a", s, v) for s, v in enumerate(ref)])
    assert out["paired_ds_diff_ci"][0] == out["paired_ds_diff_ci"][1] == pytest.approx(-7.5)
    assert out["paired_ds_n_needed"] is None and out["paired_ds_n_needed_target"] is None


def test_bootstrap_is_seeded_and_t_interval_matches_its_formula() -> None:
    rng = np.random.default_rng(4)
    ref = rng.uniform(20, 100, 30)
    cell = ref - rng.normal(8.0, 6.0, 30)
    a, b = paired_difference(cell, ref), paired_difference(cell, ref)
    assert a == b and a.low < a.mean < a.high
    t = paired_difference(cell, ref, method="t")
    half = stats.t.ppf(0.975, 29) * t.sd / math.sqrt(30)
    assert (t.low, t.high) == pytest.approx((t.mean - half, t.mean + half))
    assert a.high - a.low == pytest.approx(t.high - t.low, rel=0.25)  # they agree at n = 30
    with pytest.raises(ValueError):
        paired_difference(cell, ref, method="wilcoxon")


def test_common_random_numbers_narrow_the_interval_against_unpaired() -> None:
    """Correlated pairs (the traffic of a seed moves both cells): pairing removes that variance."""
    rng = np.random.default_rng(0)
    traffic = rng.normal(0.0, 20.0, 60)  # the shared effect of each (scenario, seed)
    ref = 70.0 + traffic + rng.normal(0.0, 3.0, 60)
    cell = 64.0 + traffic + rng.normal(0.0, 3.0, 60)
    paired, unpaired = paired_difference(cell, ref), unpaired_difference(cell, ref)
    assert paired.mean == pytest.approx(unpaired.mean)
    assert (paired.high - paired.low) < 0.3 * (unpaired.high - unpaired.low)
    assert paired.high < 0.0 < unpaired.high  # only the paired interval resolves the 6-point drop
    assert pairs_for_difference(6.0, paired.sd) < pairs_for_difference(6.0, unpaired.sd * math.sqrt(60))


def test_rate_ratio_interval_is_the_exact_conditional_one() -> None:
    rr = rate_ratio(6, 2.0, 3, 3.0)  # rates 3 and 1 per km
    assert rr.ratio == pytest.approx(3.0)
    ci = stats.binomtest(6, 9).proportion_ci(method="exact")  # Clopper-Pearson of k_cell / K
    odds = lambda p: p / (1 - p) * 3.0 / 2.0  # noqa: E731
    assert (rr.low, rr.high) == pytest.approx((odds(ci.low), odds(ci.high)))
    same = rate_ratio(4, 1.0, 4, 1.0)
    assert same.ratio == 1.0 and same.low * same.high == pytest.approx(1.0)  # symmetric on the log scale


def test_zero_collisions_give_honest_ratios_never_a_crash() -> None:
    none = rate_ratio(0, 2.0, 0, 2.0)
    assert (none.ratio, none.low, none.high) == (None, None, None)
    ref_zero = rate_ratio(3, 1.5, 0, 2.0)  # the oracle never collided: infinite ratio, a real lower bound
    assert ref_zero.ratio == math.inf and 0 < ref_zero.low < 3 and ref_zero.high == math.inf
    cell_zero = rate_ratio(0, 1.0, 2, 1.0)
    assert cell_zero.ratio == 0.0 and cell_zero.low == 0.0 and math.isfinite(cell_zero.high)
    assert rate_ratio(1, 0.0, 1, 1.0).ratio is None  # no km driven
    assert ratio_text(ref_zero.ratio, (ref_zero.low, ref_zero.high)).startswith("inf [") and ratio_text(None, None) is None
    # the JSON form (inf -> null) reads back the same
    assert ratio_text(None, [ref_zero.low, None]) == ratio_text(ref_zero.ratio, (ref_zero.low, ref_zero.high))
    out = compare([_rec("a", s, 80.0, collision=1) for s in range(3)], [_rec("a", s, 100.0) for s in range(3)])
    assert out["paired_collision_n_needed"] is None and out["paired_collision_n_needed_target"] is None


# --- pairing -----------------------------------------------------------------------------------------


def test_unmatched_episodes_are_ignored_not_paired() -> None:
    ref = [_rec("a", 0, 100.0), _rec("a", 1, 100.0, status="failed"), _rec("a", 2, 90.0), _rec("b", 0, 50.0)]
    cell = [_rec("a", 0, 80.0), _rec("a", 1, 10.0), _rec("a", 2, 60.0), _rec("a", 3, 0.0), _rec("c", 0, 0.0),
            _rec("b", 0, 30.0), _rec("b", 0, 40.0)]  # (b, 0) twice in the cell: ambiguous, not paired
    p = match(cell, ref)
    assert p.keys == (("a", 0), ("a", 2))
    assert p.unmatched_cell == 5 and p.unmatched_ref == 1
    out = compare(cell, ref)
    assert out["paired_n"] == 2 and out["paired_unmatched"] == 5
    assert out["paired_ds_diff"] == pytest.approx(((80 - 100) + (60 - 90)) / 2)


def test_fewer_than_two_pairs_give_none_not_a_number() -> None:
    assert compare([], [])["paired_n"] == 0
    one = compare([_rec("a", 0, 80.0)], [_rec("a", 0, 100.0)])
    assert one["paired_n"] == 1 and one["paired_ds_diff"] == -20.0
    for k in ("paired_ds_diff_ci", "paired_ds_sd", "paired_ds_n_needed", "paired_ds_n_needed_target"):
        assert one[k] is None, k
    empty = compare([_rec("a", 0, 80.0)], [_rec("b", 0, 100.0)])
    assert empty["paired_n"] == 0 and empty["paired_ds_diff"] is None and empty["paired_collision_ratio"] is None
    assert difference_text(None, None) is None and difference_text(-20.0, None) == "-20.0 [-]"
    assert difference_text(-0.04, (-1.26, 0.04)) == "0.0 [-1.3, 0.0]"
    ref = against_reference([], None, None, is_reference=True)
    assert ref["paired_role"] == "reference" and ref["paired_n"] is None


# --- the suite summary and the report -----------------------------------------------------------------


def test_summarize_pairs_every_cell_with_the_oracle_cell() -> None:
    from bevcar.episodes.summary import summarize, write_summary  # noqa: F401 - the suite's summary functions

    def recs(cell: str, perception: str, ds: list[float]) -> list[dict]:
        return [{**_rec(sc, s, v), "cell": cell, "perception": perception, "model": cell, "corruption": "none", "severity": 0}
                for (sc, s), v in zip([("a", 0), ("a", 1), ("b", 0), ("b", 1)], ds)]

    records = recs("oracle", "oracle", [100, 100, 90, 100]) + recs("x", "surrogate", [90, 100, 60, 16])
    rows = {r["cell"]: r for r in summarize(records)}
    assert rows["oracle"]["paired_role"] == "reference" and rows["oracle"]["paired_ds_diff"] is None
    assert rows["x"]["paired_reference"] == "oracle" and rows["x"]["paired_n"] == 4
    assert rows["x"]["paired_ds_diff"] == pytest.approx((-10 + 0 - 30 - 84) / 4)
    split = summarize(records, by_scenario=True)
    xb = next(r for r in split if r["cell"] == "x" and r["scenario"] == "b")
    assert xb["paired_n"] == 2 and xb["paired_ds_diff"] == pytest.approx((-30 - 84) / 2)  # the oracle of scenario b
    alone = summarize(recs("x", "surrogate", [90, 100, 60, 16]))
    assert alone[0]["paired_role"] == "no reference" and alone[0]["paired_n"] is None


def test_report_closed_loop_table_pairs_with_the_oracle_row() -> None:
    from reports.loaders import load_inputs
    from reports.tables import closed_loop_table

    rows = closed_loop_table(load_inputs([Path(__file__).parent / "fixtures" / "reports" / "suite_sim"]).suites).rows
    oracle = next(r for r in rows if r["perception"].startswith("oracle"))
    other = next(r for r in rows if not r["perception"].startswith("oracle"))
    assert oracle["paired_reference_txt"] == "(reference)"
    assert other["paired_reference"] == "oracle (gt) clean" and other["paired_n"] == 2
    assert other["paired_ds_diff_txt"] is not None


def test_small_suite_run_carries_the_paired_fields(tmp_path: Path) -> None:
    from bevcontract import records
    from bevcar.suite import main

    suite = tmp_path / "mini.yaml"
    suite.write_text(json.dumps({"name": "mini", "scenarios": ["stopped_vehicle"], "seeds": [0, 1]}))
    out = tmp_path / "out"
    argv = [str(suite), "--perception", "surrogate", "--corruption", "night", "--severity", "3", "--duration-s", "4", "--out", str(out)]
    assert main(argv) == 0
    rows = json.loads((out / "summary.json").read_text())
    assert [r["paired_role"] for r in rows] == ["reference", "compared"]
    cell = rows[1]
    assert cell["paired_reference"] == "oracle" and cell["paired_n"] == 2 and cell["paired_unmatched"] == 0
    for key in ("paired_ds_diff", "paired_ds_diff_ci", "paired_ds_sd", "paired_ds_n_needed", "paired_ds_n_needed_target",
                "paired_collision_events", "paired_km", "paired_collision_ratio", "paired_collision_ratio_ci",
                "paired_collision_n_needed", "paired_collision_n_needed_target"):
        assert key in cell, key
    eps = [r for r in records.read(out / "episodes.jsonl").records]
    by = {(r["perception"], r["seed"]): r["driving_score"] for r in eps}
    want = np.mean([by[("surrogate", s)] - by[("oracle", s)] for s in (0, 1)])
    assert cell["paired_ds_diff"] == pytest.approx(want)
    md = (out / "summary.md").read_text()
    for header in ("| vs ", "DS diff [95% CI]", "pairs for 5 DS", "coll. ratio [95% CI]", "episodes for ratio 2"):
        assert header in md, header
    assert "Reference cell ('vs'): the run's oracle cell" in md and "normal approximation" in md
