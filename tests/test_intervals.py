"""Open-loop intervals (metrics.intervals): the scene bootstrap recomputes the dataset-level IoU
from the drawn scenes' counts, pairs the runs of a model, and says n/a where it cannot bound."""

from __future__ import annotations

import numpy as np
import pytest

from metrics.intervals import (
    mce_interval,
    open_loop_intervals,
    percentile_ci,
    replicates,
    resample_indices,
    scene_counts,
)
from metrics.iou import MAP_EPS_PER_SAMPLE, VEHICLE_EPS
from metrics.robustness import mce


def _block(i: int, u: int, tp: int = 0, fp: int = 0, fn: int = 0) -> dict:
    return {"n_frames": 1, "vehicle_intersections": [i, 0, 0, 0], "vehicle_unions": [u, 0, 0, 0],
            "map_tp": [tp] + [0] * 6, "map_fp": [fp] + [0] * 6, "map_fn": [fn] + [0] * 6}  # fmt: skip


def test_a_replicate_is_the_dataset_iou_of_the_drawn_scenes() -> None:
    frames = [("a", _block(10, 20, 5, 5, 0)), ("a", _block(0, 10)), ("b", _block(30, 40, 1, 0, 3))]
    c = scene_counts(frames, ["a", "b"])
    idx = np.array([[0, 0], [1, 1], [0, 1]])
    rp = replicates(c, idx)
    # scene a twice: 2*10 / (2*30); scene b twice: 60 / 80; both: 40 / 70 (official epsilons)
    want = [100 * 20 / (60 + VEHICLE_EPS), 100 * 60 / (80 + VEHICLE_EPS), 100 * 40 / (70 + VEHICLE_EPS)]
    assert rp["vehicle_iou"] == pytest.approx(want)
    # drivable area over a, a (4 frames): TP 10 / (10 + 10 + 0 + 4 eps); the other classes undefined
    assert rp["map_iou"][0, 0] == pytest.approx(100 * 10 / (20 + 4 * MAP_EPS_PER_SAMPLE))
    assert np.isnan(rp["map_iou"][:, 1:]).all()
    assert rp["map_miou"] == pytest.approx(rp["map_iou"][:, 0])  # mean over the one defined class


