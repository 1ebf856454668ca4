"""Radar corruptions (docs/corruptions.md, "Radar") on the contract's accumulated RadarPoints.

Frames. The contract stores xyz in the **ego frame at the keyframe** and velocities in each
radar's **sensor frame**. Measurement-model corruptions (range/azimuth noise, range cut, ghosts,
sector loss, yaw misalignment) work in the **sensor frame at the keyframe**: xyz are mapped with
inv(ego_T_radar[sensor]), changed and mapped back. For older sweeps this is the radar's pose at the
keyframe rather than at the sweep time (the contract keeps no per-sweep pose); the difference is the
ego motion over <= 0.4 s and does not matter for these error models. Velocity / RCS noise act on the
sensor-frame columns directly; dropout and outages are frame-free. Every corruption acts on all
accumulated sweeps (BEVCar reads all five per radar).

Random draws come from one stream per radar (seeded by radar name) and are made for every point of
that radar in array order, independently of severity (nested levels, see corruptions.base).
Per-scene choices (which radars are out, mounting yaw sign) use the scene key.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    RADAR_FIELD_INDEX,
    RADAR_MAX_POINTS,
    RADAR_NAMES,
    RADAR_SWEEPS,
    RadarPoints,
    SensorFrame,
    invert_rigid,
)

from .base import Context, CorruptionFn, level, make_rng, record, scene_key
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


def to_ego_xyz(
    xyz_sensor: NDArray[np.floating], sensor: NDArray[np.integer], ego_T_radar: NDArray[np.floating]
) -> NDArray[np.float64]:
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
            n = (sigma * _rng(ctx, name, frame, s).standard_normal((len(idx), 2))).astype(
                np.float32
            )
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
            pts[idx, RCS] += (sigma * _rng(ctx, name, frame, s).standard_normal(len(idx))).astype(
                np.float32
            )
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


def _ghost_candidates(
    sweep: NDArray[np.int8], rho: float, rng: np.random.Generator
) -> tuple[NDArray[np.int64], NDArray[np.int8], NDArray[np.float64], NDArray[np.float64]]:
    """Used ghost candidates of one radar: (parent index into its points, sweep, uniforms, normals).

    Per sweep with n real points, 2 n candidates are drawn (the level-5 count; common random
    numbers) and the first round(rho n) used, so lower levels are subsets of higher ones.
    """
    ks, inv, n_real = np.unique(sweep, return_inverse=True, return_counts=True)
    n_max = np.rint(GHOST_RATIO[-1] * n_real).astype(np.int64)
    n_use = np.rint(rho * n_real).astype(np.int64)
    m = int(n_max.sum())
    slot = np.repeat(np.arange(len(ks)), n_max)
    local = np.arange(m) - np.repeat(np.cumsum(n_max) - n_max, n_max)
    u = rng.random((m, 8))
    nrm = rng.standard_normal((m, 3))
    use = local < n_use[slot]
    slot, u, nrm = slot[use], u[use], nrm[use]
    order = np.argsort(inv, kind="stable")  # point indices grouped by sweep
    starts = np.cumsum(n_real) - n_real
    pick = np.minimum((u[:, 1] * n_real[slot]).astype(np.int64), n_real[slot] - 1)
    return order[starts[slot] + pick], ks[slot].astype(np.int8), u, nrm


def radar_ghosts(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Ghost / clutter returns: n = rho * n_real extra points per radar and sweep (R5).

    Generated in each radar's sensor frame, stored in the ego frame. Half multipath: a double
    bounce (same azimuth, range and velocity x2, RCS - 6 dB) or a mirror image across a vertical
    reflector parallel to the driving direction at 3-10 m lateral offset (RCS - 3..10 dB, velocity
    mirrored); half clutter: uniform in the +-60 deg FOV, range U(2.2, 100) m, RCS N(-5, 5^2) dBsm,
    static-world velocity (compensated N(0, 0.5^2), raw = compensated + the ego term of a real point
    of the same sweep, whose other fields it also copies). Injected points closer than 2.2 m are
    removed, and the merged cloud is capped at RADAR_MAX_POINTS (3500) by keeping a uniform random
    subset of the injected points, so that real returns are never lost.
    """
    name = "radar_ghosts"
    radar = frame.radar
    rho = level(GHOST_RATIO, severity)
    parents, sweeps, us, ns, sensors = [], [], [], [], []
    for s, idx in _per_sensor(radar):
        if len(idx) == 0:
            continue
        p, k, u, nrm = _ghost_candidates(radar.sweep[idx], rho, _rng(ctx, name, frame, s))
        parents.append(idx[p])
        sweeps.append(k)
        us.append(u)
        ns.append(nrm)
        sensors.append(np.full(len(p), s, np.int8))
    if not parents or sum(len(p) for p in parents) == 0:
        return frame.replace(meta=record(frame, name, severity, ctx.seed, added=0))
    parent, gk, u, nrm, gs = (np.concatenate(a) for a in (parents, sweeps, us, ns, sensors))
    ego_T = np.asarray(frame.ego_T_radar, np.float64)[gs.astype(np.int64)]
    rot, trans = ego_T[:, :3, :3], ego_T[:, :3, 3]
    g = radar.points[parent].copy()
    gx = np.einsum("nji,nj->ni", rot, g[:, [X, Y, Z]].astype(np.float64) - trans)  # sensor frame
    kind_mp, dbl_u = u[:, 0] < 0.5, u[:, 2] < 0.5
    vel = [VX, VY, VXC, VYC]
    # (a) double bounce
    dbl = kind_mp & dbl_u
    gx[dbl, :2] *= 2.0
    g[np.ix_(dbl, vel)] *= 2.0
    g[dbl, RCS] -= 6.0
    # (b) mirror across y_ego = wall: positions and velocity vectors mirrored in the ego frame
    mir = kind_mp & ~dbl_u
    if mir.any():
        wall = np.where(u[mir, 3] < 0.5, -1.0, 1.0) * (3.0 + 7.0 * u[mir, 4])
        r_m, t_m = rot[mir], trans[mir]
        p_ego = np.einsum("nij,nj->ni", r_m, gx[mir]) + t_m
        p_ego[:, 1] = 2.0 * wall - p_ego[:, 1]
        gx[mir] = np.einsum("nji,nj->ni", r_m, p_ego - t_m)
        for a, b in ((VX, VY), (VXC, VYC)):
            v = np.stack([g[mir, a], g[mir, b], np.zeros(int(mir.sum()))], axis=1).astype(
                np.float64
            )
            v_ego = np.einsum("nij,nj->ni", r_m, v)
            v_ego[:, 1] *= -1.0
            v = np.einsum("nji,nj->ni", r_m, v_ego)
            g[mir, a], g[mir, b] = v[:, 0], v[:, 1]
        g[mir, RCS] -= 3.0 + 7.0 * u[mir, 5]
    # clutter (other fields stay those of the parent: time, rms, states)
    clu = ~kind_mp
    if clu.any():
        az = np.radians(FOV_HALF_DEG * (2.0 * u[clu, 6] - 1.0))
        r = MIN_RANGE_M + (100.0 - MIN_RANGE_M) * u[clu, 7]
        ego_vx = g[clu, VX] - g[clu, VXC]
        ego_vy = g[clu, VY] - g[clu, VYC]
        gx[clu] = np.stack([r * np.cos(az), r * np.sin(az), np.zeros(len(r))], 1)
        cv = 0.5 * nrm[clu, 1:3]
        g[clu, RCS] = -5.0 + 5.0 * nrm[clu, 0]
        g[clu, VXC], g[clu, VYC] = cv[:, 0], cv[:, 1]
        g[clu, VX], g[clu, VY] = cv[:, 0] + ego_vx, cv[:, 1] + ego_vy
        g[clu, DYN] = 1.0  # stationary
    keep = np.hypot(gx[:, 0], gx[:, 1]) >= MIN_RANGE_M
    g[:, [X, Y, Z]] = (np.einsum("nij,nj->ni", rot, gx) + trans).astype(np.float32)
    g, gs, gk = g[keep], gs[keep], gk[keep]
    room = max(RADAR_MAX_POINTS - len(radar), 0)
    if len(g) > room:  # cap: a uniform random subset of the injected points, order kept
        prio = make_rng(ctx.seed, name, frame.frame_id, "cap").random(len(g))
        sel = np.sort(np.argsort(prio, kind="stable")[:room])
        g, gs, gk = g[sel], gs[sel], gk[sel]
    out = RadarPoints(
        np.concatenate([radar.points, g.astype(np.float32)]),
        np.concatenate([radar.sensor, gs]),
        np.concatenate([radar.sweep, gk]),
    )
    return frame.replace(radar=out, meta=record(frame, name, severity, ctx.seed, added=len(g)))


