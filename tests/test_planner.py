"""The planner (docs/planner.md) and the driving metrics in closed loop (SUMO, scripted events)."""

from __future__ import annotations

import math

import numpy as np

from bevcontract import DEFAULT_GRID
from sim.closedloop.perception import FunctionProvider
from sim.closedloop.planner import Planner, PlannerConfig, RouteView, SLICE_M, default_ego_T_ref, idm_accel
from bevcar.episodes.episode import run_episode
from bevcar.episodes.spec import EpisodeSpec


def _straight_route(length_m: float = 60.0) -> RouteView:
    s = np.arange(0.0, length_m, SLICE_M)
    return RouteView(np.stack([s, np.zeros_like(s)], 1), 20.0)


def _blob_ahead(ahead_m: float, lateral_m: float = 0.0) -> np.ndarray:
    """(8, 200, 200) BEV with drivable area everywhere and a car-size vehicle blob ``ahead_m`` in front."""
    probs = np.zeros((8, 200, 200), np.float32)
    probs[0] = 1.0
    xy = np.array([[ahead_m + dx, lateral_m + dy, 0.0] for dx in np.arange(0, 4.5, 0.25) for dy in np.arange(-0.9, 0.91, 0.25)])
    rc = DEFAULT_GRID.ego_to_rowcol(xy, default_ego_T_ref())
    r, c = np.floor(rc[:, 0] + 0.5).astype(int), np.floor(rc[:, 1] + 0.5).astype(int)
    probs[7, r, c] = 1.0
    return probs


def test_lead_gap_from_bev_matches_geometry() -> None:
    pl = Planner()
    out = pl.plan(_blob_ahead(25.0), _straight_route(), 10.0)
    # gap from the front bumper (rear axle + 1.0 + 4.084 / 2 = 3.04 m) to the blob's rear
    assert abs(out.lead_gap_m - (25.0 - 3.042)) < 1.0
    assert out.accel_mps2 < 0.0 and out.reason == "lead"
    side = pl.plan(_blob_ahead(25.0, lateral_m=4.0), _straight_route(), 10.0)
    assert math.isinf(side.lead_gap_m)


def test_idm_and_emergency() -> None:
    cfg = PlannerConfig()
    assert idm_accel(0.0, 20.0, math.inf, 0.0, cfg) == cfg.a_max_mps2
    assert idm_accel(20.0, 20.0, 5.0, 0.0, cfg) < -6.0
    out = Planner().plan(_blob_ahead(12.0), _straight_route(), 15.0)
    assert out.emergency and out.accel_mps2 == cfg.accel_min_mps2


def test_pure_pursuit_turns_towards_the_path() -> None:
    s = np.arange(0.0, 40.0, SLICE_M)
    left = RouteView(np.stack([s, 0.02 * s**2], 1), 10.0)
    assert Planner().plan(_blob_ahead(45.0), left, 8.0).curvature_1pm > 0.0


def test_lead_brakes_hard_oracle_stops_without_collision() -> None:
    # highway.yaml: a spawned lead brakes at 8 m/s^2 to a standstill at t = 12 s
    rec = run_episode(EpisodeSpec("highway", 0, "oracle", duration_s=22.0))
    assert rec["status"] == "ok", rec["reason"]
    assert rec["collision"] == 0
    assert rec["min_ttc_s"] > 0.0
    assert rec["phantom_events"] == 0 and rec["missed_events"] == 0


def test_empty_vehicle_bev_collides_or_records_missed_obstacle() -> None:
    def no_vehicles(world, target, frame):  # noqa: ANN001, ANN202
        p = target.stack().astype(np.float32)
        p[7] = 0.0
        return p

    rec = run_episode(EpisodeSpec("highway", 0, "custom", duration_s=22.0), provider=FunctionProvider(no_vehicles, "empty"))
    assert rec["status"] == "ok", rec["reason"]
    assert rec["collision"] == 1 or rec["missed_events"] >= 1
    assert rec["missed_events"] >= 1
    assert rec["iou_vehicle"] < 5.0


