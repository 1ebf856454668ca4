"""Radar corruptions: outages, sensor-frame noise statistics, nesting, ghosts, range, latency."""

from __future__ import annotations

import numpy as np
import pytest
from test_corruptions_helpers import random_frame

from bevcontract import (
    CAMERA_NAMES,
    RADAR_FIELD_INDEX,
    RADAR_MAX_POINTS,
    RADAR_NAMES,
    RadarPoints,
)
from corruptions import apply
from corruptions.demo_frame import demo_sequence
from corruptions.radar import (
    DROPOUT_P,
    GHOST_RATIO,
    POSITION_SIGMA_AZ_DEG,
    POSITION_SIGMA_R_M,
    RADAR_LAG_S,
    RANGE_MAX_M,
    RCS_SIGMA_DB,
    VELOCITY_SIGMA_MPS,
    estimate_ego_velocity,
    to_ego_xyz,
    to_sensor_xyz,
)

F = RADAR_FIELD_INDEX


def _big_frame(n: int = 3000, seed: int = 0):
    """Many points placed in each radar's field of view (sensor frame), stored in the ego frame."""
    f = random_frame(seed, 8, 8, n)
    rng = np.random.default_rng(seed)
    r = rng.uniform(5, 80, n)
    az = rng.uniform(-1.0, 1.0, n)
    xyz_s = np.stack([r * np.cos(az), r * np.sin(az), np.zeros(n)], 1)
    pts = f.radar.points.copy()
    pts[:, :3] = to_ego_xyz(xyz_s, f.radar.sensor, f.ego_T_radar)
    return f.replace(radar=RadarPoints(pts, f.radar.sensor, f.radar.sweep))


def test_sensor_frame_round_trip() -> None:
    f = _big_frame(50)
    xyz = to_sensor_xyz(f.radar, f.ego_T_radar)
    assert np.allclose(
        to_ego_xyz(xyz, f.radar.sensor, f.ego_T_radar), f.radar.points[:, :3], atol=1e-4
    )


@pytest.mark.parametrize("severity", [1, 2, 3, 4, 5])
def test_outage_removes_every_sweep_of_distinct_radars_nested(severity: int) -> None:
    f = random_frame(1, 8, 8, 400)
    out = apply(f, "radar_outage", severity, seed=2)
    dead = out.meta["corruptions"][-1]["radars"]
    assert len(set(dead)) == severity
    dead_idx = [RADAR_NAMES.index(n) for n in dead]
    assert not np.isin(out.radar.sensor, dead_idx).any()
    assert len(out.radar) == int((~np.isin(f.radar.sensor, dead_idx)).sum())
    if severity > 1:
        less = apply(f, "radar_outage", severity - 1, seed=2).meta["corruptions"][-1]["radars"]
        assert set(less) <= set(dead)


def test_blackout_and_empty_input() -> None:
    f = random_frame(2, 8, 8, 100)
    assert len(apply(f, "radar_blackout", 1).radar) == 0
    empty = f.replace(radar=RadarPoints.empty())
    for name in (
        "radar_position_noise",
        "radar_velocity_noise",
        "radar_rcs_noise",
        "radar_dropout",
        "radar_ghosts",
        "radar_range_loss",
        "radar_sweep_loss",
        "radar_yaw_misalignment",
        "radar_sector_loss",
        "radar_outage",
    ):
        assert len(apply(empty, name, 3).radar) == 0, name


@pytest.mark.parametrize("severity", [1, 3, 5])
def test_position_noise_statistics(severity: int) -> None:
    f = _big_frame()
    out = apply(f, "radar_position_noise", severity, seed=1)
    a, b = to_sensor_xyz(f.radar, f.ego_T_radar), to_sensor_xyz(out.radar, out.ego_T_radar)
    dr = np.hypot(b[:, 0], b[:, 1]) - np.hypot(a[:, 0], a[:, 1])
    daz = np.degrees(
        np.angle(np.exp(1j * (np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(a[:, 1], a[:, 0]))))
    )
    assert abs(dr.std() / POSITION_SIGMA_R_M[severity - 1] - 1) < 0.08
    assert abs(daz.std() / POSITION_SIGMA_AZ_DEG[severity - 1] - 1) < 0.08
    assert abs(dr.mean()) < 0.1 * POSITION_SIGMA_R_M[severity - 1]
    assert np.allclose(b[:, 2], a[:, 2], atol=1e-4)  # z untouched in the sensor frame


