"""Hand-checkable scenarios for metrics.iou (official IoU rules and robustness metrics)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from metrics import iou as M
from metrics import robustness as R
from bevcontract import DEFAULT_GRID, MAP_CLASSES, BEVGrid, BEVTarget, ring_masks

TINY = BEVGrid(Z=2, X=2)  # 2 x 2 cells of 50 m; rings degenerate but valid
SMALL = BEVGrid(Z=10, X=10)  # 10 m cells: 0-20 m = [3:7], 20-35 m = [1:9] minus that


def make_target(zx: tuple[int, int], vehicle=None, valid=None, map_=None) -> BEVTarget:
    z, x = zx
    veh = np.zeros((z, x), np.uint8) if vehicle is None else np.asarray(vehicle, np.uint8)
    val = np.ones((z, x), np.uint8) if valid is None else np.asarray(valid, np.uint8)
    mp = (
        np.zeros((len(MAP_CLASSES), z, x), np.uint8) if map_ is None else np.asarray(map_, np.uint8)
    )
    return BEVTarget(vehicle=veh, map=mp, valid=val)


def make_probs(zx: tuple[int, int], vehicle=None, map_=None, dtype=np.float32) -> np.ndarray:
    z, x = zx
    p = np.zeros((8, z, x), dtype)
    if vehicle is not None:
        p[7] = vehicle
    if map_ is not None:
        p[:7] = map_
    return p


def veh(i: float, u: float) -> float:
    return 100.0 * i / (u + 1e-4)


# --- vehicle IoU ----------------------------------------------------------------------------------


def test_four_cell_vehicle_iou_by_hand():
    # pred > 0.5: [1, 1, 0, 0] (0.5 is negative); gt [1, 0, 1, 1] -> I = 1, U = 4
    acc = M.IoUAccumulator(TINY)
    acc.update(
        make_probs((2, 2), vehicle=[[0.9, 0.6], [0.2, 0.5]]),
        make_target((2, 2), [[1, 0], [1, 1]]),
        "day",
    )
    r = acc.result()
    assert r["vehicle_iou"] == pytest.approx(veh(1, 4), abs=1e-12)
    assert r["sums"]["all"]["vehicle_intersections"][0] == 1
    assert r["sums"]["all"]["vehicle_unions"][0] == 4


def test_dataset_sums_not_mean_of_frames():
    acc = M.IoUAccumulator(TINY)
    # frame A: one cell, hit exactly -> 100 % on its own
    acc.update(
        make_probs((2, 2), vehicle=[[1, 0], [0, 0]]), make_target((2, 2), [[1, 0], [0, 0]]), "day"
    )
    # frame B: three gt cells, nothing predicted -> 0 % on its own
    acc.update(make_probs((2, 2)), make_target((2, 2), [[0, 1], [1, 1]]), "day")
    got = acc.result()["vehicle_iou"]
    assert got == pytest.approx(veh(1, 4))  # 25 %, not the mean of frames (50 %)
    assert abs(got - 50.0) > 20


def test_valid_mask_excludes_cells():
    probs = make_probs((2, 2), vehicle=[[1, 1], [0, 0]])
    # the false positive at (0, 1) and the missed gt at (1, 0) both lie under valid = 0
    target = make_target((2, 2), vehicle=[[1, 0], [1, 0]], valid=[[1, 0], [0, 1]])
    acc = M.IoUAccumulator(TINY)
    acc.update(probs, target, "day")
    assert acc.result()["vehicle_iou"] == pytest.approx(veh(1, 1))
    # without the mask it would be 1 / 3
    acc2 = M.IoUAccumulator(TINY)
    acc2.update(probs, make_target((2, 2), vehicle=[[1, 0], [1, 0]]), "day")
    assert acc2.result()["vehicle_iou"] == pytest.approx(veh(1, 3))


def test_valid_mask_does_not_apply_to_map():
    map_gt = np.zeros((7, 2, 2))
    map_gt[0, 0, 1] = 1
    target = make_target((2, 2), valid=np.zeros((2, 2)), map_=map_gt)
    acc = M.IoUAccumulator(TINY)
    acc.update(make_probs((2, 2), map_=map_gt), target, "day")
    assert acc.result()["map_iou"]["drivable_area"] == pytest.approx(100 * 1 / (1 + 1e-4))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_threshold_edges(dtype):
    above_half = np.nextafter(dtype(0.5), dtype(1))
    below_04 = np.nextafter(dtype(0.4), dtype(0))
    gt_all = np.ones((2, 2))
    map_p = np.zeros((7, 2, 2), dtype)
    map_p[:, 0, 0] = dtype(0.4)  # exactly 0.4: positive for map
    map_p[:, 0, 1] = below_04  # just below: negative
    p = make_probs((2, 2), vehicle=[[0.5, above_half], [0.5, 0.5]], map_=map_p, dtype=dtype)
    map_gt = np.ones((7, 2, 2))
    acc = M.IoUAccumulator(TINY)
    acc.update(p, make_target((2, 2), vehicle=gt_all, map_=map_gt), "day")
    s = acc.result()["sums"]["all"]
    assert s["vehicle_intersections"][0] == 1  # only the value above 0.5 counts
    assert s["map_tp"] == [1] * 7 and s["map_fn"] == [3] * 7


def test_logits_flag():
    logit = np.zeros((8, 2, 2), np.float32)  # sigmoid(0) = 0.5 -> vehicle negative, map positive
    logit[7, 0, 0] = 3.0
    logit[7, 1, 1] = -200.0  # must not overflow to NaN
    target = make_target((2, 2), vehicle=[[1, 1], [0, 0]], map_=np.ones((7, 2, 2)))
    acc = M.IoUAccumulator(TINY)
    acc.update(logit, target, "day", logits=True)
    s = acc.result()["sums"]["all"]
    assert s["vehicle_intersections"][0] == 1 and s["vehicle_unions"][0] == 2
    assert s["map_tp"] == [4] * 7
    with pytest.raises(ValueError, match="logits=True"):
        M.IoUAccumulator(TINY).update(logit, target, "day")


# --- map IoU --------------------------------------------------------------------------------------


def test_map_iou_per_sample_eps_and_both_means():
    gt = np.zeros((7, 2, 2))
    pred = np.zeros((7, 2, 2))
    # classes 0..5 perfect on one cell; class 6 (lane_divider) present but never predicted
    gt[:, 0, 0] = 1
    pred[:6, 0, 0] = 1
    acc = M.IoUAccumulator(TINY)
    for _ in range(2):
        acc.update(make_probs((2, 2), map_=pred), make_target((2, 2), map_=gt), "day")
    r = acc.result()
    perfect = 100 * 2 / (2 + 2 * 1e-4)  # 1e-4 per sample
    assert r["map_iou"]["drivable_area"] == pytest.approx(perfect, abs=1e-12)
    assert r["map_iou"]["lane_divider"] == 0.0
    assert r["map_miou"] == pytest.approx(6 * perfect / 7)  # ours: all seven classes
    assert r["map_miou_official"] == pytest.approx(perfect)  # official: skips the zero class
    assert r["map_n_nonzero"] == 6


def test_map_tp_fp_fn_by_hand():
    gt = np.zeros((7, 2, 2))
    pred = np.zeros((7, 2, 2))
    gt[3] = [[1, 1], [1, 0]]
    pred[3] = [[1, 1], [0, 1]]  # TP 2, FP 1, FN 1
    acc = M.IoUAccumulator(TINY)
    acc.update(make_probs((2, 2), map_=pred), make_target((2, 2), map_=gt), "day")
    r = acc.result()
    assert r["map_iou"]["walkway"] == pytest.approx(100 * 2 / (4 + 1e-4))
    s = r["sums"]["all"]
    assert (s["map_tp"][3], s["map_fp"][3], s["map_fn"][3]) == (2, 1, 1)


def test_mean_map_iou_rules():
    assert M.mean_map_iou([70, 0, 0, 0, 0, 0, 0]) == pytest.approx(10.0)
    assert M.mean_map_iou([70, 0, 0, 0, 0, 0, 0], official=True) == pytest.approx(70.0)
    assert M.mean_map_iou([0] * 7, official=True) == 0.0
    with pytest.raises(ValueError):
        M.mean_map_iou([])


# --- rings and conditions -------------------------------------------------------------------------


def test_rings_partition_the_grid_and_match_official_slices():
    rings = ring_masks(DEFAULT_GRID)
    total = sum(m.astype(int) for m in rings.values())
    assert np.all(total == 1)
    inner = np.zeros((200, 200), bool)
    inner[60:140, 60:140] = True
    assert np.array_equal(rings["0-20m"], inner)
    mid = np.zeros((200, 200), bool)
    mid[30:170, 30:170] = True
    assert np.array_equal(rings["20-35m"], mid & ~inner)


def test_ring_iou_counts_each_ring_separately():
    z = x = 10
    gt = np.zeros((z, x))
    pred = np.zeros((z, x))
    gt[5, 5] = pred[5, 5] = 1  # 0-20 m: hit
    gt[1, 1] = 1  # 20-35 m: miss
    pred[0, 0] = 1  # 35-50 m (corner): false positive
    acc = M.IoUAccumulator(SMALL)
    acc.update(make_probs((z, x), vehicle=pred), make_target((z, x), vehicle=gt), "day")
    r = acc.result()
    assert r["vehicle_iou_rings"] == pytest.approx(
        {"0-20m": veh(1, 1), "20-35m": 0.0, "35-50m": 0.0}
    )
    s = r["sums"]["all"]
    assert s["vehicle_intersections"] == [1, 1, 0, 0]
    assert s["vehicle_unions"] == [3, 1, 1, 1]
    assert r["vehicle_iou"] == pytest.approx(veh(1, 3))


def test_conditions_split_and_all_sums():
    acc = M.IoUAccumulator(TINY)
    hit = (make_probs((2, 2), vehicle=[[1, 0], [0, 0]]), make_target((2, 2), [[1, 0], [0, 0]]))
    miss = (make_probs((2, 2)), make_target((2, 2), [[1, 1], [0, 0]]))
    acc.update(*hit, "day")
    acc.update(*miss, "night")
    r = acc.result()
    assert r["n_frames"] == 2
    assert r["conditions"]["day"]["vehicle_iou"] == pytest.approx(veh(1, 1))
    assert r["conditions"]["night"]["vehicle_iou"] == 0.0
    assert r["conditions"]["night"]["n_frames"] == 1
    assert r["conditions"]["rain"]["vehicle_iou"] is None  # no rain frame
    assert r["conditions"]["rain"]["map_miou"] is None
    assert r["vehicle_iou"] == pytest.approx(veh(1, 3))
    with pytest.raises(ValueError, match="condition"):
        acc.update(*hit, "fog")


# --- merge, serialisation, oracle, bootstrap ------------------------------------------------------


def random_frames(n: int, seed: int, zx=(10, 10)):
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        p = rng.random((8, *zx)).astype(np.float32)
        t = make_target(
            zx,
            vehicle=rng.random(zx) < 0.3,
            valid=rng.random(zx) < 0.9,
            map_=rng.random((7, *zx)) < 0.4,
        )
        frames.append((p, t, ("day", "rain", "night")[k % 3], f"scene-{k % 4}"))
    return frames


def test_merge_equals_one_shot_and_json_roundtrip():
    frames = random_frames(9, seed=1)
    one = M.IoUAccumulator(SMALL, oracle=True)
    a = M.IoUAccumulator(SMALL, oracle=True)
    b = M.IoUAccumulator(SMALL, oracle=True)
    for k, (p, t, c, s) in enumerate(frames):
        one.update(p, t, c, scene=s)
        (a if k < 4 else b).update(p, t, c, scene=s)
    merged = a.merge(b).result()
    ref = one.result()
    assert merged == ref
    text = json.dumps(ref, allow_nan=False)  # JSON-serialisable, no NaN
    back = M.IoUAccumulator.from_result(json.loads(text))
    assert back.result() == ref
    # a shard reloaded from JSON merges with a live one
    c = M.IoUAccumulator(SMALL, oracle=True)
    d = M.IoUAccumulator(SMALL, oracle=True)
    for k, (p, t, cond, s) in enumerate(frames):
        (c if k % 2 else d).update(p, t, cond, scene=s)
    reloaded = M.IoUAccumulator.from_result(json.loads(json.dumps(d.result())))
    assert reloaded.merge(c).result() == ref


def test_merge_rejects_mismatches():
    with pytest.raises(ValueError, match="oracle"):
        M.IoUAccumulator(SMALL, oracle=True).merge(M.IoUAccumulator(SMALL))
    with pytest.raises(ValueError, match="grids"):
        M.IoUAccumulator(SMALL).merge(M.IoUAccumulator(TINY))
    with pytest.raises(ValueError, match="raw sums"):
        M.IoUAccumulator.from_result({"vehicle_iou": 3.0})


def test_oracle_table_best_threshold():
    gt = np.zeros((7, 2, 2))
    gt[0] = [[1, 1], [0, 0]]
    p = np.zeros((7, 2, 2))
    p[0] = [[0.62, 0.9], [0.58, 0.1]]  # perfect iff 0.58 < t <= 0.62 -> first such t is 0.60
    acc = M.IoUAccumulator(TINY, oracle=True)
    acc.update(make_probs((2, 2), map_=p), make_target((2, 2), map_=gt), "day")
    o = acc.result()["oracle"]
    assert o["thresholds"] == [0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8]
    assert o["best_threshold"]["drivable_area"] == 0.6
    assert o["best_iou"]["drivable_area"] == pytest.approx(100 * 2 / (2 + 1e-4))
    # the 0.4 column is the primary table
    assert o["iou"]["drivable_area"][3] == pytest.approx(acc.result()["map_iou"]["drivable_area"])
    assert o["best_miou"] == pytest.approx(o["best_iou"]["drivable_area"] / 7)
    assert o["best_miou_official"] == pytest.approx(o["best_iou"]["drivable_area"])


def test_scene_bootstrap():
    acc = M.IoUAccumulator(SMALL)
    for p, t, c, s in random_frames(8, seed=2):
        acc.update(p, t, c, scene=s)
    ci = acc.scene_bootstrap(n_resamples=200, seed=3)
    assert ci == acc.scene_bootstrap(n_resamples=200, seed=3)  # seeded, deterministic
    r = acc.result()
    lo, hi = ci["vehicle_iou"]
    assert lo <= hi and lo - 15 < r["vehicle_iou"] < hi + 15
    assert set(ci) >= {"vehicle_iou", "vehicle_iou_0-20m", "map_miou", "map_miou_official"}
    # identical scenes -> a zero-width interval at the point estimate
    same = M.IoUAccumulator(SMALL)
    p, t, c, _ = random_frames(1, seed=4)[0]
    for s in ("a", "b", "c"):
        same.update(p, t, c, scene=s)
    lo, hi = same.scene_bootstrap(n_resamples=50)["vehicle_iou"]
    assert lo == pytest.approx(hi) == pytest.approx(same.result()["vehicle_iou"])
    with pytest.raises(ValueError, match="scene"):
        M.IoUAccumulator(SMALL).scene_bootstrap()


def test_input_errors_name_the_problem():
    acc = M.IoUAccumulator(TINY)
    t = make_target((2, 2))
    with pytest.raises(ValueError, match="shape"):
        acc.update(np.zeros((7, 2, 2), np.float32), t, "day")
    with pytest.raises(ValueError, match="grid"):
        acc.update(np.zeros((8, 3, 3), np.float32), t, "day")
    with pytest.raises(ValueError, match="floating"):
        acc.update(np.zeros((8, 2, 2), np.uint8), t, "day")
    bad = np.zeros((8, 2, 2), np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        acc.update(bad, t, "day")
    with pytest.raises(ValueError, match=r"BEVTarget\.map"):
        acc.update(np.zeros((8, 2, 2), np.float32), BEVTarget(t.vehicle, t.map[:3], t.valid), "day")


def test_full_grid_frame_is_fast_enough_and_consistent():
    rng = np.random.default_rng(0)
    p = rng.random((8, 200, 200)).astype(np.float32)
    t = make_target(
        (200, 200),
        rng.random((200, 200)) < 0.1,
        rng.random((200, 200)) < 0.95,
        rng.random((7, 200, 200)) < 0.3,
    )
    acc = M.IoUAccumulator(oracle=True)
    acc.update(p, t, "rain")
    r = acc.result()
    s = r["sums"]["all"]
    assert sum(s["vehicle_intersections"][1:]) == s["vehicle_intersections"][0]
    assert sum(s["vehicle_unions"][1:]) == s["vehicle_unions"][0]
    f = M.frame_iou(p, t)
    assert f["vehicle_iou"] == pytest.approx(r["vehicle_iou"], rel=1e-6)
    assert f["map_iou_walkway"] == pytest.approx(r["map_iou"]["walkway"], rel=1e-6)


# --- per-frame helper -----------------------------------------------------------------------------


def test_frame_iou_nan_on_empty_and_corridor_counts():
    z = x = 10
    gt = np.zeros((z, x))
    pred = np.zeros((z, x))
    gt[5, 4:6] = 1
    pred[5, 5:7] = 1  # I = 1 at (5,5), FP at (5,6), FN at (5,4)
    corridor = np.zeros((z, x), bool)
    corridor[:, 5:] = True  # contains the hit and the FP, not the FN
    f = M.frame_iou(
        make_probs((z, x), vehicle=pred), make_target((z, x), vehicle=gt), corridor=corridor
    )
    assert f["vehicle_iou"] == pytest.approx(100 / 3)
    assert f["vehicle_i"] == 1 and f["vehicle_u"] == 3
    assert f["corridor_iou"] == pytest.approx(50.0)
    assert f["corridor_fp_cells"] == 1 and f["corridor_fn_cells"] == 0
    assert math.isnan(f["vehicle_iou_35-50m"])  # nothing there: undefined, not 0
    assert math.isnan(f["map_miou"])  # no map anywhere
    with pytest.raises(ValueError, match="corridor"):
        M.frame_iou(make_probs((z, x)), make_target((z, x)), corridor=np.ones((3, 3), bool))


# --- robustness metrics ---------------------------------------------------------------------------

MODEL = {"fog": {1: 60.0, 2: 50.0}, "snow": {1: 70.0, 2: 40.0}}
BASE = {"fog": {1: 70.0, 2: 60.0}, "snow": {1: 70.0, 2: 50.0}}


def test_ce_and_mce_worked_example():
    ce = R.corruption_error(MODEL, BASE)
    # fog: (40 + 50) / (30 + 40); snow: (30 + 60) / (30 + 50)
    assert ce["fog"] == pytest.approx(100 * 90 / 70)
    assert ce["snow"] == pytest.approx(100 * 90 / 80)
    assert R.mce(MODEL, BASE) == pytest.approx((100 * 90 / 70 + 100 * 90 / 80) / 2)
    assert R.mce(BASE, BASE) == pytest.approx(100.0)  # the baseline scores 100 % by definition
    assert R.mce(MODEL, BASE, corruptions=["fog"]) == pytest.approx(100 * 90 / 70)
    frac = {c: {s: v / 100 for s, v in d.items()} for c, d in MODEL.items()}
    frac_b = {c: {s: v / 100 for s, v in d.items()} for c, d in BASE.items()}
    assert R.mce(frac, frac_b, max_score=1.0) == pytest.approx(R.mce(MODEL, BASE))


def test_relative_ce_rr_drop_rra_worked_example():
    # model clean 80, baseline clean 75; fog drops: model 20 + 30 = 50, baseline 5 + 15 = 20
    rce = R.relative_corruption_error(MODEL, 80.0, BASE, 75.0)
    assert rce["fog"] == pytest.approx(250.0)
    rr = R.resilience_rate(MODEL, 80.0)
    assert rr["fog"] == pytest.approx(100 * (60 / 80 + 50 / 80) / 2)
    assert rr["snow"] == pytest.approx(100 * (70 / 80 + 40 / 80) / 2)
    assert R.mrr(MODEL, 80.0) == pytest.approx((rr["fog"] + rr["snow"]) / 2)
    drop = R.relative_drop(MODEL, 80.0)
    assert drop["fog"] == pytest.approx({1: 25.0, 2: 37.5})
    assert R.mean_relative_drop(MODEL, 80.0)["fog"] == pytest.approx(100 - rr["fog"])
    rra = R.relative_robustness_accuracy(MODEL, BASE)
    assert rra["fog"] == pytest.approx(100 * (110 / 130 - 1))
    assert R.mrra(BASE, BASE) == pytest.approx(0.0)
    assert R.mpc(MODEL) == pytest.approx((55 + 55) / 2)
    assert R.rpc(MODEL, 80.0) == pytest.approx(100 * 55 / 80)


def test_fusion_gain():
    fusion = {"fog": {1: 60.0, 2: 50.0}, "radar_dropout": {1: 57.0, 3: 45.0}}
    camera = {"fog": {1: 55.0, 2: 52.0}}
    g = R.fusion_gain(fusion, camera, camera_clean=48.8)
    assert g["fog"] == pytest.approx({1: 5.0, 2: -2.0})
    assert g["radar_dropout"] == pytest.approx({1: 57.0 - 48.8, 3: 45.0 - 48.8})
    with pytest.raises(ValueError, match="camera_clean"):
        R.fusion_gain(fusion, camera)


def test_robustness_key_errors():
    with pytest.raises(ValueError, match="lacks"):
        R.corruption_error(MODEL, {"fog": BASE["fog"]})
    with pytest.raises(ValueError, match="severities of 'fog' differ"):
        R.corruption_error(MODEL, {"fog": {1: 70.0}, "snow": BASE["snow"]})
    with pytest.raises(ValueError, match="no scores for corruption"):
        R.mce(MODEL, BASE, corruptions=["rain"])
    with pytest.raises(ValueError, match="zero"):
        R.corruption_error({"fog": {1: 50.0}}, {"fog": {1: 100.0}})
    with pytest.raises(ValueError, match="above max_score"):
        R.corruption_error({"fog": {1: 150.0}}, {"fog": {1: 50.0}})
    with pytest.raises(ValueError, match="clean"):
        R.resilience_rate(MODEL, 0.0)
    with pytest.raises(ValueError, match="non-empty"):
        R.mrr({}, 50.0)
    with pytest.raises(ValueError, match="finite"):
        R.mrr({"fog": {1: math.nan}}, 50.0)
    with pytest.raises(ValueError, match="twice"):
        R.mrr({"fog": {1: 1.0, "1": 2.0}}, 50.0)


def test_json_string_severities_match_int_ones():
    from_json = json.loads(json.dumps(BASE))  # keys became "1", "2"
    assert R.corruption_error(MODEL, from_json) == R.corruption_error(MODEL, BASE)


def test_mean_std_and_summary():
    m, s = R.mean_std([1.0, 2.0, 3.0])
    assert (m, s) == pytest.approx((2.0, 1.0))
    assert R.mean_std([4.0]) == (4.0, 0.0)
    summary = R.robustness_summary(MODEL, 80.0, baseline_scores=BASE, baseline_clean=75.0)
    assert summary["mce"] == pytest.approx(R.mce(MODEL, BASE))
    assert summary["per_corruption"]["fog"]["rel_ce"] == pytest.approx(250.0)
    assert summary["per_corruption"]["fog"]["mean"] == pytest.approx(55.0)
    json.dumps(summary, allow_nan=False)


def test_custom_rings_must_be_given_again_on_reload():
    rings = {name: m for name, m in ring_masks(SMALL).items()}
    acc = M.IoUAccumulator(SMALL, rings=rings)
    p, t, c, _ = random_frames(1, seed=5)[0]
    acc.update(p, t, c)
    res = json.loads(json.dumps(acc.result()))
    with pytest.raises(ValueError, match="rings="):
        M.IoUAccumulator.from_result(res)
    assert M.IoUAccumulator.from_result(res, rings=rings).result() == acc.result()
    with pytest.raises(ValueError, match="named"):
        M.IoUAccumulator(SMALL, rings={"near": rings["0-20m"]})


def test_rows_feed_the_table_writer():
    from reports.format import Table, to_markdown

    acc = M.IoUAccumulator(TINY)
    acc.update(
        make_probs((2, 2), vehicle=[[1, 0], [0, 0]]), make_target((2, 2), [[1, 0], [0, 0]]), "day"
    )
    rows = M.iou_rows(acc.result(), per_class=False)
    assert [r["split"] for r in rows] == ["ALL", "DAY", "RAIN", "NIGHT"]
    assert rows[2]["vehicle"] is None and rows[1]["frames"] == 1
    md = to_markdown(Table.from_rows(rows, decimals=1))
    assert md.splitlines()[2].startswith("| ALL   |      1 |   100.0 |")
    summary = R.robustness_summary(MODEL, 80.0, baseline_scores=BASE, baseline_clean=75.0)
    rrows = R.robustness_rows(summary)
    assert [r["corruption"] for r in rrows] == ["fog", "snow", "mean"]
    assert rrows[-1]["ce"] == pytest.approx(summary["mce"])
    assert rrows[-1]["drop"] == pytest.approx(100 - summary["mrr"])
    with pytest.raises(ValueError, match=r"IoUAccumulator\.result"):
        M.iou_rows({"vehicle": 1})


def test_precision_counts_predicted_cells_per_ring_and_tolerates_older_sums():
    z = x = 10
    gt = np.zeros((z, x))
    pred = np.zeros((z, x))
    gt[5, 5] = pred[5, 5] = 1  # 0-20 m: hit
    pred[5, 6] = 1  # 0-20 m: false positive next to it
    gt[1, 1] = 1  # 20-35 m: miss, nothing predicted there
    pred[0, 0] = 1  # 35-50 m (corner): false positive
    valid = np.ones((z, x))
    valid[0, 0] = 0  # ... but outside the valid mask: not counted
    acc = M.IoUAccumulator(SMALL)
    acc.update(make_probs((z, x), vehicle=pred), make_target((z, x), vehicle=gt, valid=valid), "day")
    r = acc.result()
    assert r["sums"]["all"]["vehicle_predicted"] == [2, 2, 0, 0]
    assert r["vehicle_precision"] == pytest.approx(50.0)
    assert r["vehicle_precision_rings"] == {"0-20m": pytest.approx(50.0), "20-35m": None, "35-50m": None}
    # counts stored before predicted cells were recorded: IoU as before, precision unknown,
    # and merging them into new counts keeps it unknown rather than silently wrong
    old = {g: {k: v for k, v in d.items() if k != "vehicle_predicted"} for g, d in r["sums"].items()}
    back = M.IoUAccumulator.from_result({"sums": old, "settings": r["settings"]})
    assert back.result()["vehicle_iou"] == pytest.approx(r["vehicle_iou"])
    assert back.result()["vehicle_precision"] is None
    assert acc.merge(back).result()["vehicle_precision"] is None


def test_phantoms_are_blobs_clear_of_every_true_vehicle_counted_by_ring_road_and_size():
    zx = (DEFAULT_GRID.Z, DEFAULT_GRID.X)
    gt = np.zeros(zx)
    pred = np.zeros(zx)
    gt[100:109, 98:102] = 1
    pred[101:110, 98:102] = 1  # the true car, shifted by a cell: not a phantom
    pred[100:103, 103:105] = 1  # one cell beside it (within the 2-cell clearance): boundary error
    pred[90:92, 90:92] = 1  # 0-20 m, on the road: a 4-cell phantom
    pred[10:13, 10:13] = 1  # 35-50 m (corner), off the road: a 9-cell phantom
    mp = np.zeros((len(MAP_CLASSES), *zx))
    mp[0, 80:120, :] = 1  # drivable band through the centre
    acc = M.IoUAccumulator()
    acc.update(make_probs(zx, vehicle=pred), make_target(zx, vehicle=gt, map_=mp), "day")
    acc.update(make_probs(zx), make_target(zx, map_=mp), "day")  # an empty second frame
    r = acc.result()
    assert r["sums"]["all"]["vehicle_phantoms"] == [[2, 1, 0, 1], [1, 1, 0, 0], [13, 4, 0, 9]]
    ph = r["vehicle_phantoms"]
    assert ph["per_frame"] == 1.0 and ph["per_frame_rings"] == {"0-20m": 0.5, "20-35m": 0.0, "35-50m": 0.5}
    assert ph["on_drivable"] == 0.5 and ph["on_drivable_rings"]["20-35m"] is None
    assert ph["cells_per_blob"] == 6.5
    # older counts without phantoms: None, also after merging with new ones
    old = {g: {k: v for k, v in d.items() if k != "vehicle_phantoms"} for g, d in r["sums"].items()}
    back = M.IoUAccumulator.from_result({"sums": old, "settings": r["settings"]})
    assert back.result()["vehicle_phantoms"] is None and acc.merge(back).result()["vehicle_phantoms"] is None


def test_true_vehicles_count_as_found_when_any_cell_is_predicted_by_centroid_ring():
    zx = (DEFAULT_GRID.Z, DEFAULT_GRID.X)
    gt = np.zeros(zx)
    pred = np.zeros(zx)
    gt[100:109, 98:102] = 1  # 0-20 m: found by one predicted cell (cell recall 1/36)
    pred[104, 99] = 1
    gt[40:49, 98:102] = 1  # 20-35 m ahead (~28 m): missed, a prediction 2 cells beside it does not count
    pred[40:49, 104:106] = 1
    gt[5:14, 5:9] = 1  # 35-50 m (corner, as the phantom test's): missed
    valid = np.ones(zx)
    gt[150:159, 98:102] = 1  # behind, 0-20 m, but not visible (outside valid): not a true object
    valid[150:159, 98:102] = 0
    acc = M.IoUAccumulator()
    acc.update(make_probs(zx, vehicle=pred), make_target(zx, vehicle=gt, valid=valid), "day")
    r = acc.result()
    assert r["sums"]["all"]["vehicle_objects"] == [[3, 1, 1, 1], [1, 1, 0, 0]]
    assert r["vehicle_object_recall"] == pytest.approx(100 / 3)
    assert r["vehicle_object_recall_rings"] == {"0-20m": 100.0, "20-35m": 0.0, "35-50m": 0.0}
    acc.update(make_probs(zx), make_target(zx), "day")  # a frame without vehicles changes nothing
    assert acc.result()["vehicle_object_recall_rings"]["0-20m"] == 100.0
    # older counts without objects: None, also after merging with new ones
    old = {g: {k: v for k, v in d.items() if k != "vehicle_objects"} for g, d in r["sums"].items()}
    back = M.IoUAccumulator.from_result({"sums": old, "settings": r["settings"]})
    assert back.result()["vehicle_object_recall"] is None and acc.merge(back).result()["vehicle_object_recall"] is None
