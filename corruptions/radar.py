"""Radar corruptions (corruptions.md 3.3) on the contract's accumulated RadarPoints.

Frames. The contract stores xyz in the **ego frame at the keyframe** and velocities in each
radar's **sensor frame**. Measurement-model corruptions (range/azimuth noise, range cut, ghosts,
sector loss, yaw misalignment) work in the **sensor frame at the keyframe**: xyz are mapped with
inv(ego_T_radar[sensor]), changed and mapped back. For older sweeps this is the radar's pose at the
keyframe rather than at the sweep time (the contract keeps no per-sweep pose); the difference is the
ego motion over <= 0.4 s and does not matter for these error models. Velocity / RCS noise act on the
sensor-frame columns directly; dropout and outages are frame-free. Every corruption acts on all
accumulated sweeps (pitfall 3).

Random draws come from one stream per radar (seeded by radar name) and are made for every point of
that radar in array order, independently of severity (nested levels, see corruptions.base).
Per-scene choices (which radars are out, mounting yaw sign) use the scene key.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bevcar.contract import (
    RADAR_FIELD_INDEX,
    RADAR_MAX_POINTS,
    RADAR_NAMES,
    RADAR_SWEEPS,
    RadarPoints,
    SensorFrame,
    invert_rigid,
)

from .base import Context, level, make_rng, record, scene_key
from .camera_failures import pick_stale

X, Y, Z = RADAR_FIELD_INDEX["x"], RADAR_FIELD_INDEX["y"], RADAR_FIELD_INDEX["z"]
RCS = RADAR_FIELD_INDEX["rcs"]
VX, VY = RADAR_FIELD_INDEX["vx"], RADAR_FIELD_INDEX["vy"]
VXC, VYC = RADAR_FIELD_INDEX["vx_comp"], RADAR_FIELD_INDEX["vy_comp"]
DYN = RADAR_FIELD_INDEX["dyn_prop"]
TIME = RADAR_FIELD_INDEX["time"]
#: Minimum range BEVCar keeps (``remove_close`` 2.2 m, sensor frame); re-applied to injected points.
MIN_RANGE_M = 2.2
#: Half field of view used for injected clutter (ARS 408 near range: +-60 deg).
FOV_HALF_DEG = 60.0


def _rng(ctx: Context, name: str, frame: SensorFrame, sensor: int) -> np.random.Generator:
    return make_rng(ctx.seed, name, frame.frame_id, RADAR_NAMES[sensor])


def to_sensor_xyz(radar: RadarPoints, ego_T_radar: NDArray[np.floating]) -> NDArray[np.float64]:
    """(N, 3) point positions in their own radar's sensor frame (at the keyframe pose)."""
    inv = np.stack([invert_rigid(t) for t in ego_T_radar])[radar.sensor.astype(np.int64)]
    p = radar.points[:, [X, Y, Z]].astype(np.float64)
    return np.einsum("nij,nj->ni", inv[:, :3, :3], p) + inv[:, :3, 3]


def to_ego_xyz(xyz_sensor: NDArray[np.floating], sensor: NDArray[np.integer], ego_T_radar: NDArray[np.floating]) -> NDArray[np.float64]:
    """Inverse of :func:`to_sensor_xyz` for (N, 3) sensor-frame points."""
    t = np.asarray(ego_T_radar, np.float64)[np.asarray(sensor, np.int64)]
    return np.einsum("nij,nj->ni", t[:, :3, :3], np.asarray(xyz_sensor, np.float64)) + t[:, :3, 3]


def _with_xyz(radar: RadarPoints, xyz_ego: NDArray[np.floating]) -> RadarPoints:
    pts = radar.points.copy()
    pts[:, [X, Y, Z]] = xyz_ego.astype(np.float32)
    return RadarPoints(pts, radar.sensor.copy(), radar.sweep.copy())


def _per_sensor(radar: RadarPoints) -> list[tuple[int, NDArray[np.int64]]]:
    return [(s, np.flatnonzero(radar.sensor == s)) for s in range(len(RADAR_NAMES))]


# --- R1 position noise --------------------------------------------------------------------------

POSITION_SIGMA_R_M = (0.25, 0.5, 1.0, 2.0, 3.0)
POSITION_SIGMA_AZ_DEG = (0.5, 1.0, 2.0, 3.0, 5.0)