@pytest.mark.parametrize("severity", [1, 5])
def test_velocity_and_rcs_noise_statistics(severity: int) -> None:
    f = _big_frame()
    out = apply(f, "radar_velocity_noise", severity, seed=3).radar.points
    dv = out[:, [F["vx"], F["vy"]]] - f.radar.points[:, [F["vx"], F["vy"]]]
    dvc = out[:, [F["vx_comp"], F["vy_comp"]]] - f.radar.points[:, [F["vx_comp"], F["vy_comp"]]]
    assert np.allclose(dv, dvc, atol=1e-4)  # raw and compensated pairs get the same error
    assert abs(dv.std() / VELOCITY_SIGMA_MPS[severity - 1] - 1) < 0.06
    assert np.array_equal(out[:, :3], f.radar.points[:, :3])
    out = apply(f, "radar_rcs_noise", severity, seed=3).radar.points
    d = out[:, F["rcs"]] - f.radar.points[:, F["rcs"]]
    assert abs(d.std() / RCS_SIGMA_DB[severity - 1] - 1) < 0.06


def test_dropout_rate_and_nesting() -> None:
    f = _big_frame()
    ids = np.arange(len(f.radar), dtype=np.float32)
    pts = f.radar.points.copy()
    pts[:, F["id"]] = ids
    f = f.replace(radar=RadarPoints(pts, f.radar.sensor, f.radar.sweep))
    prev = None
    for s in range(1, 6):
        kept = set(apply(f, "radar_dropout", s, seed=4).radar.points[:, F["id"]].tolist())
        assert abs(1 - len(kept) / len(f.radar) - DROPOUT_P[s - 1]) < 0.03
        if prev is not None:
            assert kept <= prev
        prev = kept


def test_ghosts_count_nesting_min_range_and_cap() -> None:
    f = random_frame(5, 8, 8, 300)
    prev = None
    for s in range(1, 6):
        out = apply(f, "radar_ghosts", s, seed=6)
        assert np.array_equal(out.radar.points[: len(f.radar)], f.radar.points)  # real points kept
        ghosts = out.radar.points[len(f.radar) :]
        expected = GHOST_RATIO[s - 1] * len(f.radar)
        assert 0.8 * expected <= len(ghosts) <= expected + 25
        xyz = to_sensor_xyz(
            out.radar.select(np.arange(len(out.radar)) >= len(f.radar)), f.ego_T_radar
        )
        assert np.all(np.hypot(xyz[:, 0], xyz[:, 1]) >= 2.2 - 1e-3)
        rows = {tuple(r) for r in np.round(ghosts, 3).tolist()}
        if prev is not None:
            assert prev <= rows
        prev = rows
    big = random_frame(6, 8, 8, 2500)
    out = apply(big, "radar_ghosts", 5, seed=0)
    assert len(out.radar) == RADAR_MAX_POINTS
    assert np.array_equal(out.radar.points[:2500], big.radar.points)


@pytest.mark.parametrize("severity", [1, 3, 5])
def test_range_loss_cuts_sensor_range(severity: int) -> None:
    f = _big_frame()
    out = apply(f, "radar_range_loss", severity)
    xyz = to_sensor_xyz(out.radar, out.ego_T_radar)
    assert np.hypot(xyz[:, 0], xyz[:, 1]).max() <= RANGE_MAX_M[severity - 1] + 1e-3
    all_r = np.hypot(*to_sensor_xyz(f.radar, f.ego_T_radar)[:, :2].T)
    assert len(out.radar) == int((all_r <= RANGE_MAX_M[severity - 1]).sum())