def test_ghost_vehicle_produces_phantom_braking() -> None:
    ghost = _blob_ahead(18.0)[7]

    def with_ghost(world, target, frame):  # noqa: ANN001, ANN202
        p = target.stack().astype(np.float32)
        if 4.0 <= world.time_s <= 6.0:
            p[7] = np.maximum(p[7], ghost)
        return p

    rec = run_episode(EpisodeSpec("stopped_vehicle", 0, "custom", duration_s=8.0), provider=FunctionProvider(with_ghost, "ghost"))
    assert rec["status"] == "ok", rec["reason"]
    assert rec["phantom_events"] >= 1
    assert rec["phantom_dv_mps"] > 0.5
    # traced to its planner term: the ghost is a lead vehicle the ground truth does not have
    first = rec["phantom_trace"][0]
    assert first["term"] in ("lead", "emergency") and first["oracle_term"] != first["term"]
    assert 0.0 <= first["t_s"] <= 6.5 and first["duration_s"] > 0.0  # while the ghost was there
    assert first["fp_corridor_m2"] > 0.5 and first["accel_mps2"] < first["oracle_accel_mps2"]
    assert sum(rec["phantom_terms"].values()) == rec["phantom_events"]
    assert sum(rec["plan_reasons"].values()) == rec["steps"]


def test_plan_is_the_minimum_of_its_named_terms() -> None:
    """Each term alone, then together: the plan's acceleration and reason are the lowest term's."""
    from sim.closedloop.planner import TERMS, Term, _minimum

    assert _minimum((Term("lead", -1.0), Term("curve", -1.0), None, Term("yield", -0.5, 4.0))) == (-1.0, "lead", float("inf"))
    # a required stop's target is reported even when another term brakes harder
    assert _minimum((Term("lead", -3.0), Term("curve", 0.0), Term("stop", -1.0, 7.0, target_counts_always=True))) == (-3.0, "lead", 7.0)
    assert _minimum((Term("free", 1.0), Term("curve", 0.5), Term("pedestrian", -2.0, 3.0))) == (-2.0, "pedestrian", 3.0)
    assert TERMS == ("lead", "curve", "stop", "pedestrian", "yield", "drivable_end")


def test_same_seed_same_episode() -> None:
    a = run_episode(EpisodeSpec("stop_and_go", 2, "surrogate", duration_s=6.0))
    b = run_episode(EpisodeSpec("stop_and_go", 2, "surrogate", duration_s=6.0))
    for k in ("wall_s", "steps_per_s"):
        a.pop(k), b.pop(k)
    assert a == b


def test_recorder_iou_uses_the_official_thresholds() -> None:
    # map at p = 0.45 is positive under the official rule (p >= 0.4); vehicle at exactly 0.5 is not
    def soft(world, target, frame):  # noqa: ANN001, ANN202
        p = target.stack().astype(np.float32)
        p[:7] *= 0.45
        p[7] *= 0.5
        return p

    rec = run_episode(EpisodeSpec("highway-env:highway", 0, "custom", duration_s=2.0), provider=FunctionProvider(soft, "soft"))
    assert rec["status"] == "ok", rec["reason"]
    assert rec["iou_map"] == 100.0
    assert rec["iou_vehicle"] == 0.0 and rec["iou_corridor"] in (0.0, None)


def _drive_to_stop(probs: np.ndarray, stop_s_m: float, v_mps: float = 3.0, steps: int = 400) -> tuple[float, float]:
    """Integrate the planner on a straight road towards a required stop; (rear-axle s, speed) at the end."""
    pl, x, v = Planner(), 0.0, v_mps
    for _ in range(steps):
        out = pl.plan(probs, RouteView(_straight_route().path_ego_xy_m, 14.0, stop_at_m=stop_s_m - x), v)
        v = max(0.0, v + out.accel_mps2 * 0.1)
        x += v * 0.1
    return x, v


def test_waiting_at_a_red_signal_does_not_creep_over_the_line() -> None:
    # 40 s at a red signal: the ego stands still before the line (IDM alone creeps on at s0)
    probs = np.zeros((8, 200, 200), np.float32)
    probs[0] = 1.0
    x, v = _drive_to_stop(probs, 20.0)
    front = x + Planner().front_offset_m
    assert v == 0.0 and 20.0 - PlannerConfig().stop_margin_m - 0.5 <= front <= 20.0 - 0.5


