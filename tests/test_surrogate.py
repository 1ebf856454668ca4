"""The surrogate perception error model: contract, determinism, fitted parameters, speed."""

from __future__ import annotations

import json
import time
from importlib import resources

import numpy as np
import pytest

from bevcar.contract import BEVTarget
from metrics.iou import IoUAccumulator
from sim.closedloop.perception import SurrogateProvider, make_provider
from sim.closedloop.surrogate import PAPER_TARGETS, PROFILES, SurrogatePEM, dataset_iou, load_params


def _targets(n: int = 30, seed: int = 0) -> list[BEVTarget]:
    """Synthetic GT: a road band, dividers, and car blobs at all ranges."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        m = np.zeros((7, 200, 200), np.uint8)
        m[0, :, 85:115] = 1
        m[6, :, 99:101] = 1
        m[2, 140:148, 85:115] = 1
        v = np.zeros((200, 200), np.uint8)
        for _ in range(12):
            r, c = int(rng.integers(5, 190)), int(rng.integers(86, 110))
            v[r : r + 9, c : c + 4] = 1
        out.append(BEVTarget(vehicle=v, map=m, valid=np.ones((200, 200), np.uint8)))
    return out


def test_params_json_has_every_profile_condition_and_a_fit_report() -> None:
    data = json.loads(resources.files("sim.closedloop").joinpath("surrogate_params.json").read_text())
    for prof in PROFILES:
        for cond in ("day", "rain", "night"):
            p = load_params(prof, cond)
            assert len(p["miss"]) == 3 and p["map_range_m"] > 0
    cells = {(r["profile"], r["cell"]) for r in data["report"]}
    for prof in PROFILES:
        for ring in PAPER_TARGETS[prof]["rings"]:
            assert (prof, f"vehicle {ring}") in cells
        for cond in ("day", "rain", "night"):
            assert (prof, f"{cond} vehicle") in cells and (prof, f"{cond} map") in cells
    for r in data["report"]:
        assert abs(r["achieved"] - r["target"]) < 8.0, r


def test_output_contract_and_determinism() -> None:
    t = _targets(1)[0]
    a, b = SurrogatePEM(load_params()), SurrogatePEM(load_params())
    a.reset(np.random.default_rng(7))
    b.reset(np.random.default_rng(7))
    pa, pb = a.apply(t), b.apply(t)
    assert pa.dtype == np.float32 and pa.shape == (8, 200, 200)
    assert 0.0 <= pa.min() and pa.max() <= 1.0
    np.testing.assert_array_equal(pa, pb)
    assert not np.shares_memory(pa, a.apply(t))


def test_error_ordering_camera_only_worse_and_night_map_worse() -> None:
    ts = _targets()

    def iou(profile: str, cond: str) -> dict[str, float]:
        pem = SurrogatePEM(load_params(profile, cond))
        pem.reset(np.random.default_rng(0))
        return dataset_iou([pem.apply(t) for t in ts], ts)

    fus, cam = iou("bevcar", "day"), iou("camera-only", "day")
    assert cam["vehicle_35-50m"] < fus["vehicle_35-50m"]
    assert fus["vehicle_0-20m"] > fus["vehicle_35-50m"]
    assert iou("bevcar", "night")["map"] < fus["map"]


def test_fast_enough_for_closed_loop() -> None:
    t = _targets(1)[0]
    prov = make_provider("surrogate", condition="rain")
    assert isinstance(prov, SurrogateProvider) and not prov.needs_sensors
    prov.reset(0)
    prov.perceive(None, t, None)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    for _ in range(50):
        prov.perceive(None, t, None)  # type: ignore[arg-type]
    assert (time.perf_counter() - t0) / 50 < 0.02


def test_unknown_profile_or_condition() -> None:
    with pytest.raises(ValueError, match="profile"):
        load_params("lidar")
    with pytest.raises(ValueError, match="condition"):
        load_params("bevcar", "snow")


def test_calibration_scores_with_the_official_dataset_iou() -> None:
    ts = _targets(8)
    pem = SurrogatePEM(load_params())
    pem.reset(np.random.default_rng(3))
    preds = [pem.apply(t) for t in ts]
    acc = IoUAccumulator()
    for p, t in zip(preds, ts):
        acc.update(p, t, "day")
    res = acc.result()
    got = dataset_iou(preds, ts)
    assert got["vehicle"] == pytest.approx(res["vehicle_iou"])
    assert got["vehicle_35-50m"] == pytest.approx(res["vehicle_iou_rings"]["35-50m"])
    assert got["map"] == pytest.approx(res["map_miou_official"])
