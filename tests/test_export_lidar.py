"""The LIDAR_TOP sweep of the nuScenes-format export, checked with the devkit's own loaders.

``sim.sensors.lidar`` casts a 32-beam sweep against the scene the cameras draw (ground plane,
vehicle boxes); ``sim.tools.export_nuscenes`` writes it as ``.pcd.bin`` in the LIDAR_TOP sensor
frame and fills ``num_lidar_pts`` / ``num_radar_pts`` of every annotation from the points it wrote.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box, transform_matrix
from pyquaternion import Quaternion

from bevcontract import RADAR_NAMES, transform_points
from sim.sensors.lidar import (
    HDL32E_ELEVATIONS_DEG,
    LIDAR_TOP_ROTATION_WXYZ,
    LIDAR_TOP_TRANSLATION_M,
    LidarConfig,
    LidarSimulator,
    rig_lidar,
)
from sim.tools.export_nuscenes import export_scene, simulate_scene
from sim.world.state import EgoState, StaticMap, VehicleBox, WorldState

VERSION = "v1.0-sim"
NEAR_M = 30.0


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Two highway keyframes (tiny images) exported and opened with the devkit."""
    root = tmp_path_factory.mktemp("sim_nusc_lidar")
    steps = simulate_scene("highway", 2, 0, size="tiny")
    summary = export_scene(steps, root, scenario_name="highway", seed=0)
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    return {"root": root, "summary": summary, "nusc": nusc, "steps": steps}


def _sensor_T_global(nusc: NuScenes, sd_token: str) -> np.ndarray:
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    global_T_ego = transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
    ego_T_sensor = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
    return global_T_ego @ ego_T_sensor


def test_devkit_reads_the_lidar_sweep_and_counts_match(exported: dict[str, Any]) -> None:
    nusc = exported["nusc"]
    n_points, n_with, near = [], 0, 0
    for sample in nusc.sample:
        lidar_token = sample["data"]["LIDAR_TOP"]
        path, boxes, intrinsic = nusc.get_sample_data(lidar_token, box_vis_level=BoxVisibility.ANY)
        assert intrinsic is None and path.endswith(".pcd.bin")
        pc = LidarPointCloud.from_file(path)
        raw = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        assert pc.nbr_points() == len(raw) > 10_000
        n_points.append(pc.nbr_points())
        assert np.all(np.isfinite(raw))
        assert set(np.unique(raw[:, 4]).astype(int)) <= set(range(len(HDL32E_ELEVATIONS_DEG)))
        assert raw[:, 3].min() >= 0 and raw[:, 3].max() <= 255
        assert len(boxes) == len(sample["anns"]) > 0
        for box in boxes:  # boxes in the LIDAR_TOP frame, as the devkit places them
            ann = nusc.get("sample_annotation", box.token)
            inside = int(points_in_box(box, pc.points[:3]).sum())
            assert inside == ann["num_lidar_pts"], ann["token"]
            n_with += inside > 0
            if np.hypot(*box.center[:2]) < NEAR_M and ann["visibility_token"] in ("3", "4"):
                near += 1
                assert inside > 20, (box.center, inside)
    assert n_with > 0 and near > 0
    assert exported["summary"].n_annotations_with_lidar == n_with
    assert exported["summary"].n_lidar_points == sum(n_points)


def test_lidar_calibration_is_the_rig_mount(exported: dict[str, Any]) -> None:
    nusc = exported["nusc"]
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    assert nusc.get("sensor", cs["sensor_token"])["modality"] == "lidar"
    np.testing.assert_allclose(cs["translation"], LIDAR_TOP_TRANSLATION_M, atol=1e-9)
    q = np.asarray(cs["rotation"]) * np.sign(cs["rotation"][0])
    np.testing.assert_allclose(q, LIDAR_TOP_ROTATION_WXYZ, atol=1e-6)
    np.testing.assert_allclose(
        transform_matrix(cs["translation"], Quaternion(cs["rotation"])), rig_lidar(), atol=1e-6
    )


def test_ground_points_lie_on_the_ground(exported: dict[str, Any]) -> None:
    """In the global frame, points outside every box are ground points at z = 0."""
    nusc = exported["nusc"]
    sample = nusc.sample[0]
    token = sample["data"]["LIDAR_TOP"]
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(token))
    g = transform_points(_sensor_T_global(nusc, token), pc.points[:3].T)
    in_any = np.zeros(len(g), bool)
    for w, _ in exported["steps"][:1]:
        for v in w.vehicles:
            c, s = np.cos(v.heading_rad), np.sin(v.heading_rad)
            d = g[:, :2] - np.asarray(v.centre_xy_m)
            in_any |= (np.abs(d[:, 0] * c + d[:, 1] * s) <= v.length_m / 2 + 0.1) & (
                np.abs(-d[:, 0] * s + d[:, 1] * c) <= v.width_m / 2 + 0.1
            )
    assert (~in_any).sum() > 0.9 * len(g)
    assert np.abs(g[~in_any, 2]).max() < 0.15  # range noise only (2 cm, grazing far rays)


