"""Tests of the synthetic sensors (sim.sensors.camera, sim.sensors.radar, sim.sensors.rig, sim.sensors.demo, sim.tools.dataset).

Geometry is checked against an independent per-pixel ray caster written here (ray-box slab test
and ray-ground intersection from K^-1 and the rig extrinsics), and against the pinhole formula
u = fx * x / z + cx directly.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest

from bevcontract import (
    CAMERA_NAMES,
    MAP_CLASSES,
    RADAR_FIELD_INDEX,
    RADAR_MAX_POINTS,
    RADAR_NAMES,
    RADAR_SWEEPS,
    BEVTarget,
    invert_rigid,
    make_rigid,
    rig_cameras,
    rig_radars,
    transform_points,
)
from sim.sensors.camera import (
    CameraRenderer,
    Lighting,
    RigJitter,
    build_ground_texture,
    jitter_camera_models,
    rig_camera_models,
    vehicle_pixels,
)
from sim.sensors.demo import advance_world, demo_frame, demo_map, demo_sequence, demo_world
from sim.sensors.radar import RadarConfig, RadarSimulator, in_field_of_view
from sim.sensors.rig import SensorRig, SensorRigConfig
from sim.tools.dataset import DatasetFormatError, DatasetWriter, FrameDataset
from sim.tools.dataset import main as dataset_main
from sim.tools.render import main as render_main
from sim.world.state import EgoState, StaticMap, VehicleBox, WorldState

W, H = 224, 112  # tiny, as the network's tiny config
MAGENTA = (250, 0, 250)
CYAN = (0, 250, 250)
EGO_YAW = 0.7  # a non-trivial ego pose in the world
EGO_XY = (50.0, -20.0)


def _world_T_ego(speed_mps: float = 0.0) -> np.ndarray:
    c, s = np.cos(EGO_YAW), np.sin(EGO_YAW)
    return make_rigid(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [EGO_XY[0], EGO_XY[1], 0.0])


def _box(
    vid: str,
    x_ego: float,
    y_ego: float,
    yaw_ego: float = 0.0,
    dims=(4.5, 1.9, 1.6),
    colour=MAGENTA,
    speed_mps: float = 0.0,
    category: str = "vehicle.other",
) -> VehicleBox:
    """A box placed in ego coordinates (converted to the world frame)."""
    T = _world_T_ego()
    xy = T[:2, :2] @ np.array([x_ego, y_ego]) + T[:2, 3]
    h = EGO_YAW + yaw_ego
    v = speed_mps * np.array([np.cos(h), np.sin(h)])
    return VehicleBox(
        vid,
        (float(xy[0]), float(xy[1])),
        0.0,
        h,
        dims[0],
        dims[1],
        dims[2],
        (float(v[0]), float(v[1])),
        category,
        colour,
    )


def _world(
    vehicles: tuple[VehicleBox, ...], ego_speed: float = 0.0, static_map: StaticMap | None = None
) -> WorldState:
    return WorldState(
        0.0,
        EgoState(_world_T_ego(), ego_speed),
        vehicles,
        static_map or StaticMap(bounds_xy_m=(0, -80, 100, 40)),
    )


_RENDERERS: dict[tuple[int, int], CameraRenderer] = {}


def _render(world: WorldState, w: int = W, h: int = H) -> np.ndarray:
    if (w, h) not in _RENDERERS:
        _RENDERERS[(w, h)] = CameraRenderer(rig_camera_models(w, h))
    return _RENDERERS[(w, h)].render(world)


def _labels(images: np.ndarray) -> np.ndarray:
    """(6, H, W) int: 1 magenta box, 2 cyan box, 0 anything else (faces are shaded, never blended)."""
    r, g, b = (images[..., i].astype(int) for i in range(3))
    out = np.zeros(images.shape[:3], int)
    out[(g < 20) & (r > 100) & (b > 100)] = 1
    out[(r < 20) & (g > 100) & (b > 100)] = 2
    return out


def _raycast(world: WorldState, w: int = W, h: int = H) -> np.ndarray:
    """(6, H, W) int: 1 + index of the first vehicle each pixel ray hits (0: none). Independent of
    sim.sensors.camera: rays from K^-1 and ego_T_cam, slab test in each box frame."""
    K, E = rig_cameras(w, h)
    world_T_ego = world.ego.world_T_ego
    out = np.zeros((6, h, w), int)
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    for c in range(6):
        d_cam = np.stack(
            [(u - K[c, 0, 2]) / K[c, 0, 0], (v - K[c, 1, 2]) / K[c, 1, 1], np.ones_like(u)], -1
        )
        world_T_cam = world_T_ego @ E[c]
        d = d_cam.reshape(-1, 3) @ world_T_cam[:3, :3].T
        o = world_T_cam[:3, 3]
        best = np.full(d.shape[0], np.inf)
        label = np.zeros(d.shape[0], int)
        for i, b in enumerate(world.vehicles):
            cb, sb = np.cos(b.heading_rad), np.sin(b.heading_rad)
            box_T_world = invert_rigid(
                make_rigid(
                    np.array([[cb, -sb, 0], [sb, cb, 0], [0, 0, 1]]), [*b.centre_xy_m, b.z_m]
                )
            )
            ob = box_T_world[:3, :3] @ o + box_T_world[:3, 3]
            db = d @ box_T_world[:3, :3].T
            lo = np.array([-b.length_m / 2, -b.width_m / 2, 0.0])
            hi = np.array([b.length_m / 2, b.width_m / 2, b.height_m])
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - ob) / db, (hi - ob) / db
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tf >= np.maximum(tn, 0)) & (tn > 0) & (tn < best)
            best[hit] = tn[hit]
            label[hit] = i + 1
        out[c] = label.reshape(h, w)
    return out


def _boundary(mask: np.ndarray) -> np.ndarray:
    """Pixels within 1 px of a label change (where pixel-centre sampling may legitimately differ)."""
    m = mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    return cv2.dilate(m, k) != cv2.erode(m, k)


# --- cameras ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "x, y, yaw, camera",
    [
        (15.0, 0.0, 0.0, "CAM_FRONT"),
        (-12.0, 0.3, 0.4, "CAM_BACK"),
        (7.2, 10.0, 1.0, "CAM_FRONT_LEFT"),
        (-2.4, -9.9, -0.3, "CAM_BACK_RIGHT"),
    ],
)
def test_box_lands_in_predicted_pixels_of_the_right_camera(
    x: float, y: float, yaw: float, camera: str
) -> None:
    world = _world((_box("a", x, y, yaw),))
    labels = _labels(_render(world))
    ref = _raycast(world)
    ci = CAMERA_NAMES.index(camera)
    for c in range(6):
        if c == ci:
            assert (labels[c] == 1).sum() > 30, f"box not visible in {camera}"
        else:
            assert (labels[c] == 1).sum() == 0, f"box leaked into {CAMERA_NAMES[c]}"
            assert (ref[c] == 1).sum() == 0
    band = _boundary(ref[ci] == 1)
    assert ((labels[ci] == 1) != (ref[ci] == 1))[~band].sum() == 0
    # and directly against the pinhole formula: the corners' projected bounding box
    model = rig_camera_models(W, H)[ci]
    uv = vehicle_pixels(model, world.ego.world_T_ego, world.vehicles[0])
    assert np.isfinite(uv).all()
    vs, us = np.nonzero(labels[ci] == 1)
    umin, umax = np.clip(uv[:, 0].min(), 0, W - 1), np.clip(uv[:, 0].max(), 0, W - 1)
    vmin, vmax = np.clip(uv[:, 1].min(), 0, H - 1), np.clip(uv[:, 1].max(), 0, H - 1)
    assert abs(us.min() - umin) <= 1.0 and abs(us.max() - umax) <= 1.0
    assert abs(vs.min() - vmin) <= 1.0 and abs(vs.max() - vmax) <= 1.0


def test_pinhole_convention_by_hand() -> None:
    """u = fx * x / z + cx with camera x right, y down, z forward: a box centred on CAM_FRONT's axis
    at 20 m is centred on (cx, ...) horizontally and its top edge is above cy (the camera is lower)."""
    K, E = rig_cameras(W, H)
    ci = CAMERA_NAMES.index("CAM_FRONT")
    axis_ego = transform_points(E[ci], np.array([[0.0, 0.0, 20.0]]))[
        0
    ]  # 20 m along the optical axis
    box = _box("a", axis_ego[0], axis_ego[1], 0.0, dims=(1.0, 1.0, 2.5))
    labels = _labels(_render(_world((box,))))[ci]
    vs, us = np.nonzero(labels == 1)
    assert abs(0.5 * (us.min() + us.max()) - K[ci, 0, 2]) <= 1.0
    # top at 2.5 m, camera at ~1.51 m: ~1 m above the axis -> v = cy - fy * 1 / 20
    p_top = transform_points(
        invert_rigid(E[ci]), np.array([[axis_ego[0] - 0.5, axis_ego[1], 2.5]])
    )[0]
    v_top = K[ci, 1, 1] * p_top[1] / p_top[2] + K[ci, 1, 2]
    assert v_top < K[ci, 1, 2]
    assert abs(vs.min() - v_top) <= 1.0


def test_near_plane_clipping_of_a_box_beside_the_ego() -> None:
    """A long box alongside the ego has corners behind several cameras; clipping must keep exactly
    the visible part (checked against the ray caster in every camera)."""
    world = _world((_box("bus", 0.5, -3.6, 0.0, dims=(14.0, 2.6, 3.2)),))
    labels, ref = _labels(_render(world)), _raycast(world)
    seen = 0
    for c in range(6):
        band = _boundary(ref[c] == 1)
        assert ((labels[c] == 1) != (ref[c] == 1))[~band].sum() == 0, CAMERA_NAMES[c]
        seen += int((ref[c] == 1).sum() > 0)
    assert seen >= 3


def test_nearer_box_hides_farther_one() -> None:
    near = _box("near", 10.0, 0.0, 0.0, colour=MAGENTA)
    far = _box("far", 22.0, 0.4, 0.0, dims=(9.0, 2.5, 3.6), colour=CYAN)
    world = _world((far, near))  # order in the world must not matter
    labels, hit = _labels(_render(world, 448, 224)), _raycast(world, 448, 224)
    ref = np.choose(hit, [0, 2, 1])  # world index 0 (far) is cyan = 2, index 1 (near) magenta = 1
    ci = CAMERA_NAMES.index("CAM_FRONT")
    band = _boundary(ref[ci])
    assert (labels[ci] != ref[ci])[~band].sum() == 0
    assert (labels[ci] == 2).sum() > 50  # the tall truck shows above the car
    # where the near box is, the far one is not
    assert not ((labels[ci] == 2) & (ref[ci] == 1) & ~band).any()


def test_random_traffic_occlusion_matches_ray_casting() -> None:
    """Painter's order on random non-overlapping traffic (cars, buses, any yaw) agrees with a
    per-pixel ray cast in all six cameras (boundary pixels aside)."""
    rng = np.random.default_rng(0)
    for _ in range(3):
        boxes: list[tuple[float, ...]] = []
        while len(boxes) < 12:
            x, y = rng.uniform(-40, 40), rng.uniform(-15, 15)
            length = float(rng.choice([4.5, 4.5, 10.0, 12.0]))
            if np.hypot(x - 1, y) < length / 2 + 3.5:
                continue  # keep clear of the ego and its cameras
            if any(np.hypot(x - b[0], y - b[1]) < (length + b[2]) / 2 + 0.5 for b in boxes):
                continue
            yaw = (
                rng.uniform(-np.pi, np.pi)
                if rng.random() < 0.3
                else float(rng.choice([0.0, np.pi]))
            )
            boxes.append((x, y, length, yaw))
        vb = tuple(
            _box(f"b{i}", x, y, yaw, dims=(L, 1.9 if L < 5 else 2.5, 1.5 if L < 5 else 3.3),
                 colour=MAGENTA if i % 2 else CYAN)
            for i, (x, y, L, yaw) in enumerate(boxes)
        )  # fmt: skip
        world = _world(vb)
        labels, hit = _labels(_render(world, 320, 160)), _raycast(world, 320, 160)
        ref = np.where(hit == 0, 0, np.where(hit % 2 == 0, 1, 2))  # hit = index + 1
        bad = sum(((labels[c] != ref[c]) & ~_boundary(hit[c])).sum() for c in range(6))
        assert bad / labels.size < 5e-4


def test_ground_texture_is_where_the_camera_model_puts_it() -> None:
    """A drivable rectangle on grass: asphalt pixels must be where pixel rays hit the rectangle."""
    T = _world_T_ego()
    rect_ego = np.array([[4.0, -3.0], [30.0, -3.0], [30.0, 6.0], [4.0, 6.0]])
    rect_w = rect_ego @ T[:2, :2].T + T[:2, 3]
    smap = StaticMap(drivable_area=(rect_w,), bounds_xy_m=(0, -80, 100, 40))
    world = _world((), static_map=smap)
    img = _render(world, 448, 224)[CAMERA_NAMES.index("CAM_FRONT")].astype(int)
    grass = (img[..., 1] - img[..., 0]) > 12  # green dominates on grass, not on asphalt
    K, E = rig_cameras(448, 224)
    ci = CAMERA_NAMES.index("CAM_FRONT")
    u, v = np.meshgrid(np.arange(448.0), np.arange(224.0))
    d = (
        np.stack(
            [(u - K[ci, 0, 2]) / K[ci, 0, 0], (v - K[ci, 1, 2]) / K[ci, 1, 1], np.ones_like(u)], -1
        )
        @ E[ci, :3, :3].T
    )
    o = E[ci, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.nan)
    gx, gy = o[0] + s * d[..., 0], o[1] + s * d[..., 1]
    ground = np.isfinite(s) & (np.hypot(gx, gy) < 40)

    def in_rect(m: float) -> np.ndarray:
        return (gx > 4 - m) & (gx < 30 + m) & (gy > -3 - m) & (gy < 6 + m)

    inside = in_rect(0.0)
    # undecidable: within 0.2 m of the edge on the ground (bilinear texels, 0.15 m) or 1 px in the image
    band = (in_rect(0.2) & ~in_rect(-0.2)) | _boundary(inside) | ~ground
    assert ground.sum() > 10000 and (~band & inside).sum() > 1000 and (~band & ~inside).sum() > 1000
    assert (grass == inside)[~band].sum() == 0  # grass exactly where the ray misses the road


def test_ground_texture_windows_are_world_aligned() -> None:
    """Texture windows built around different points agree where they overlap (grain included),
    so re-centring while driving shows no jump."""
    m = demo_map()
    a = build_ground_texture(m, (120.0, 80.0), 60.0, 0.1)
    b = build_ground_texture(m, (151.3, 97.7), 60.0, 0.1)
    dx = round((b.origin_xy_m[0] - a.origin_xy_m[0]) / 0.1)
    dy = round((b.origin_xy_m[1] - a.origin_xy_m[1]) / 0.1)
    assert dx > 0 and dy > 0
    h, w = a.image.shape[0] - dy, a.image.shape[1] - dx
    diff = np.abs(a.image[dy:, dx:].astype(int) - b.image[:h, :w].astype(int))
    assert diff.mean() < 0.05 and np.percentile(diff, 99.9) <= 2


def test_general_pose_path_matches_planar_fast_path() -> None:
    """The slow ray-plane path (used for non-planar ego poses) agrees with the precomputed one."""
    world = demo_world()
    r = CameraRenderer(rig_camera_models(W, H))
    fast = r.render(world).astype(int)
    T = world.ego.world_T_ego.copy()
    T[2, 3] = 1e-7  # not exactly planar: forces the general path
    slow = r.render(replace(world, ego=replace(world.ego, world_T_ego=T))).astype(int)
    assert np.abs(fast - slow).mean() < 0.5


def test_lighting_and_jitter() -> None:
    world = _world((_box("a", 15.0, 0.0),))
    r = CameraRenderer(rig_camera_models(W, H))
    bright = r.render(world).astype(float).mean()
    dark = r.render(world, Lighting(brightness=0.3)).astype(float).mean()
    assert 0.25 < dark / bright < 0.35
    base = rig_camera_models(W, H)
    a = jitter_camera_models(base, np.random.default_rng(3))
    b = jitter_camera_models(base, np.random.default_rng(3))
    for m0, ma, mb in zip(base, a, b):
        np.testing.assert_array_equal(ma.pix_T_cam, mb.pix_T_cam)
        np.testing.assert_array_equal(ma.ego_T_cam, mb.ego_T_cam)
        assert np.abs(ma.ego_T_cam[:3, 3] - m0.ego_T_cam[:3, 3]).max() <= 0.05 + 1e-9
        dR = m0.ego_T_cam[:3, :3].T @ ma.ego_T_cam[:3, :3]
        assert np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) <= 2.0 + 1e-6
        assert abs(ma.pix_T_cam[0, 2] - m0.pix_T_cam[0, 2]) <= 40 * W / 1600 + 1e-9
    rig = SensorRig(
        SensorRigConfig(width=W, height=H, jitter=RigJitter(), render_radar=False), episode_seed=1
    )
    K1 = rig.pix_T_cam
    rig.new_episode(2)
    assert not np.allclose(K1, rig.pix_T_cam)
    rig.new_episode(1)
    np.testing.assert_array_equal(K1, rig.pix_T_cam)


# --- radar -----------------------------------------------------------------------------------------


def _box_boundary_distance(
    xy_ego: np.ndarray, boxes_ego: list[tuple[np.ndarray, float, float, float]]
) -> np.ndarray:
    """(N,) distance of ego-frame points to the nearest box outline; boxes as (centre, yaw, L, W)."""
    best = np.full(len(xy_ego), np.inf)
    for c, yaw, length, width in boxes_ego:
        R = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        p = np.abs((xy_ego - c) @ R.T) - np.array([length / 2, width / 2])
        outside = np.linalg.norm(np.maximum(p, 0), axis=1)
        inside = np.minimum(np.max(p, axis=1), 0)
        best = np.minimum(best, np.abs(outside + inside))
    return best


def _tolerance(xy_ego: np.ndarray, cfg: RadarConfig) -> np.ndarray:
    r = np.linalg.norm(xy_ego, axis=1)
    return (
        4.0
        * (cfg.range_noise_m + cfg.range_noise_per_m * r + r * np.deg2rad(cfg.azimuth_noise_deg))
        + 0.05
    )


@pytest.mark.parametrize("moving", [False, True])
def test_radar_returns_lie_on_box_surfaces(moving: bool) -> None:
    cfg = RadarConfig().without_clutter()
    speed = 9.0 if moving else 0.0
    boxes = (
        _box("a", 18.0, 0.0, 0.0, speed_mps=speed),
        _box("b", 5.0, 9.0, 0.5, speed_mps=0.5 * speed),
        _box("c", -15.0, -4.0, 3.1, dims=(10.0, 2.5, 3.2), speed_mps=speed),
        _box("d", 45.0, 3.5, np.pi, speed_mps=speed),
    )
    world = _world(boxes, ego_speed=8.0 if moving else 0.0)
    sim = RadarSimulator(rig_radars(), cfg)
    pts = sim.simulate(world, np.random.default_rng(0))
    assert len(pts) > 40
    ego_T_world = invert_rigid(world.ego.world_T_ego)
    for k in range(RADAR_SWEEPS):
        sel = pts.sweep == k
        for s in range(len(RADAR_NAMES)):
            m = sel & (pts.sensor == s)
            if not m.any():
                continue
            tau = float(pts.points[m, RADAR_FIELD_INDEX["time"]][0])
            boxes_ego = []
            for b in boxes:  # back-extrapolated box, in the keyframe ego frame
                cw = np.array(b.centre_xy_m) - tau * np.array(b.velocity_xy_mps)
                c = transform_points(ego_T_world, np.array([[cw[0], cw[1], 0.0]]))[0, :2]
                boxes_ego.append((c, b.heading_rad - EGO_YAW, b.length_m, b.width_m))
            xy = pts.points[m, :2].astype(float)
            # sensor-frame range for the noise model: relative to the radar at t - tau
            r_xy = xy - rig_radars()[s, :2, 3] + np.array([world.ego.speed_mps * tau, 0.0])
            d = _box_boundary_distance(xy, boxes_ego)
            assert (d <= _tolerance(r_xy, cfg)).all(), (k, s, d.max())


def test_radar_returns_only_from_radars_that_see_the_box() -> None:
    cfg = RadarConfig().without_clutter()
    sim = RadarSimulator(rig_radars(), cfg)
    ahead = sim.simulate(_world((_box("a", 25.0, 0.0),)), np.random.default_rng(1))
    assert len(ahead) > 0 and set(np.unique(ahead.sensor)) == {RADAR_NAMES.index("RADAR_FRONT")}
    left = sim.simulate(_world((_box("a", 2.4, 15.0, 1.57),)), np.random.default_rng(2))
    assert len(left) > 0 and set(np.unique(left.sensor)) == {RADAR_NAMES.index("RADAR_FRONT_LEFT")}
    # the FOV model itself: near beam +-45 deg to 70 m, +-60 deg to 20 m, far beam +-9 deg to 250 m
    r = np.array([10.0, 30.0, 30.0, 100.0, 100.0, 260.0])
    az = np.deg2rad([55.0, 55.0, 40.0, 8.0, 12.0, 0.0])
    np.testing.assert_array_equal(
        in_field_of_view(r, az, cfg), [True, False, True, True, False, False]
    )


def test_radar_doppler_is_relative_and_compensated() -> None:
    """Ego at 10 m/s: a lead car at the same speed has ~0 raw Doppler and ~+10 m/s compensated; an
    oncoming car at 10 m/s closes at ~20 m/s raw, ~10 m/s compensated, flagged oncoming."""
    cfg = RadarConfig().without_clutter()
    sim = RadarSimulator(rig_radars(), cfg)
    world = _world(
        (_box("lead", 25.0, 0.0, speed_mps=10.0), _box("onc", 40.0, 3.5, np.pi, speed_mps=10.0)),
        ego_speed=10.0,
    )
    pts = sim.simulate(world, np.random.default_rng(0))
    front = (pts.sensor == 0) & (pts.sweep == 0)
    f = {n: pts.points[front, i] for n, i in RADAR_FIELD_INDEX.items()}
    lead, onc = np.abs(f["y"]) < 1.5, f["y"] > 2.0
    assert lead.sum() > 0 and onc.sum() > 0
    assert np.abs(f["vx"][lead]).max() < 0.5 and (f["vx_comp"][lead] > 9.0).all()
    assert (f["vx"][onc] < -18.5).all() and (np.abs(f["vx_comp"][onc] + 10.0) < 1.0).all()
    assert (f["dyn_prop"][onc] == 2).mean() > 0.8


def test_radar_nearer_vehicle_shadows_farther_one() -> None:
    """Returns behind a vehicle (same line of sight from RADAR_FRONT) are mostly occluded."""
    cfg = RadarConfig().without_clutter()
    sim = RadarSimulator(rig_radars(), cfg)
    far_alone = _box("far", 30.0, 0.0, dims=(4.5, 1.9, 1.6))
    blocker = _box("near", 12.0, 0.0, dims=(4.5, 2.4, 1.6))
    n_alone, n_blocked = 0, 0
    for seed in range(4):
        pa = sim.simulate(_world((far_alone,)), np.random.default_rng(seed))
        pb = sim.simulate(_world((far_alone, blocker)), np.random.default_rng(seed))
        n_alone += int((pa.points[:, 0] > 26).sum())
        n_blocked += int((pb.points[:, 0] > 26).sum())
    assert n_alone > 40
    assert n_blocked < 0.25 * n_alone


def test_radar_fields_sweeps_and_time_lags() -> None:
    cfg = RadarConfig()
    pts = RadarSimulator(rig_radars(), cfg).simulate(demo_world(), np.random.default_rng(5))
    P = pts.points
    f = {n: P[:, i] for n, i in RADAR_FIELD_INDEX.items()}
    assert P.dtype == np.float32 and P.shape[1] == 19 and np.isfinite(P).all()
    assert 25 * 40 < len(pts) < RADAR_MAX_POINTS * 0.8
    counts = np.zeros((5, RADAR_SWEEPS), int)
    np.add.at(counts, (pts.sensor.astype(int), pts.sweep.astype(int)), 1)
    assert counts.max() <= cfg.max_returns_per_sweep
    assert (counts > 0).all()  # every radar contributes 5 sweeps
    for s in range(5):
        lags = [
            float(np.unique(f["time"][(pts.sensor == s) & (pts.sweep == k)])[0])
            for k in range(RADAR_SWEEPS)
        ]
        np.testing.assert_allclose(np.diff(lags), cfg.sweep_period_s, atol=1e-6)
        assert 0 <= lags[0] < cfg.sweep_period_s + 1e-6
        if s == 0:
            assert lags[0] == 0.0
    assert set(np.unique(f["dyn_prop"])) <= set(range(8))
    assert set(np.unique(f["ambig_state"])) <= set(range(5))
    assert set(np.unique(f["is_quality_valid"])) <= {0, 1}
    assert set(np.unique(f["pdh0"])) <= set(range(8))
    assert set(np.unique(f["invalid_state"])) <= set(range(0x12))
    for n in ("x_rms", "y_rms", "vx_rms", "vy_rms"):
        assert f[n].min() >= 0 and f[n].max() <= 31 and np.all(f[n] == np.round(f[n]))
    assert -30 < f["rcs"].min() and f["rcs"].max() < 40
    # ids are 0..n-1 within each radar sweep (before remove_close drops a few)
    assert f["id"].min() == 0 and f["id"].max() < cfg.max_returns_per_sweep
    # z: the radar's mounting height (no elevation measured)
    np.testing.assert_allclose(f["z"], rig_radars()[pts.sensor.astype(int), 2, 3], atol=1e-5)
    # velocities are radial: (vx, vy) parallel to the sensor-frame line of sight
    E = rig_radars()
    xyz_ego = P[:, :3].astype(float) + np.stack(
        [demo_world().ego.speed_mps * f["time"], 0 * f["time"], 0 * f["time"]], 1
    )
    p_r = np.einsum(
        "nji,nj->ni", E[pts.sensor.astype(int), :3, :3], xyz_ego - E[pts.sensor.astype(int), :3, 3]
    )
    cross = p_r[:, 0] * f["vy"] - p_r[:, 1] * f["vx"]
    assert np.abs(cross).max() < 1e-2 * (1 + np.abs(p_r[:, :2]).sum(1).max())
    # remove_close(2.2) in the sensor frame
    assert not ((np.abs(p_r[:, 0]) < 2.2) & (np.abs(p_r[:, 1]) < 2.2)).any()
    # static clutter seen from a moving ego: uncompensated Doppler ~ -ego speed projection, compensated ~ 0
    static = (f["dyn_prop"] == 1) | (f["dyn_prop"] == 3)
    assert np.median(np.hypot(f["vx_comp"][static], f["vy_comp"][static])) < 0.3
    assert np.median(np.hypot(f["vx"][static], f["vy"][static])) > 2.0


def test_same_seed_same_frame_and_seed_changes_radar() -> None:
    rig = SensorRig(SensorRigConfig(width=W, height=H))
    a = rig.render(demo_world(), "f", np.random.default_rng(7))
    b = SensorRig(SensorRigConfig(width=W, height=H)).render(
        demo_world(), "f", np.random.default_rng(7)
    )
    c = rig.render(demo_world(), "f", np.random.default_rng(8))
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.radar.points, b.radar.points)
    np.testing.assert_array_equal(a.radar.sensor, b.radar.sensor)
    assert a.meta == b.meta
    assert len(a.radar) != len(c.radar) or not np.array_equal(a.radar.points, c.radar.points)
    np.testing.assert_array_equal(a.images, c.images)  # cameras are noise-free


def test_sensor_frame_contract_and_demo_frame() -> None:
    f = demo_frame()
    f.validate()
    assert f.images.shape == (6, 112, 224, 3) and f.image_hw == (112, 224)
    K, E = rig_cameras(224, 112)
    np.testing.assert_allclose(f.pix_T_cam, K)
    np.testing.assert_allclose(f.ego_T_cam, E)
    np.testing.assert_allclose(f.ego_T_radar, rig_radars())
    assert (
        f.meta["source"] == "sim"
        and f.condition == "day"
        and f.meta["lighting"]["brightness"] == 1.0
    )
    json.dumps(f.meta)  # metadata stays JSON-serialisable (the dataset stores it as JSON)
    g = demo_frame()
    np.testing.assert_array_equal(f.images, g.images)
    np.testing.assert_array_equal(f.radar.points, g.radar.points)
    with pytest.raises(TypeError, match="Generator"):
        SensorRig(SensorRigConfig(width=W, height=H)).render(f_world(), "x", 3)  # type: ignore[arg-type]


def f_world() -> WorldState:
    return demo_world()


# --- dataset ---------------------------------------------------------------------------------------


def _target(seed: int) -> BEVTarget:
    rng = np.random.default_rng(seed)
    return BEVTarget(
        vehicle=(rng.random((200, 200)) < 0.05).astype(np.uint8),
        map=(rng.random((len(MAP_CLASSES), 200, 200)) < 0.3).astype(np.uint8),
        valid=np.ones((200, 200), np.uint8),
        visibility=rng.integers(0, 5, (200, 200)).astype(np.uint8) if seed % 2 else None,
    )


@pytest.mark.parametrize("codec", ["png", "jpg"])
def test_dataset_write_read_round_trip(tmp_path, codec: str) -> None:
    rig = SensorRig(SensorRigConfig(width=W, height=H))
    frames = [
        rig.render(advance_world(demo_world(), 0.5 * k), f"demo-{k}", np.random.default_rng(k))
        for k in range(2)
    ]
    targets = [_target(k) for k in range(2)]
    with DatasetWriter(tmp_path / "ds", image_codec=codec) as w:
        for k, (fr, tg) in enumerate(zip(frames, targets)):
            w.add(fr, tg, scenario="demo", seed=0, step=k)
    ds = FrameDataset(tmp_path / "ds")
    assert len(ds) == 2 and ds.info(1)["step"] == 1
    for k in range(2):
        fr, tg = ds[k - 2 if k else k]
        fr.validate()
        tg.validate()
        if codec == "png":
            np.testing.assert_array_equal(fr.images, frames[k].images)
        else:
            assert np.abs(fr.images.astype(int) - frames[k].images).mean() < 3.0
        np.testing.assert_array_equal(fr.radar.points, frames[k].radar.points)
        np.testing.assert_array_equal(fr.radar.sensor, frames[k].radar.sensor)
        np.testing.assert_array_equal(fr.radar.sweep, frames[k].radar.sweep)
        for name in ("pix_T_cam", "ego_T_cam", "ego_T_radar", "world_T_ego"):
            np.testing.assert_array_equal(getattr(fr, name), getattr(frames[k], name))
        assert (fr.frame_id, fr.timestamp_us, fr.condition, fr.meta) == (
            frames[k].frame_id,
            frames[k].timestamp_us,
            frames[k].condition,
            frames[k].meta,
        )
        np.testing.assert_array_equal(tg.stack(), targets[k].stack())
        assert (tg.visibility is None) == (targets[k].visibility is None)
    with pytest.raises(IndexError):
        ds[2]
    with pytest.raises(FileExistsError, match="overwrite"):
        DatasetWriter(tmp_path / "ds")
    index = json.loads((tmp_path / "ds" / "index.json").read_text())
    index["version"] = 99
    (tmp_path / "ds" / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetFormatError, match="version"):
        FrameDataset(tmp_path / "ds")


# --- CLIs and hygiene ------------------------------------------------------------------------------


def test_render_cli_demo_writes_png(tmp_path) -> None:
    assert (
        render_main(["--demo", "--steps", "2", "--every", "2", "--size", "tiny", "--out", str(tmp_path)])
        == 0
    )
    img = cv2.imread(str(tmp_path / "step_0000.png"))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 2000
    assert not (tmp_path / "step_0001.png").exists()


def test_dataset_cli_demo(tmp_path) -> None:
    out = tmp_path / "ds"
    assert (
        dataset_main(
            ["--demo", "--frames", "2", "--size", "tiny", "--image-codec", "jpg", "--out", str(out)]
        )
        == 0
    )
    ds = FrameDataset(out)
    assert len(ds) == 2 and ds.index["image_codec"] == "jpg" and ds.index["image_hw"] == [112, 224]
    frame, target = ds[1]
    frame.validate()
    target.validate()
    assert target.vehicle.sum() > 0 and target.map[0].sum() > 0  # the demo road and its cars
    assert dataset_main(["--demo", "--frames", "1", "--out", str(out)]) == 2  # refuses to overwrite


def test_cli_argument_errors_name_the_fix(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit):
        render_main(["--out", str(tmp_path)])
    assert "--scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        dataset_main(["--frames", "0", "--demo", "--out", str(tmp_path)])
    assert "--frames must be >= 1" in capsys.readouterr().err


def test_sim_sensors_import_no_torch() -> None:
    code = (
        "import sys, sim.sensors.camera, sim.sensors.radar, sim.sensors.rig, sim.sensors.demo, sim.tools.dataset, sim.tools.render; "
        "bad = [m for m in ('torch', 'corruptions', 'reports', 'bevcar.network.model') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stdout + res.stderr


def test_demo_sequence_is_a_moving_history() -> None:
    seq = demo_sequence(3)
    assert [f.timestamp_us for f in seq] == sorted(f.timestamp_us for f in seq)
    np.testing.assert_allclose(np.diff([f.timestamp_us for f in seq]), 100_000)
    assert not np.array_equal(seq[0].images, seq[-1].images)
    d = seq[-1].world_T_ego[:2, 3] - seq[0].world_T_ego[:2, 3]
    np.testing.assert_allclose(np.linalg.norm(d), 0.2 * 8.0)


def test_world_state_replace_keeps_working() -> None:
    """advance_world moves ego and vehicles at constant velocity (used by the demo CLIs)."""
    w0 = demo_world()
    w1 = advance_world(w0, 2.0)
    d = w1.ego.world_T_ego[:2, 3] - w0.ego.world_T_ego[:2, 3]
    np.testing.assert_allclose(np.linalg.norm(d), 2.0 * w0.ego.speed_mps)
    v0, v1 = w0.vehicles[0], w1.vehicles[0]
    np.testing.assert_allclose(
        np.subtract(v1.centre_xy_m, v0.centre_xy_m), 2.0 * np.array(v0.velocity_xy_mps)
    )
    assert replace(w1, time_s=0.0).time_s == 0.0