def test_pedestrian_on_the_crossing_stops_the_ego_short_of_them() -> None:
    """The privileged pedestrian input: the ego stands pedestrian_gap_m before the pedestrian."""
    probs = np.zeros((8, 200, 200), np.float32)
    probs[0] = 1.0
    pl, x, v = Planner(), 0.0, 8.0
    for _ in range(300):
        out = pl.plan(probs, RouteView(_straight_route().path_ego_xy_m, 14.0, pedestrian_at_m=30.0 - x), v)
        v = max(0.0, v + out.accel_mps2 * 0.1)
        x += v * 0.1
    front = x + pl.front_offset_m
    assert v == 0.0 and out.reason == "pedestrian"
    assert 30.0 - PlannerConfig().pedestrian_gap_m - 0.5 <= front <= 30.0 - PlannerConfig().pedestrian_gap_m + 0.3


def test_world_made_waits_queue_and_give_way_use_ground_truth() -> None:
    from sim.closedloop import rules

    path = np.stack([np.arange(0.0, 12.0, 0.5), np.zeros(24)], 1)  # 12 m of path ahead of the bumper
    assert rules.queued(path, np.array([[6.0, 0.5]]), 1.6)  # a car in the lane ahead
    assert not rules.queued(path, np.array([[6.0, 3.5]]), 1.6)  # in the next lane
    assert not rules.queued(path, np.zeros((0, 2)), 1.6)
    conflict = np.array([0.0, 0.0])
    assert rules.give_way_busy(conflict, np.array([[20.0, 0.0]]), np.array([8.0]))  # crossing traffic
    assert not rules.give_way_busy(conflict, np.array([[20.0, 0.0]]), np.array([0.0]))  # parked
    assert not rules.give_way_busy(conflict, np.array([[40.0, 0.0]]), np.array([8.0]))  # far away


def test_waiting_ego_gives_way_to_moving_traffic_only() -> None:
    route = RouteView(_straight_route().path_ego_xy_m, 14.0, yield_at_m=4.5, conflict_ego_xy_m=(12.0, 0.0))
    parked = _blob_ahead(10.0, lateral_m=8.0)  # in the 30 m zone, beside the road, not moving

    def reasons(frames: list[np.ndarray]) -> list[str]:
        pl = Planner()
        return [pl.plan(p, route, 0.0).reason for p in frames]

    assert reasons([parked] * 15)[-1] != "yield"  # a parked car does not hold the ego for ever
    moving = [_blob_ahead(10.0 + 0.5 * k, lateral_m=8.0) for k in range(15)]
    assert reasons(moving)[-1] == "yield"


def test_curve_speed_cuts_polyline_kinks() -> None:
    # a 5 degree kink 40 m ahead is cut by pure pursuit; a 90 degree bend of radius 20 m is not
    s = np.arange(0.0, 80.0, SLICE_M)
    kink = np.stack([s, np.where(s > 40.0, (s - 40.0) * math.tan(math.radians(5.0)), 0.0)], 1)
    empty = np.zeros((8, 200, 200), np.float32)
    empty[0] = 1.0
    assert Planner().plan(empty, RouteView(kink, 20.0), 18.0).reason != "curve"
    th = np.arange(0.0, math.pi / 2, SLICE_M / 20.0)
    bend = np.vstack([np.stack([s[s < 20.0], np.zeros((s < 20.0).sum())], 1),
                      np.stack([20.0 + 20.0 * np.sin(th), 20.0 - 20.0 * np.cos(th)], 1)])
    out = Planner().plan(empty, RouteView(bend, 20.0), 18.0)
    assert out.reason == "curve" and out.accel_mps2 < -1.0


def test_oracle_completes_a_short_scenario() -> None:
    # highway.yaml in full: the lead spawned 35-50 m ahead brakes hard to a stop, then drives on
    rec = run_episode(EpisodeSpec("highway", 0, "oracle"))
    assert rec["status"] == "ok", rec["reason"]
    assert rec["end_reason"] == "success" and rec["success"] == 1
    assert rec["collision"] == 0 and rec["route_completion"] == 100.0 and rec["driving_score"] >= 90.0