def radar_position_noise(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Range and azimuth noise in the sensor frame: r += N(0, s_r^2), phi += N(0, s_phi^2) (R1)."""
    name = "radar_position_noise"
    radar = frame.radar
    if len(radar) == 0:
        return frame.replace(meta=record(frame, name, severity, ctx.seed))
    xyz = to_sensor_xyz(radar, frame.ego_T_radar)
    s_r = level(POSITION_SIGMA_R_M, severity)
    s_a = math.radians(level(POSITION_SIGMA_AZ_DEG, severity))
    for s, idx in _per_sensor(radar):
        if len(idx) == 0:
            continue
        n = _rng(ctx, name, frame, s).standard_normal((len(idx), 2))
        r = np.hypot(xyz[idx, 0], xyz[idx, 1]) + s_r * n[:, 0]
        phi = np.arctan2(xyz[idx, 1], xyz[idx, 0]) + s_a * n[:, 1]
        r = np.abs(r)
        xyz[idx, 0], xyz[idx, 1] = r * np.cos(phi), r * np.sin(phi)
    out = _with_xyz(radar, to_ego_xyz(xyz, radar.sensor, frame.ego_T_radar))
    return frame.replace(radar=out, meta=record(frame, name, severity, ctx.seed))


# --- R2 velocity noise, R3 RCS noise ------------------------------------------------------------

VELOCITY_SIGMA_MPS = (0.1, 0.25, 0.5, 1.0, 2.0)
RCS_SIGMA_DB = (1.0, 2.0, 4.0, 6.0, 10.0)


def radar_velocity_noise(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Doppler error: one N(0, s_v^2 I) vector per point added to (vx, vy) and (vx_comp, vy_comp).

    Sensor frame (where the contract keeps velocities); the same vector goes to the raw and the
    compensated pair so they stay consistent (R2).
    """
    name = "radar_velocity_noise"
    sigma = level(VELOCITY_SIGMA_MPS, severity)
    pts = frame.radar.points.copy()
    for s, idx in _per_sensor(frame.radar):
        if len(idx):
            n = (sigma * _rng(ctx, name, frame, s).standard_normal((len(idx), 2))).astype(np.float32)
            pts[idx, VX] += n[:, 0]
            pts[idx, VY] += n[:, 1]
            pts[idx, VXC] += n[:, 0]
            pts[idx, VYC] += n[:, 1]
    out = RadarPoints(pts, frame.radar.sensor.copy(), frame.radar.sweep.copy())
    return frame.replace(radar=out, meta=record(frame, name, severity, ctx.seed))


def radar_rcs_noise(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """RCS fluctuation: rcs += N(0, sigma^2) dBsm (R3; RobuRCDet's sigma = 5 is about our 3-4)."""
    name = "radar_rcs_noise"
    sigma = level(RCS_SIGMA_DB, severity)
    pts = frame.radar.points.copy()
    for s, idx in _per_sensor(frame.radar):
        if len(idx):
            pts[idx, RCS] += (sigma * _rng(ctx, name, frame, s).standard_normal(len(idx))).astype(np.float32)
    out = RadarPoints(pts, frame.radar.sensor.copy(), frame.radar.sweep.copy())
    return frame.replace(radar=out, meta=record(frame, name, severity, ctx.seed))


# --- R4 dropout ---------------------------------------------------------------------------------

DROPOUT_P = (0.10, 0.25, 0.50, 0.75, 0.90)


def _uniform_per_point(ctx: Context, name: str, frame: SensorFrame) -> NDArray[np.float64]:
    u = np.empty(len(frame.radar))
    for s, idx in _per_sensor(frame.radar):
        if len(idx):
            u[idx] = _rng(ctx, name, frame, s).random(len(idx))
    return u


def radar_dropout(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Missed detections: each point of each sweep removed with probability p (R4), nested."""
    name = "radar_dropout"
    keep = _uniform_per_point(ctx, name, frame) >= level(DROPOUT_P, severity)
    return frame.replace(
        radar=frame.radar.select(keep),
        meta=record(frame, name, severity, ctx.seed, removed=int((~keep).sum())),
    )


# --- R5 ghosts / clutter ------------------------------------------------------------------------

GHOST_RATIO = (0.10, 0.25, 0.50, 1.00, 2.00)


def _ghosts_for_sensor(
    pts: NDArray[np.float32],
    xyz: NDArray[np.float64],
    sweep: NDArray[np.int8],
    ego_T: NDArray[np.float64],
    rho: float,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float32], NDArray[np.int8]]:
    """Ghost points (ego-frame xyz, all fields) and their sweeps for one radar.

    Per sweep with n real points, 2 n candidates are drawn (the level-5 count) and the first
    round(rho n) kept, so lower levels are subsets. Half multipath: a double bounce (same azimuth,
    range and velocity x2, RCS - 6 dB) or a mirror image across a vertical reflector parallel to
    the driving direction at 3-10 m lateral offset (RCS - 3..10 dB, velocity mirrored); half
    clutter: uniform in the +-60 deg FOV, range U(2.2, 100) m, RCS N(-5, 5^2) dBsm, static-world
    velocity (compensated N(0, 0.5^2), raw = compensated + a real point's ego term).
    """
    ks = np.unique(sweep)
    groups = [np.flatnonzero(sweep == k) for k in ks]
    n_real = np.array([len(g) for g in groups])
    n_max = np.rint(GHOST_RATIO[-1] * n_real).astype(int)
    n_use = np.rint(rho * n_real).astype(int)
    m = int(n_max.sum())
    slot = np.repeat(np.arange(len(ks)), n_max)  # which sweep group each candidate belongs to
    local = np.arange(m) - np.repeat(np.cumsum(n_max) - n_max, n_max)
    u_kind = rng.random(m)
    u_parent = rng.random(m)
    u_mp = rng.random(m)
    wall = rng.choice([-1.0, 1.0], m) * rng.uniform(3.0, 10.0, m)
    rcs_drop = rng.uniform(3.0, 10.0, m)
    az = np.radians(rng.uniform(-FOV_HALF_DEG, FOV_HALF_DEG, m))
    rng_m = rng.uniform(MIN_RANGE_M, 100.0, m)
    clutter_rcs = rng.normal(-5.0, 5.0, m)
    clutter_v = rng.normal(0.0, 0.5, (m, 2))
    keep = local < n_use[slot]
    starts = np.concatenate([[0], np.cumsum(n_real)[:-1]])
    order = np.concatenate(groups)
    parent = order[starts[slot] + np.minimum((u_parent * n_real[slot]).astype(int), n_real[slot] - 1)]

    g = pts[parent].copy()
    gx = xyz[parent].copy()
    vel = [VX, VY, VXC, VYC]
    dbl = (u_kind < 0.5) & (u_mp < 0.5)
    gx[dbl, :2] *= 2.0
    g[np.ix_(dbl, vel)] *= 2.0
    g[dbl, RCS] -= 6.0
    mir = (u_kind < 0.5) & (u_mp >= 0.5)
    rot, trans = ego_T[:3, :3], ego_T[:3, 3]
    if mir.any():
        p_ego = gx[mir] @ rot.T + trans
        p_ego[:, 1] = 2.0 * wall[mir] - p_ego[:, 1]
        gx[mir] = (p_ego - trans) @ rot
        flip = rot.T @ np.diag([1.0, -1.0, 1.0]) @ rot  # the mirror acting on sensor-frame vectors
        for a, b in ((VX, VY), (VXC, VYC)):
            v = np.stack([g[mir, a], g[mir, b], np.zeros(int(mir.sum()))], axis=1) @ flip.T
            g[mir, a], g[mir, b] = v[:, 0], v[:, 1]
        g[mir, RCS] -= rcs_drop[mir]
    clu = u_kind >= 0.5
    if clu.any():
        # other fields (time, rms, states) from a random real point of the same sweep; its
        # raw - compensated velocity is the ego-induced term near that azimuth
        ego_vx = pts[parent[clu], VX] - pts[parent[clu], VXC]
        ego_vy = pts[parent[clu], VY] - pts[parent[clu], VYC]
        gx[clu] = np.stack([rng_m[clu] * np.cos(az[clu]), rng_m[clu] * np.sin(az[clu]), np.zeros(int(clu.sum()))], 1)
        g[clu, RCS] = clutter_rcs[clu]
        g[clu, VXC], g[clu, VYC] = clutter_v[clu, 0], clutter_v[clu, 1]
        g[clu, VX] = clutter_v[clu, 0] + ego_vx
        g[clu, VY] = clutter_v[clu, 1] + ego_vy
        g[clu, DYN] = 1.0  # stationary
    keep &= np.hypot(gx[:, 0], gx[:, 1]) >= MIN_RANGE_M
    g, gx = g[keep], gx[keep]
    g[:, [X, Y, Z]] = (gx @ rot.T + trans).astype(np.float32)
    return g, ks[slot[keep]].astype(np.int8)


def radar_ghosts(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Ghost / clutter returns: n = rho * n_real extra points per radar and sweep (R5).

    Generated in the sensor frame, stored in the ego frame. Injected points closer than 2.2 m are
    removed, and the merged cloud is capped at RADAR_MAX_POINTS (3500) by keeping a uniform random
    subset of the injected points, so that real returns are never lost (pitfall 5b).
    """
    name = "radar_ghosts"
    radar = frame.radar
    rho = level(GHOST_RATIO, severity)
    xyz_all = to_sensor_xyz(radar, frame.ego_T_radar) if len(radar) else np.zeros((0, 3))
    new_pts, new_sensor, new_sweep = [], [], []
    for s, idx in _per_sensor(radar):
        if len(idx) == 0:
            continue
        ego_T = np.asarray(frame.ego_T_radar[s], np.float64)
        g, k = _ghosts_for_sensor(radar.points[idx], xyz_all[idx], radar.sweep[idx], ego_T, rho, _rng(ctx, name, frame, s))
        new_pts.append(g)
        new_sensor.append(np.full(len(g), s, np.int8))
        new_sweep.append(k)
    if not new_pts:
        return frame.replace(meta=record(frame, name, severity, ctx.seed, added=0))
    room = max(RADAR_MAX_POINTS - len(radar), 0)
    gp, gs, gk = np.concatenate(new_pts), np.concatenate(new_sensor), np.concatenate(new_sweep)
    if len(gp) > room:  # cap: a uniform random subset of the injected points, order kept
        prio = make_rng(ctx.seed, name, frame.frame_id, "cap").random(len(gp))
        sel = np.sort(np.argsort(prio, kind="stable")[:room])
        gp, gs, gk = gp[sel], gs[sel], gk[sel]
    out = RadarPoints(
        np.concatenate([radar.points, gp.astype(np.float32)]),
        np.concatenate([radar.sensor, gs]),
        np.concatenate([radar.sweep, gk]),
    )
    return frame.replace(radar=out, meta=record(frame, name, severity, ctx.seed, added=len(gp)))


# --- R6 outage, sweep loss; R7 blackout ---------------------------------------------------------


def radar_outage(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """k = severity distinct radars (per scene, nested permutation) deliver nothing (R6).

    All their sweeps are removed (pitfall 3); severity 5 equals radar_blackout.
    """
    name = "radar_outage"
    perm = make_rng(ctx.seed, name, scene_key(frame), "frame").permutation(len(RADAR_NAMES))
    dead = sorted(int(i) for i in perm[:severity])
    keep = ~np.isin(frame.radar.sensor, dead)
    return frame.replace(
        radar=frame.radar.select(keep),
        meta=record(frame, name, severity, ctx.seed, radars=[RADAR_NAMES[i] for i in dead]),
    )


def make_radar_outage_single(channel: str):  # noqa: ANN201 - returns a CorruptionFn
    """The deterministic variant ``radar_outage:<CHANNEL>``."""
    idx = RADAR_NAMES.index(channel)

    def fn(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
        return frame.replace(
            radar=frame.radar.select(frame.radar.sensor != idx),
            meta=record(frame, f"radar_outage:{channel}", severity, ctx.seed, radars=[channel]),
        )

    return fn


def radar_blackout(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """All five radars empty (R7, binary: report separately)."""
    return frame.replace(
        radar=RadarPoints.empty(), meta=record(frame, "radar_blackout", severity, ctx.seed, radars=list(RADAR_NAMES))
    )


SWEEP_LOSS_P = (0.1, 0.2, 0.4, 0.6, 0.8)


def radar_sweep_loss(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Each (radar, sweep) message dropped independently with probability p (R6 variant)."""
    name = "radar_sweep_loss"
    p = level(SWEEP_LOSS_P, severity)
    n_sweeps = max(RADAR_SWEEPS, int(frame.radar.sweep.max(initial=0)) + 1)
    lost = np.zeros((len(RADAR_NAMES), n_sweeps), bool)
    for s in range(len(RADAR_NAMES)):
        lost[s] = _rng(ctx, name, frame, s).random(n_sweeps) < p
    drop = lost[frame.radar.sensor.astype(np.int64), frame.radar.sweep.astype(np.int64)]
    msgs = [[RADAR_NAMES[s], int(k)] for s, k in zip(*np.nonzero(lost))]
    return frame.replace(radar=frame.radar.select(~drop), meta=record(frame, name, severity, ctx.seed, lost=msgs))


# --- R8 range loss ------------------------------------------------------------------------------

RANGE_MAX_M = (70.0, 50.0, 35.0, 25.0, 15.0)


def radar_range_loss(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Lower SNR (wet radome, attenuation): drop points with sensor-frame range > R_max (R8)."""
    name = "radar_range_loss"
    if len(frame.radar) == 0:
        return frame.replace(meta=record(frame, name, severity, ctx.seed))
    xyz = to_sensor_xyz(frame.radar, frame.ego_T_radar)
    keep = np.hypot(xyz[:, 0], xyz[:, 1]) <= level(RANGE_MAX_M, severity)
    return frame.replace(radar=frame.radar.select(keep), meta=record(frame, name, severity, ctx.seed))


# --- R9 latency ---------------------------------------------------------------------------------

#: [1, 2, 3, 5, 8] radar sweeps at ~13 Hz, in seconds.
RADAR_LAG_S = (0.077, 0.154, 0.231, 0.385, 0.615)


def radar_latency(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Stale radar: the returns of a frame ``lag`` older, used as if current (R9).

    The stale frame's points are in *its* keyframe ego frame and are passed on unchanged, i.e. the
    newest stale sweep is treated as taken at the reference pose and the relative compensation
    between stale sweeps is kept (corruptions.md R9). Needs ``ctx.history``; the closest older
    frame in time is used (at least one frame back); without history the frame is unchanged and
    the fallback logged.
    """
    name = "radar_latency"
    stale, lag = pick_stale(frame, ctx.history, level(RADAR_LAG_S, severity))
    if stale is None:
        return frame.replace(meta=record(frame, name, severity, ctx.seed, fallback="no history"))
    r = stale.radar
    out = RadarPoints(r.points.copy(), r.sensor.copy(), r.sweep.copy())
    return frame.replace(
        radar=out, meta=record(frame, name, severity, ctx.seed, lag_s=lag, source_frame=stale.frame_id)
    )


# --- R10 yaw misalignment, R11 sector loss (extras) ---------------------------------------------

YAW_MISALIGN_DEG = (0.5, 1.0, 2.0, 3.0, 5.0)


def radar_yaw_misalignment(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Mounting yaw error: points and velocity vectors rotated about the sensor z axis (R10).

    Sign random per radar and scene; magnitude from the table.
    """
    name = "radar_yaw_misalignment"
    radar = frame.radar
    mag = math.radians(level(YAW_MISALIGN_DEG, severity))
    signs = [1.0 if make_rng(ctx.seed, name, scene_key(frame), r).random() < 0.5 else -1.0 for r in RADAR_NAMES]
    if len(radar) == 0:
        return frame.replace(meta=record(frame, name, severity, ctx.seed, signs=signs))
    ang = np.asarray(signs)[radar.sensor.astype(np.int64)] * mag
    c, s = np.cos(ang), np.sin(ang)
    xyz = to_sensor_xyz(radar, frame.ego_T_radar)
    xyz[:, 0], xyz[:, 1] = c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1]
    out = _with_xyz(radar, to_ego_xyz(xyz, radar.sensor, frame.ego_T_radar))
    for a, b in ((VX, VY), (VXC, VYC)):
        va, vb = radar.points[:, a].astype(np.float64), radar.points[:, b].astype(np.float64)
        out.points[:, a] = (c * va - s * vb).astype(np.float32)
        out.points[:, b] = (s * va + c * vb).astype(np.float32)
    return frame.replace(radar=out, meta=record(frame, name, severity, ctx.seed, signs=signs))


SECTOR_WIDTH_DEG = (15.0, 30.0, 45.0, 60.0, 90.0)


def radar_sector_loss(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Partial radome blockage: one radar (per frame) loses an azimuth sector (R11).

    The radar and the sector centre (uniform in +-60 deg) do not depend on the level; the width
    grows with it, so lost sectors are nested.
    """
    name = "radar_sector_loss"
    rng = make_rng(ctx.seed, name, frame.frame_id, "frame")
    sensor = int(rng.integers(0, len(RADAR_NAMES)))
    centre = math.radians(rng.uniform(-FOV_HALF_DEG, FOV_HALF_DEG))
    half = math.radians(level(SECTOR_WIDTH_DEG, severity)) / 2
    radar = frame.radar
    if len(radar) == 0:
        return frame.replace(meta=record(frame, name, severity, ctx.seed, radar=RADAR_NAMES[sensor]))
    xyz = to_sensor_xyz(radar, frame.ego_T_radar)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    diff = np.angle(np.exp(1j * (az - centre)))
    drop = (radar.sensor == sensor) & (np.abs(diff) <= half)
    return frame.replace(
        radar=radar.select(~drop),
        meta=record(frame, name, severity, ctx.seed, radar=RADAR_NAMES[sensor], centre_deg=math.degrees(centre)),
    )
