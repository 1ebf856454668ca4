"""A small deterministic synthetic SensorFrame: a ray-cast road scene in six cameras, plus radar.

Used in tests and benchmarks, and by the gallery with ``--source demo`` (this package's own
input, for when the simulator's demo drive is not wanted). The scene is a
straight four-lane road along world x with lane markings, sidewalks, grass, building facades at
|y| = 20 m, a sky gradient and a few box cars. The cameras use the nuScenes rig intrinsics and
extrinsics from ``bevcontract.rig_cameras`` scaled to the requested size, so geometry-aware
corruptions (fog on pseudo-depth, ego-motion blur about the principal point) behave as on real
frames. The ego drives at ``speed_mps`` along x; frame ``index`` is ``index * dt_s`` seconds into
the drive, so consecutive indices form a sequence for the temporal corruptions. Radar: five
radars, five sweeps (0.077 s apart) of returns from the cars, the facades and some clutter,
ego-motion compensated to the keyframe like BEVCar's loader, velocities in the sensor frame.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    RADAR_FIELD_INDEX,
    RADAR_FIELDS,
    RADAR_NAMES,
    RADAR_SWEEPS,
    RadarPoints,
    SensorFrame,
    invert_rigid,
    make_rigid,
    rig_cameras,
    rig_radars,
)

from .base import make_rng

SWEEP_DT_S = 0.077
WALL_Y_M = 20.0
WALL_HEIGHT_M = 12.0
#: (world x at t=0, y, speed along x m/s, colour) of the box cars; 4.5 x 1.8 x 1.5 m.
CARS: tuple[tuple[float, float, float, tuple[float, float, float]], ...] = (
    (16.0, 1.75, 12.0, (0.70, 0.10, 0.10)),
    (34.0, -1.75, 8.0, (0.15, 0.25, 0.65)),
    (-11.0, 1.75, 11.0, (0.85, 0.85, 0.85)),
    (9.0, 5.25, 6.0, (0.10, 0.10, 0.10)),
    (45.0, -5.25, -9.0, (0.80, 0.65, 0.10)),
    (-25.0, -5.25, -10.0, (0.20, 0.50, 0.25)),
)
CAR_SIZE_M = (4.5, 1.8, 1.5)


def _car_boxes(
    t_s: float, ego_x_m: float
) -> list[tuple[NDArray[np.float64], NDArray[np.float64], tuple[float, float, float]]]:
    """(min, max, colour) of every car in the ego frame at time t."""
    boxes = []
    for x0, y, v, col in CARS:
        cx = x0 + v * t_s - ego_x_m
        lo = np.array([cx - CAR_SIZE_M[0] / 2, y - CAR_SIZE_M[1] / 2, 0.0])
        hi = np.array([cx + CAR_SIZE_M[0] / 2, y + CAR_SIZE_M[1] / 2, CAR_SIZE_M[2]])
        boxes.append((lo, hi, col))
    return boxes


def _render_camera(
    k: NDArray[np.float64],
    e: NDArray[np.float64],
    hw: tuple[int, int],
    t_s: float,
    ego_x_m: float,
    rng: np.random.Generator,
) -> NDArray[np.uint8]:
    h, w = hw
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)
    d = pix @ (e[:3, :3] @ np.linalg.inv(k)).T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = e[:3, 3]
    inf = np.full((h, w), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d[..., 2] < -1e-6, -o[2] / d[..., 2], np.inf)
        t_wall = np.full((h, w), np.inf)
        for yw in (WALL_Y_M, -WALL_Y_M):
            t = np.where(d[..., 1] * np.sign(yw) > 1e-6, (yw - o[1]) / d[..., 1], np.inf)
            z = o[2] + t * d[..., 2]
            t = np.where((z >= 0) & (z <= WALL_HEIGHT_M), t, np.inf)
            t_wall = np.minimum(t_wall, t)
        t_car, car_id, car_axis = inf.copy(), np.full((h, w), -1), np.zeros((h, w), int)
        for ci, (lo, hi, _) in enumerate(_car_boxes(t_s, ego_x_m)):
            t1, t2 = (lo - o) / d, (hi - o) / d
            tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
            tnear, tfar = tmin.max(-1), tmax.min(-1)
            hit = (tnear < tfar) & (tnear > 0) & (tnear < t_car)
            t_car = np.where(hit, tnear, t_car)
            car_id = np.where(hit, ci, car_id)
            car_axis = np.where(hit, tmin.argmax(-1), car_axis)
    img = np.zeros((h, w, 3))
    # sky gradient
    elev = np.clip(d[..., 2], 0, 1)[..., None]
    img[:] = np.array([0.75, 0.85, 0.95]) * (1 - elev) + np.array([0.30, 0.50, 0.85]) * elev
    t_best = np.minimum(np.minimum(t_ground, t_wall), t_car)
    p = o + np.where(np.isfinite(t_best), t_best, 0)[..., None] * d
    xw = p[..., 0] + ego_x_m
    # ground
    g = np.isfinite(t_ground) & (t_ground <= t_best)
    ay = np.abs(p[..., 1])
    road = g & (ay < 7.0)
    img[road] = 0.33
    dash = road & (np.abs(ay - 3.5) < 0.08) & (np.mod(xw, 9.0) < 3.0)
    solid = road & ((ay < 0.12) | (np.abs(ay - 6.8) < 0.1))
    img[dash | (solid & (ay >= 0.12))] = 0.92
    img[solid & (ay < 0.12)] = (0.9, 0.75, 0.2)
    walk = g & (ay >= 7.0) & (ay < 10.0)
    img[walk] = 0.62
    img[walk & (np.mod(xw, 2.0) < 0.06)] = 0.5
    img[g & (ay >= 10.0)] = (0.25, 0.45, 0.20)
    # facades
    wl = np.isfinite(t_wall) & (t_wall <= t_best) & ~g
    block = np.floor(xw / 15.0).astype(int)
    hue = np.stack(
        [
            0.55 + 0.2 * np.sin(block * 1.3),
            0.45 + 0.15 * np.sin(block * 2.1),
            0.4 + 0.1 * np.cos(block),
        ],
        -1,
    )
    img[wl] = hue[wl]
    win = (
        wl
        & (np.mod(xw, 3.0) > 0.8)
        & (np.mod(xw, 3.0) < 2.2)
        & (np.mod(p[..., 2], 3.0) > 1.0)
        & (np.mod(p[..., 2], 3.0) < 2.2)
    )
    img[win] = (0.15, 0.2, 0.3)
    # cars
    cr = (car_id >= 0) & (t_car <= t_best)
    cols = np.array([c for *_, c in CARS])
    shade = np.array([0.85, 0.7, 1.0])[car_axis]
    img[cr] = cols[car_id[cr]] * shade[cr, None]
    glass = cr & (p[..., 2] > 0.95) & (p[..., 2] < 1.35) & (car_axis != 2)
    img[glass] = (0.1, 0.12, 0.15)
    img += rng.normal(0.0, 0.015, img.shape)
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)


def _radar_points(
    ego_T_radar: NDArray[np.float64],
    t_s: float,
    ego_x_m: float,
    speed_mps: float,
    rng: np.random.Generator,
) -> RadarPoints:
    fi = RADAR_FIELD_INDEX
    rows, sensors, sweeps = [], [], []
    for s in range(len(RADAR_NAMES)):
        ego_T = ego_T_radar[s]
        r_T_ego = invert_rigid(ego_T)
        for k in range(RADAR_SWEEPS):
            lag = k * SWEEP_DT_S
            ts = t_s - lag
            ego_x_then = ego_x_m - speed_mps * lag
            pts, vel, rcs, dyn = [], [], [], []
            # cars: closest point of each box plus two jittered neighbours
            sensor_pos = ego_T[:3, 3] + np.array([ego_x_then - ego_x_m, 0, 0])
            for (lo, hi, _), (_, _, v, _) in zip(_car_boxes(ts, ego_x_m), CARS):
                c = np.clip(sensor_pos, lo, hi)
                for j in range(3):
                    q = c + (rng.uniform(-0.6, 0.6, 3) * [1, 1, 0] if j else 0)
                    q[2] = 0.5
                    pts.append(q)
                    vel.append([v, 0.0])
                    rcs.append(rng.uniform(5, 15))
                    dyn.append(0)
            # facades: returns every ~4 m of wall
            for yw in (WALL_Y_M, -WALL_Y_M):
                xs = np.arange(-100, 100, 4.0) + rng.uniform(-1, 1, 50)
                take = rng.random(50) < 0.3
                for x in xs[take]:
                    pts.append([x, yw, 0.5])
                    vel.append([0.0, 0.0])
                    rcs.append(rng.uniform(-5, 5))
                    dyn.append(1)
            # clutter
            for _ in range(6):
                pts.append([rng.uniform(-60, 60), rng.uniform(-25, 25), 0.3])
                vel.append([0.0, 0.0])
                rcs.append(rng.normal(-8, 3))
                dyn.append(1)
            p_ego = np.asarray(pts, float)
            p_sensor = p_ego @ r_T_ego[:3, :3].T + r_T_ego[:3, 3]
            rngm = np.hypot(p_sensor[:, 0], p_sensor[:, 1])
            az = np.degrees(np.arctan2(p_sensor[:, 1], p_sensor[:, 0]))
            ok = (rngm > 2.2) & (rngm < 100) & (np.abs(az) < 60)
            if not ok.any():
                continue
            p_ego, p_sensor, rngm = p_ego[ok], p_sensor[ok], rngm[ok]
            v_abs = np.concatenate([np.asarray(vel)[ok], np.zeros((ok.sum(), 1))], 1)
            v_rel = v_abs - np.array([speed_mps, 0, 0])
            rhat = p_sensor[:, :2] / rngm[:, None]
            rot = r_T_ego[:3, :3]
            vr_raw = np.sum((v_rel @ rot.T)[:, :2] * rhat, 1)
            vr_comp = np.sum((v_abs @ rot.T)[:, :2] * rhat, 1)
            n = len(p_ego)
            row = np.zeros((n, len(RADAR_FIELDS)), np.float32)
            row[:, [fi["x"], fi["y"], fi["z"]]] = p_ego
            row[:, fi["dyn_prop"]] = np.asarray(dyn)[ok]
            row[:, fi["id"]] = np.arange(n)
            row[:, fi["rcs"]] = np.asarray(rcs)[ok]
            row[:, fi["vx"]], row[:, fi["vy"]] = vr_raw * rhat[:, 0], vr_raw * rhat[:, 1]
            row[:, fi["vx_comp"]], row[:, fi["vy_comp"]] = (
                vr_comp * rhat[:, 0],
                vr_comp * rhat[:, 1],
            )
            row[:, fi["is_quality_valid"]] = 1
            row[:, fi["ambig_state"]] = 3
            row[:, [fi["x_rms"], fi["y_rms"], fi["vx_rms"], fi["vy_rms"]]] = (5, 5, 17, 17)
            row[:, fi["pdh0"]] = 1
            row[:, fi["time"]] = lag
            rows.append(row)
            sensors.append(np.full(n, s, np.int8))
            sweeps.append(np.full(n, k, np.int8))
    if not rows:
        return RadarPoints.empty()
    return RadarPoints(np.concatenate(rows), np.concatenate(sensors), np.concatenate(sweeps))


@lru_cache(maxsize=8)
def _build(
    height: int, width: int, index: int, seed: int, speed_mps: float, dt_s: float
) -> SensorFrame:
    k, e = rig_cameras(width, height)
    ego_T_radar = rig_radars()
    t_s = index * dt_s
    ego_x = speed_mps * t_s
    imgs = np.stack(
        [
            _render_camera(
                k[i],
                e[i],
                (height, width),
                t_s,
                ego_x,
                make_rng(seed, "demo_frame", f"{index}", f"cam{i}"),
            )
            for i in range(6)
        ]
    )
    radar = _radar_points(
        ego_T_radar, t_s, ego_x, speed_mps, make_rng(seed, "demo_frame", f"{index}", "radar")
    )
    return SensorFrame(
        images=imgs,
        pix_T_cam=k,
        ego_T_cam=e,
        radar=radar,
        ego_T_radar=ego_T_radar,
        world_T_ego=make_rigid(np.eye(3), np.array([ego_x, 0.0, 0.0])),
        timestamp_us=1_000_000 + round(t_s * 1e6),
        frame_id=f"demo-{seed}-{index:04d}",
        condition="day",
        meta={"scene": f"demo-{seed}", "source": "corruptions.demo_frame"},
    )


def demo_frame(
    height: int = 448,
    width: int = 896,
    index: int = 0,
    seed: int = 0,
    speed_mps: float = 10.0,
    dt_s: float = 0.1,
) -> SensorFrame:
    """The synthetic frame number ``index`` of a drive (deterministic in all arguments).

    Returns fresh arrays each call (the rendering is cached), so callers may modify them freely.
    """
    return _build(int(height), int(width), int(index), int(seed), float(speed_mps), float(dt_s)).copy()


def demo_sequence(n: int, height: int = 448, width: int = 896, seed: int = 0) -> list[SensorFrame]:
    """``n`` consecutive demo frames (0.1 s apart), for temporal corruptions."""
    return [demo_frame(height, width, i, seed) for i in range(n)]