def test_sweep_loss_drops_whole_messages() -> None:
    f = random_frame(7, 8, 8, 1000)
    out = apply(f, "radar_sweep_loss", 4, seed=1)
    lost = {(RADAR_NAMES.index(n), k) for n, k in out.meta["corruptions"][-1]["lost"]}
    pairs = set(zip(out.radar.sensor.tolist(), out.radar.sweep.tolist()))
    assert not (pairs & lost)
    expect = sum(
        1 for s, k in zip(f.radar.sensor.tolist(), f.radar.sweep.tolist()) if (s, k) not in lost
    )
    assert len(out.radar) == expect


def test_latency_uses_the_stale_frame_and_falls_back_without_history() -> None:
    seq = demo_sequence(8, 16, 32)
    hist = tuple(reversed(seq[:-1]))
    out = apply(seq[-1], "radar_latency", 4, history=hist)  # 0.385 s -> 4 frames back at 0.1 s
    log = out.meta["corruptions"][-1]
    assert log["source_frame"] == seq[-5].frame_id
    assert np.array_equal(out.radar.points, seq[-5].radar.points)
    assert np.array_equal(out.images, seq[-1].images)
    alone = apply(seq[-1], "radar_latency", 4)
    assert alone.meta["corruptions"][-1]["fallback"] == "no history"
    assert np.array_equal(alone.radar.points, seq[-1].radar.points)


def test_yaw_misalignment_rotates_about_sensor_z() -> None:
    f = _big_frame(200)
    out = apply(f, "radar_yaw_misalignment", 5, seed=2)
    a, b = to_sensor_xyz(f.radar, f.ego_T_radar), to_sensor_xyz(out.radar, out.ego_T_radar)
    d = np.degrees(np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(a[:, 1], a[:, 0]))
    assert np.allclose(np.abs(d), 5.0, atol=1e-2)
    assert np.allclose(np.hypot(b[:, 0], b[:, 1]), np.hypot(a[:, 0], a[:, 1]), atol=1e-3)
    speed = lambda p: np.hypot(p[:, F["vx"]], p[:, F["vy"]])
    assert np.allclose(speed(out.radar.points), speed(f.radar.points), atol=1e-4)


def test_sector_loss_nested_and_single_radar() -> None:
    f = _big_frame()
    prev = None
    for s in range(1, 6):
        out = apply(f, "radar_sector_loss", s, seed=3)
        name = out.meta["corruptions"][-1]["radar"]
        removed = len(f.radar) - len(out.radar)
        assert removed > 0 or s == 1
        assert np.array_equal(
            out.radar.points[out.radar.sensor != RADAR_NAMES.index(name)],
            f.radar.points[f.radar.sensor != RADAR_NAMES.index(name)],
        )
        if prev is not None:
            assert removed >= prev
        prev = removed


def test_side_failure_cameras_and_radars_of_one_side() -> None:
    f = random_frame(8, 8, 8, 300)
    out = apply(f, "side_failure", 1)
    log = out.meta["corruptions"][-1]
    for cam in log["cameras"]:
        assert not out.images[CAMERA_NAMES.index(cam)].any()
    assert not np.isin(out.radar.sensor, [RADAR_NAMES.index(r) for r in log["radars"]]).any()
    assert len(log["radars"]) == 2 and len(log["cameras"]) == 2


def test_ego_velocity_fit_and_time_shift() -> None:
    seq = demo_sequence(2, 16, 32)  # demo ego drives at 10 m/s along x, static walls
    f = seq[-1]
    f_no_meta = f.replace(meta={})
    v, src = estimate_ego_velocity(f_no_meta)
    assert src == "radar Doppler fit" and abs(v[0] - 10.0) < 0.3 and abs(v[1]) < 0.3
    out = apply(f_no_meta, "radar_time_shift", 3)
    d = out.radar.points[:, :2] - f.radar.points[:, :2]
    static = f.radar.points[:, F["dyn_prop"]] == 1
    assert np.allclose(d[static, 0], v[0] * RADAR_LAG_S[2], atol=1e-3)
    with_meta = apply(f.replace(meta={"ego_speed_mps": 4.0}), "radar_time_shift", 1)
    assert with_meta.meta["corruptions"][-1]["ego_velocity_source"] == "meta ego_speed_mps"
