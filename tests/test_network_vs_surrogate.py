"""benchmarks/network_vs_surrogate.compare: pairing, common episodes, intervals and the verdict."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "network_vs_surrogate.py"
_spec = importlib.util.spec_from_file_location("network_vs_surrogate", _PATH)
assert _spec is not None and _spec.loader is not None
nvs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(nvs)


def _ep(cell: str, seed: int, *, ds: float, collision: bool = False, missed: int = 0, phantom: int = 0,
        status: str = "ok", scenario: str = "stopped_vehicle") -> dict[str, Any]:
    return {
        "cell": cell, "scenario": scenario, "seed": seed, "status": status, "perception": "surrogate",
        "driving_score": ds, "route_completion": 1.0, "success": not collision, "collision": collision,
        "collision_at_fault": collision, "distance_km": 0.5, "missed_events": missed, "phantom_events": phantom,
    }


def test_identical_cells_agree_and_their_paired_difference_is_zero() -> None:
    recs = [_ep(f"{side}-a", s, ds=60.0 + s, collision=s % 3 == 0, missed=s % 2) for s in range(12) for side in ("net", "sur")]
    (row,) = nvs.compare(recs, ["a"])
    assert row["episodes"] == 12 and row["scenarios"] == ["stopped_vehicle"]
    assert row["network"] == row["surrogate"]
    assert all(row["agree"].values())
    assert row["ds_diff"][0] == pytest.approx(0.0) and row["ds_diff"][1] == pytest.approx(0.0)
    assert row["network"]["collisions_per_100ep_events"] == 4
    assert row["network"]["collisions_per_100ep"][0] == pytest.approx(100.0 * 4 / 12)


def test_a_clear_difference_is_flagged_and_only_common_ok_episodes_count() -> None:
    recs = []
    for s in range(30):
        recs.append(_ep("net-b", s, ds=95.0, missed=0))
        recs.append(_ep("sur-b", s, ds=20.0, collision=True, missed=4))
    recs.append(_ep("net-b", 30, ds=95.0))  # no surrogate twin: left out
    recs.append(_ep("net-b", 31, ds=95.0))
    recs.append(_ep("sur-b", 31, ds=10.0, status="failed"))  # failed on one side: left out
    recs.append(_ep("sur-b", 0, ds=50.0, collision=False, missed=0))  # a redone episode: the last record counts
    (row,) = nvs.compare(recs, ["b"])
    assert row["episodes"] == 30
    assert row["surrogate"]["collisions_per_100ep_events"] == 29
    assert row["agree"]["driving_score"] is False and row["agree"]["collisions_per_100ep"] is False
    assert row["agree"]["missed_per_km"] is False
    assert row["agree"]["phantom_per_km"] is True  # 0 vs 0 events: both intervals start at 0
    lo, hi = row["ds_diff"][1:]
    assert lo > 0 and row["ds_diff"][0] == pytest.approx((95.0 - 50.0 + 29 * 75.0) / 30)
    md = nvs.to_markdown([row])
    assert "**" in md  # cells whose intervals do not overlap are marked


def test_a_pair_without_common_episodes_has_no_statistics() -> None:
    (row,) = nvs.compare([_ep("net-c", 0, ds=1.0)], ["c"])
    assert row["episodes"] == 0 and "network" not in row


def test_overlap_is_undefined_for_undefined_intervals() -> None:
    assert nvs.overlap((1.0, 0.5, 1.5), (2.0, 1.4, 2.5)) is True
    assert nvs.overlap((1.0, 0.5, 1.0), (2.0, 1.4, 2.5)) is False
    assert nvs.overlap((1.0, math.nan, 1.5), (2.0, 1.4, 2.5)) is None