def test_radar_counts_are_the_devkit_counts(exported: dict[str, Any]) -> None:
    """num_radar_pts: keyframe returns of all five radars (no filtering) inside the box."""
    nusc = exported["nusc"]
    RadarPointCloud.disable_filters()
    try:
        for sample in nusc.sample:
            pts = []
            for name in RADAR_NAMES:
                token = sample["data"][name]
                pc = RadarPointCloud.from_file(nusc.get_sample_data_path(token))
                pts.append(transform_points(_sensor_T_global(nusc, token), pc.points[:3].T))
            g = np.concatenate(pts).T
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                assert int(points_in_box(nusc.get_box(ann_token), g).sum()) == ann["num_radar_pts"]
    finally:
        RadarPointCloud.default_filters()


# --- the sensor model on a hand-made world ----------------------------------------------------


def _world(*cars: tuple[float, float]) -> WorldState:
    """An empty road with 4.5 x 1.8 x 1.5 m cars at (x, y) of an ego at the world origin."""
    boxes = tuple(
        VehicleBox(f"car{i}", (x, y), 0.0, 0.0, 4.5, 1.8, 1.5, (0.0, 0.0))
        for i, (x, y) in enumerate(cars)
    )
    return WorldState(0.0, EgoState(np.eye(4), 0.0), boxes, StaticMap())


def _ego_points(pts: np.ndarray) -> np.ndarray:
    return transform_points(rig_lidar(), pts[:, :3].astype(np.float64))


def _on_car(e: np.ndarray, x: float, margin: float = 0.0) -> np.ndarray:
    """Which ego-frame points lie in the box of the car centred at (x, 0)."""
    return (
        (np.abs(e[:, 0] - x) <= 2.25 - margin)
        & (np.abs(e[:, 1]) <= 0.9 - margin)
        & (e[:, 2] <= 1.5 - margin)
    )


def test_a_car_ahead_has_points_and_casts_a_shadow() -> None:
    lidar = LidarSimulator()
    pts = lidar.simulate(_world((10.0, 0.0)), np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape[1] == 5
    e = _ego_points(pts)
    on_car = _on_car(e, 10.0)
    assert on_car.sum() > 200
    # every return on the car lies strictly inside its box (float32 in the file keeps it there)
    assert _on_car(e[on_car], 10.0, margin=1e-4).all()
    ground = ~on_car
    assert np.abs(e[ground, 2]).max() < 0.15
    # nothing on the ground right behind the car: the shadow reaches ~60 m
    shadow = ground & (e[:, 0] > 13.0) & (e[:, 0] < 55.0) & (np.abs(e[:, 1]) < 0.3)
    assert not shadow.any()
    # the ground is seen all around from about 3 m out (the nearest ring), to the range limit
    r = np.hypot(e[ground, 0] - rig_lidar()[0, 3], e[ground, 1])
    assert 2.5 < r.min() < 3.5 and r.max() <= LidarConfig().max_range_m + 0.1
    # rings above the horizon see nothing on an empty road
    empty = lidar.simulate(_world(), np.random.default_rng(0))
    assert empty[:, 4].max() < 24 and len(empty) > len(pts) * 0.9


def test_lidar_is_deterministic_occludes_and_moves_with_the_ego() -> None:
    lidar = LidarSimulator()
    a = lidar.simulate(_world((10.0, 0.0), (25.0, 0.0)), np.random.default_rng(3))
    b = lidar.simulate(_world((10.0, 0.0), (25.0, 0.0)), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    alone = lidar.simulate(_world((25.0, 0.0)), np.random.default_rng(3))
    # the near car hides most of the far one (only its roof shows over it)
    assert _on_car(_ego_points(a), 25.0).sum() < 0.5 * _on_car(_ego_points(alone), 25.0).sum()
    # the sweep is in the sensor frame: a moved, turned ego with the same scene sees the same
    T = np.eye(4)
    T[:3, :3] = Quaternion(axis=[0, 0, 1], angle=0.7).rotation_matrix
    T[:3, 3] = [100.0, -40.0, 0.0]
    centre = transform_points(T, np.array([[10.0, 0.0, 0.0]]))[0]
    car = VehicleBox("car0", (centre[0], centre[1]), 0.0, 0.7, 4.5, 1.8, 1.5, (0.0, 0.0))
    moved = WorldState(0.0, EgoState(T, 0.0), (car,), StaticMap())
    c = _ego_points(lidar.simulate(_world((10.0, 0.0)), np.random.default_rng(5)))
    d = _ego_points(lidar.simulate(moved, np.random.default_rng(5)))
    assert abs(len(c) - len(d)) <= 3  # rays exactly on a box edge may fall either way
    assert abs(int(_on_car(c, 10.0).sum()) - int(_on_car(d, 10.0).sum())) <= 3
    assert _on_car(c, 10.0).sum() > 200