# --- R6 outage, sweep loss; R7 blackout ---------------------------------------------------------


def radar_outage(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """k = severity distinct radars (per scene, nested permutation) deliver nothing (R6).

    All their sweeps are removed (a dead radar sends no older sweep either); severity 5 equals
    radar_blackout.
    """
    name = "radar_outage"
    perm = make_rng(ctx.seed, name, scene_key(frame), "frame").permutation(len(RADAR_NAMES))
    dead = sorted(int(i) for i in perm[:severity])
    keep = ~np.isin(frame.radar.sensor, dead)
    return frame.replace(
        radar=frame.radar.select(keep),
        meta=record(frame, name, severity, ctx.seed, radars=[RADAR_NAMES[i] for i in dead]),
    )


def make_radar_outage_single(channel: str) -> CorruptionFn:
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
        radar=RadarPoints.empty(),
        meta=record(frame, "radar_blackout", severity, ctx.seed, radars=list(RADAR_NAMES)),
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
    return frame.replace(
        radar=frame.radar.select(~drop), meta=record(frame, name, severity, ctx.seed, lost=msgs)
    )


# --- R8 range loss ------------------------------------------------------------------------------

RANGE_MAX_M = (70.0, 50.0, 35.0, 25.0, 15.0)


def radar_range_loss(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Lower SNR (wet radome, attenuation): drop points with sensor-frame range > R_max (R8)."""
    name = "radar_range_loss"
    if len(frame.radar) == 0:
        return frame.replace(meta=record(frame, name, severity, ctx.seed))
    xyz = to_sensor_xyz(frame.radar, frame.ego_T_radar)
    keep = np.hypot(xyz[:, 0], xyz[:, 1]) <= level(RANGE_MAX_M, severity)
    return frame.replace(
        radar=frame.radar.select(keep), meta=record(frame, name, severity, ctx.seed)
    )


# --- R9 latency ---------------------------------------------------------------------------------

#: [1, 2, 3, 5, 8] radar sweeps at ~13 Hz, in seconds.
RADAR_LAG_S = (0.077, 0.154, 0.231, 0.385, 0.615)


def radar_latency(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Stale radar: the returns of a frame ``lag`` older, used as if current (R9).

    The stale frame's points are in *its* keyframe ego frame and are passed on unchanged, i.e. the
    newest stale sweep is treated as taken at the reference pose and the relative compensation
    between stale sweeps is kept (docs/corruptions.md, R9). Needs ``ctx.history``; the closest older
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
        radar=out,
        meta=record(frame, name, severity, ctx.seed, lag_s=lag, source_frame=stale.frame_id),
    )


def estimate_ego_velocity(frame: SensorFrame) -> tuple[NDArray[np.float64], str]:
    """Ego velocity (vx, vy) in m/s in the ego frame, and where it came from.

    ``meta['ego_velocity_mps']`` or ``meta['ego_speed_mps']`` (along x) when the producer gives
    it; else a robust least-squares fit to the radar: for every return the ego-induced Doppler
    term e = v_raw - v_comp satisfies e . r_hat = -v_ego . r_hat (radial projection; holds for
    nuScenes' radial raw velocities and for full-vector ones alike). Yaw rate is ignored.
    """
    v = frame.meta.get("ego_velocity_mps")
    if v is not None:
        return np.asarray(v, np.float64)[:2].copy(), "meta ego_velocity_mps"
    sp = frame.meta.get("ego_speed_mps")
    if sp is not None:
        return np.array([float(sp), 0.0]), "meta ego_speed_mps"
    radar = frame.radar
    if len(radar) < 3:
        return np.zeros(2), "none (fewer than 3 radar returns)"
    xyz = to_sensor_xyz(radar, frame.ego_T_radar)
    rot = np.asarray(frame.ego_T_radar, np.float64)[radar.sensor.astype(np.int64), :3, :3]
    rng_m = np.maximum(np.hypot(xyz[:, 0], xyz[:, 1]), 1e-6)
    r_hat = np.stack([xyz[:, 0] / rng_m, xyz[:, 1] / rng_m, np.zeros(len(xyz))], 1)
    p = radar.points.astype(np.float64)
    e = np.stack([p[:, VX] - p[:, VXC], p[:, VY] - p[:, VYC], np.zeros(len(p))], 1)
    a = np.einsum("nij,nj->ni", rot, r_hat)[:, :2]
    b = -np.einsum("ni,ni->n", e, r_hat)  # radial component, frame independent
    keep = np.ones(len(b), bool)
    sol = np.zeros(2)
    for _ in range(2):  # fit, drop outliers (moving targets, ghosts), refit
        sol = np.linalg.lstsq(a[keep], b[keep], rcond=None)[0]
        res = np.abs(a @ sol - b)
        keep = res <= 3.0 * max(float(np.median(res[keep])) * 1.4826, 0.05)
        if keep.sum() < 3:
            break
    return sol, "radar Doppler fit"


def radar_time_shift(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Radar clock late by dt: every return shown where it was dt earlier (R9, single frame).

    Kinematic version of radar_latency that needs no history: in the ego frame a return moves by
    + v_ego dt (the ego has moved on since the stale measurement) - v_target dt (the target's own
    motion, from its compensated radial velocity rotated to the ego frame). dt from the latency
    table; v_ego from :func:`estimate_ego_velocity`. Velocities and other fields are unchanged.
    """
    name = "radar_time_shift"
    dt = level(RADAR_LAG_S, severity)
    v_ego, src = estimate_ego_velocity(frame)
    radar = frame.radar
    if len(radar) == 0:
        return frame.replace(
            meta=record(frame, name, severity, ctx.seed, dt_s=dt, ego_velocity_source=src)
        )
    rot = np.asarray(frame.ego_T_radar, np.float64)[radar.sensor.astype(np.int64), :3, :3]
    p = radar.points
    v_t = np.stack([p[:, VXC], p[:, VYC], np.zeros(len(p))], 1).astype(np.float64)
    v_t = np.einsum("nij,nj->ni", rot, v_t)[:, :2]
    pts = p.copy()
    pts[:, [X, Y]] += ((v_ego[None, :] - v_t) * dt).astype(np.float32)
    out = RadarPoints(pts, radar.sensor.copy(), radar.sweep.copy())
    return frame.replace(
        radar=out,
        meta=record(
            frame,
            name,
            severity,
            ctx.seed,
            dt_s=dt,
            ego_velocity_mps=v_ego.tolist(),
            ego_velocity_source=src,
        ),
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
    signs = [
        1.0 if make_rng(ctx.seed, name, scene_key(frame), r).random() < 0.5 else -1.0
        for r in RADAR_NAMES
    ]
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
        return frame.replace(
            meta=record(frame, name, severity, ctx.seed, radar=RADAR_NAMES[sensor])
        )
    xyz = to_sensor_xyz(radar, frame.ego_T_radar)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    diff = np.angle(np.exp(1j * (az - centre)))
    drop = (radar.sensor == sensor) & (np.abs(diff) <= half)
    return frame.replace(
        radar=radar.select(~drop),
        meta=record(
            frame,
            name,
            severity,
            ctx.seed,
            radar=RADAR_NAMES[sensor],
            centre_deg=math.degrees(centre),
        ),
    )