def test_paired_drop_of_identical_runs_is_zero_and_intervals_are_seeded() -> None:
    rng = np.random.default_rng(3)
    frames = [(f"s{k % 5}", _block(int(rng.integers(0, 20)), 30, 10, int(rng.integers(0, 9)), 2)) for k in range(20)]
    worse = [(s, {**b, "vehicle_intersections": [b["vehicle_intersections"][0] // 2, 0, 0, 0]}) for s, b in frames]
    runs = {"clean": frames, "same@1": frames, "worse@1": worse}
    per_run, mrr_ci = open_loop_intervals(runs, "clean", {"same@1": ("same", 1), "worse@1": ("worse", 1)})
    assert per_run["same@1"]["drop"]["vehicle_iou"] == [0.0, 0.0]
    lo, hi = per_run["worse@1"]["drop"]["vehicle_iou"]
    assert 0 < lo <= hi  # halving the intersections always costs points, in every replicate
    clean_lo, clean_hi = per_run["clean"]["vehicle_iou"]
    assert clean_hi - clean_lo > hi - lo  # pairing: the drop is tighter than the figure itself
    assert open_loop_intervals(runs, "clean", {"worse@1": ("worse", 1)})[0]["worse@1"] == per_run["worse@1"]
    assert mrr_ci["vehicle_iou"][0] < 100.0 * 0.75  # worse keeps about half: the mean RR sits below


def test_no_interval_from_one_scene_or_mostly_undefined_replicates() -> None:
    one = {"clean": [("a", _block(1, 2)), ("a", _block(3, 4))]}
    assert open_loop_intervals(one, "clean", {}) == ({}, {})
    # vehicles in one scene only: every replicate with it gives the same ratio: n/a, not [x, x]
    frames = [("a", _block(5, 10, 1, 1, 1)), ("b", _block(0, 0, 2, 0, 1)), ("c", _block(0, 0, 3, 1, 0))]
    per_run, _ = open_loop_intervals({"clean": frames}, "clean", {})
    assert per_run["clean"]["vehicle_iou"] is None and per_run["clean"]["n_scenes_with_vehicles"] == 1
    assert per_run["clean"]["map_iou"]["drivable_area"] is not None
    assert percentile_ci(np.array([1.0, np.nan, np.nan, np.nan])) is None
    assert resample_indices(4, 5, seed=1).tolist() == resample_indices(4, 5, seed=1).tolist()


def _lane(tp: int, fp: int, fn: int) -> dict:
    b = _block(5, 10)
    b["map_tp"], b["map_fp"], b["map_fn"] = [0] * 6 + [tp], [0] * 6 + [fp], [0] * 6 + [fn]
    return b


def test_a_figure_that_rises_with_severity_is_flagged_with_its_frames() -> None:
    from metrics.intervals import flag_text, severity_flags

    scenes = [f"s{k}" for k in range(4)]
    # lane divider: 10 % IoU at severity 1 in every scene, 40 % at 3 (frame f2 rises most); the
    # vehicle figure is the same at both severities: never flagged
    low = [(s, f"f{k}", _lane(10, 45, 45)) for k, s in enumerate(scenes)]
    high = [(s, f"f{k}", _lane(60 if k == 2 else 40, 30, 30)) for k, s in enumerate(scenes)]
    flags = severity_flags({"night@1": low, "night@3": high}, {"night@1": ("night", 1), "night@3": ("night", 3)})
    assert [(f["metric"], f["from"], f["to"]) for f in flags] == [("map_miou", "night@1", "night@3"), ("lane_divider", "night@1", "night@3")]
    lane = flags[1]
    assert 0 < lane["rise_ci"][0] <= lane["rise_ci"][1]
    assert lane["frames"][0]["frame_id"] == "f2" and lane["frames"][0]["rise"] == pytest.approx(100 * 60 / 120 - 10)
    assert "lane_divider rises from night@1 to night@3" in flag_text("m", lane)
    # falling with severity, as it should: nothing to flag
    assert severity_flags({"night@1": high, "night@3": low}, {"night@1": ("night", 1), "night@3": ("night", 3)}) == []


def test_mce_interval_is_paired_with_the_baseline_and_brackets_the_point() -> None:
    """The model against itself has mCE 100 in every replicate; against a baseline with twice
    the error the interval sits around the point mCE, and other scenes give no interval."""
    rng = np.random.default_rng(5)
    frames = [(f"s{k % 6}", _block(int(rng.integers(5, 25)), 40, 10, int(rng.integers(0, 9)), 2)) for k in range(24)]
    worse = [(s, {**b, "vehicle_intersections": [b["vehicle_intersections"][0] // 3, 0, 0, 0]}) for s, b in frames]
    mine = {"night@1": frames}
    of = {"night@1": ("night", 1)}
    same = mce_interval(mine, mine, of)
    assert same["vehicle_iou"] == pytest.approx([100.0, 100.0])
    ci = mce_interval(mine, {"night@1": worse}, of)["vehicle_iou"]
    scenes = sorted({s for s, _ in frames})
    point = mce({"night": {1: float(replicates(scene_counts(frames, scenes), np.arange(6)[None])["vehicle_iou"][0])}},
                {"night": {1: float(replicates(scene_counts(worse, scenes), np.arange(6)[None])["vehicle_iou"][0])}})
    assert ci[0] < point < ci[1] < 100.0  # a better model than the baseline: mCE below 100
    other = [(s + "x", b) for s, b in frames]
    assert mce_interval(mine, {"night@1": other}, of) == {}  # not the same frames: no paired interval
