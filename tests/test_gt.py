"""GT rasterisation: known boxes land on the right cells, map classes where the network has them, visibility."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from bevcontract import MAP_CLASSES, REF_CAMERA_INDEX, rig_cameras
from scenarios import load_scenario
from sim.sensors.gt import rasterize_map, rasterize_target, vehicle_visibility
from sim.world.netmap import _polygons, build_static_map, static_map
from sim.world.state import EgoState, StaticMap, VehicleBox, WorldState
from sim.world.sumo import SumoWorld

CH = {name: i for i, name in enumerate(MAP_CLASSES)}


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def _ideal_ego_T_ref(x_m: float = 1.5, z_m: float = 1.5) -> np.ndarray:
    """A camera at (x_m, 0, z_m) in the ego frame looking exactly forward (cam x = -ego y, y = -ego z, z = ego x)."""
    m = np.eye(4)
    m[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
    m[:3, 3] = (x_m, 0.0, z_m)
    return m


def _box(
    vid: str,
    world_T_ego: np.ndarray,
    fwd_m: float,
    left_m: float,
    rel_yaw: float = 0.0,
    length_m: float = 4.0,
    width_m: float = 2.0,
    height_m: float = 1.5,
) -> VehicleBox:
    p = world_T_ego @ np.array([fwd_m, left_m, 0.0, 1.0])
    yaw = math.atan2(world_T_ego[1, 0], world_T_ego[0, 0]) + rel_yaw
    return VehicleBox(
        vid, (float(p[0]), float(p[1])), 0.0, yaw, length_m, width_m, height_m, (0.0, 0.0)
    )


def _world(
    world_T_ego: np.ndarray, boxes: tuple[VehicleBox, ...], smap: StaticMap | None = None
) -> WorldState:
    return WorldState(1.0, EgoState(world_T_ego, 10.0), boxes, smap or StaticMap())


def test_known_box_covers_the_right_cells() -> None:
    # Ego at an arbitrary world pose; a 4 x 2 m car 20 m ahead of the camera and 5 m to its right.
    world_T_ego = _pose(312.0, -47.0, 0.6)
    ego_T_ref = _ideal_ego_T_ref()
    box = _box("v", world_T_ego, fwd_m=1.5 + 20.0, left_m=-5.0)
    t = rasterize_target(_world(world_T_ego, (box,)), ego_T_ref).validate()
    rows, cols = np.nonzero(t.vehicle)
    # Continuous mem coordinates: row = z / 0.5 + 99.5 -> 18 m..22 m = rows 135.5..143.5;
    # col = x / 0.5 + 99.5 with x = 4..6 m right = cols 107.5..111.5; corners are truncated.
    assert rows.min() == 135 and rows.max() == 143
    assert cols.min() == 107 and cols.max() == 111
    assert t.vehicle[136:143, 108:111].all()
    assert t.vehicle.sum() == pytest.approx(4 / 0.5 * 2 / 0.5, abs=16)
    assert t.valid.all() and set(np.unique(t.visibility)) == {0, 4}


def test_rotated_box_and_real_rig_camera() -> None:
    _, ego_T_cam = rig_cameras()
    ego_T_ref = ego_T_cam[REF_CAMERA_INDEX]
    world_T_ego = _pose(10.0, 20.0, -2.0)
    ahead = _box(
        "a", world_T_ego, fwd_m=31.7, left_m=0.0, rel_yaw=math.pi / 2
    )  # across the road, 30 m ahead of CAM_FRONT
    behind = _box("b", world_T_ego, fwd_m=-20.0, left_m=3.0)
    t = rasterize_target(_world(world_T_ego, (ahead, behind)), ego_T_ref)
    ra, ca = np.nonzero(t.vehicle[150:])
    assert ra.mean() + 150 == pytest.approx(159.5, abs=1.0)  # z = 30 m
    assert ca.mean() == pytest.approx(99.5, abs=1.0)
    assert np.ptp(ca) > np.ptp(ra)  # rotated by 90 degrees: wider than deep
    rb, cb = np.nonzero(t.vehicle[:100])
    assert rb.mean() == pytest.approx(99.5 - 21.7 / 0.5, abs=1.0)
    assert cb.mean() == pytest.approx(99.5 - 3.0 / 0.5, abs=1.0)  # left = smaller column


def test_map_polygon_and_vehicle_agree_on_position() -> None:
    """The 2-D map path and the 3-D vehicle path put the same world footprint on the same cells."""
    _, ego_T_cam = rig_cameras()
    ego_T_ref = ego_T_cam[REF_CAMERA_INDEX]
    world_T_ego = _pose(-50.0, 80.0, 2.3)
    box = _box(
        "v",
        world_T_ego,
        fwd_m=25.0,
        left_m=-8.0,
        rel_yaw=0.3,
        length_m=6.0,
        width_m=3.0,
        height_m=0.01,
    )
    smap = StaticMap(drivable_area=(box.corners_xy(),))
    t = rasterize_target(_world(world_T_ego, (box,), smap), ego_T_ref, with_visibility=False)
    a, b = t.map[CH["drivable_area"]].astype(bool), t.vehicle.astype(bool)
    # The official conventions differ by design: the devkit rounds (metres + 50) * 2 (= mem + 0.5)
    # for map polygons, BEVCar truncates mem for boxes; so the two agree to within one cell.
    ca, cb = np.argwhere(a).mean(axis=0), np.argwhere(b).mean(axis=0)
    assert np.all(np.abs(ca - cb) <= 1.0)
    assert abs(int(a.sum()) - int(b.sum())) <= 0.25 * b.sum()


def test_dividers_are_two_pixels_wide() -> None:
    world_T_ego = _pose(0.0, 0.0, 0.0)
    line = np.array([[-100.0, 3.0], [100.0, 3.0]])
    smap = StaticMap(lane_divider=(line,), road_divider=(line + [0, -10.0],))
    m = rasterize_map(smap, world_T_ego @ _ideal_ego_T_ref(0.0, 1.5))
    lane = m[CH["lane_divider"]]
    # The devkit's cv2.polylines(thickness=2): OpenCV draws an axis-aligned line 3 px wide.
    assert set(lane.sum(axis=1)) == {3}
    assert lane[:, 93:96].all()  # 3 m left: devkit pixel (-3 + 50) * 2 = 94 (truncated), +-1 px
    assert m[CH["road_divider"]].sum() == 3 * 200


def test_occluded_vehicle_gets_visibility_1_and_is_invalid() -> None:
    world_T_ego = _pose(0.0, 0.0, 0.0)
    ego_T_ref = rig_cameras()[1][REF_CAMERA_INDEX]
    truck = _box(
        "truck", world_T_ego, fwd_m=12.0, left_m=0.0, length_m=10.0, width_m=3.0, height_m=3.5
    )
    hidden = _box("hidden", world_T_ego, fwd_m=35.0, left_m=0.0)
    free = _box("free", world_T_ego, fwd_m=20.0, left_m=-10.0)
    world = _world(world_T_ego, (truck, hidden, free))
    levels = dict(zip(("truck", "hidden", "free"), vehicle_visibility(world)))
    assert levels == {"truck": 4, "hidden": 1, "free": 4}
    t = rasterize_target(world, ego_T_ref)
    row = int(99.5 + (35.0 - 1.7) / 0.5)
    assert t.vehicle[row, 100] == 1 and t.valid[row, 100] == 0 and t.visibility[row, 100] == 1
    assert t.valid[int(99.5 + 10.3 / 0.5), 100] == 1  # the truck stays valid
    # A small car does not hide a bus behind it (2.5-D): partly visible over the roof.
    bus = _box("bus", world_T_ego, fwd_m=30.0, left_m=0.0, length_m=12.0, width_m=2.5, height_m=3.4)
    car = _box("car", world_T_ego, fwd_m=12.0, left_m=0.0, height_m=1.4)
    assert vehicle_visibility(_world(world_T_ego, (car, bus)))[1] >= 2


@pytest.fixture(scope="module")
def turn_state() -> WorldState:
    with SumoWorld("unprotected_turn") as w:
        return w.reset(0)


def test_drivable_area_under_the_ego_and_crossing_at_the_junction(turn_state: WorldState) -> None:
    ego_T_ref = rig_cameras()[1][REF_CAMERA_INDEX]
    t = rasterize_target(turn_state, ego_T_ref)
    drivable = t.map[CH["drivable_area"]]
    row_ego = int(99.5 - 1.7 / 0.5)
    assert drivable[row_ego - 2 : row_ego + 3, 98:102].all()
    # Place the ego on SC, 30 m before the centre of junction C (at the net's (300, 250)).
    x, y = turn_state.ego.world_T_ego[0, 3], 250.0 - 30.0
    world_T_ego = _pose(x, y, math.pi / 2)
    near = WorldState(0.0, EgoState(world_T_ego, 0.0), (), turn_state.static_map)
    t2 = rasterize_target(near, ego_T_ref)
    for name in (
        "drivable_area",
        "ped_crossing",
        "walkway",
        "stop_line",
        "road_divider",
        "lane_divider",
    ):
        assert t2.map[CH[name]].any(), name
    assert not t2.map[CH["carpark_area"]].any()
    crossing_rows = np.nonzero(t2.map[CH["ped_crossing"]].any(axis=1))[0]
    assert crossing_rows.min() > 100  # crossings are in front of the camera, near the junction
    stop_rows = np.nonzero(t2.map[CH["stop_line"]][:, 100:])[
        0
    ]  # our lane: right of the road divider
    assert stop_rows.min() < crossing_rows.min()  # stop line before the crossing


def test_carpark_where_the_network_has_one() -> None:
    scn = load_scenario("urban_grid", validate=False)
    smap = static_map(scn.net_file(), scn.network.additional)
    world_T_ego = _pose(
        140.0, 100.0, math.pi / 2
    )  # facing north, the car park (115..165 x 115..150) ahead
    t = rasterize_target(WorldState(0.0, EgoState(world_T_ego, 0.0), (), smap), _ideal_ego_T_ref())
    carpark = t.map[CH["carpark_area"]]
    assert carpark[int(99.5 + (132 - 101.5) / 0.5), 100] == 1
    assert carpark[:100].sum() == 0


def test_parking_area_stalls_become_carpark(tmp_path: object) -> None:
    scn = load_scenario("highway", validate=False)
    add = Path(str(tmp_path)) / "pa.add.xml"
    add.write_text(
        '<additional><parkingArea id="pa0" lane="AB_0" startPos="100" endPos="160" width="3"/></additional>'
    )
    smap = build_static_map(scn.net_file(), (add,))
    assert len(smap.carpark_area) == 1
    ring = smap.carpark_area[0]
    # AB runs east along y = 0 with three 3.75 m lanes right of the centre line: stalls lie south of lane 0.
    assert 99.0 <= ring[:, 0].min() and ring[:, 0].max() <= 161.0
    assert ring[:, 1].max() <= -11.25 + 0.01 and ring[:, 1].min() >= -11.25 - 3.0 - 0.01


def test_official_corner_order_is_a_subset_of_the_true_footprint() -> None:
    world_T_ego = _pose(5.0, 5.0, 0.2)
    ego_T_ref = rig_cameras()[1][REF_CAMERA_INDEX]
    boxes = tuple(_box(f"v{i}", world_T_ego, 10.0 + 6 * i, -4.0 + 2 * i, 0.3 * i) for i in range(5))
    world = _world(world_T_ego, boxes)
    true = rasterize_target(world, ego_T_ref).vehicle
    official = rasterize_target(world, ego_T_ref, official_corner_order=True).vehicle
    assert official.sum() > 0 and np.all(official <= true)


def test_polygons_with_holes_are_cut_open_without_losing_area() -> None:
    block = Polygon([(0, 0), (30, 0), (30, 30), (0, 30)], [[(5, 5), (12, 5), (12, 12), (5, 12)]])
    rings = _polygons(block)
    assert len(rings) >= 2
    assert sum(Polygon(r).area for r in rings) == pytest.approx(block.area)
    smap = StaticMap(drivable_area=tuple(r + (-15.0, -15.0) for r in rings))
    m = rasterize_map(smap, _ideal_ego_T_ref(0.0, 1.5))[CH["drivable_area"]]
    # The hole (world x, y in [-10, -3]) stays empty; ego at the origin facing +x, so the row
    # follows x (forward) and the column follows -y (right).
    assert m[int((-6.5 + 50) / 0.5), int((6.5 + 50) / 0.5)] == 0
    assert m[int((10.0 + 50) / 0.5), int((0.0 + 50) / 0.5)] == 1
