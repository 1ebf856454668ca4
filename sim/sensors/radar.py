"""Synthetic nuScenes-like radar returns (five Continental ARS 408-21) from a WorldState.

Why: BEVCar's radar branch consumes the accumulated, uncompensated nuScenes point cloud (xyz in
the keyframe ego frame, rcs, vx, vy, time lag); the synthetic returns must match that layout and
its statistics (sparse, noisy, a few points per vehicle, static clutter, ghosts) rather than be a
perfect ray-cast.

Model per radar and sweep (all randomness from the Generator passed in):

* **Timing**: sweeps every ``sweep_period_s`` (~13 Hz). RADAR_FRONT's keyframe sweep has lag 0; the
  other radars run unsynchronised with a phase lag drawn per frame in [0, period). Sweep k has
  lag ``phase + k * period``. Earlier sweeps use poses back-extrapolated at constant velocity from
  the current WorldState (ego along its forward axis, vehicles along their world velocity).
* **Vehicles**: a vehicle inside the field of view (near beam +-45 deg to 70 m, +-60 deg to 20 m;
  far beam +-9 deg to 250 m) is detected with a range- and size-dependent probability and gives
  1 + Poisson returns on its footprint edges that face the radar (weighted by the projected edge
  length). Returns whose line of sight crosses another vehicle are mostly dropped (occlusion).
* **Noise**: polar noise on range and azimuth, Doppler noise; RCS by vehicle size plus noise.
* **Velocities**: the radial (Doppler) velocity only, split into x/y along the line of sight in the
  radar frame; ``vx, vy`` relative to the moving radar (not compensated), ``vx_comp, vy_comp``
  relative to the ground.
* **Clutter**: static returns (kerb scatterers from the map's walkway edges, persistent in the
  world, plus random ground clutter) and multipath ghosts behind real targets.
* Then, as BEVCar's loader does: ``remove_close(2.2)`` in the sensor frame (|x| < 2.2 and
  |y| < 2.2), xyz moved to the ego frame at the keyframe, time lag appended.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from bevcontract import RADAR_FIELD_INDEX, RADAR_FIELDS, RADAR_NAMES, RADAR_SWEEPS, RadarPoints
from sim.world.state import StaticMap, WorldState

_F = RADAR_FIELD_INDEX


@dataclass(frozen=True)
class RadarConfig:
    """Parameters of the synthetic ARS 408-21 (quoted datasheet figures; docs/data-contract.md)."""

    sweep_period_s: float = 1.0 / 13.0
    n_sweeps: int = RADAR_SWEEPS
    near_range_m: float = 70.0
    near_fov_deg: float = 45.0
    near_ext_range_m: float = 20.0
    near_ext_fov_deg: float = 60.0
    far_range_m: float = 250.0
    far_fov_deg: float = 9.0
    min_range_m: float = 0.2
    #: 1-sigma noise: range grows with distance (base + per metre), azimuth, Doppler, RCS
    range_noise_m: float = 0.08
    range_noise_per_m: float = 0.002
    azimuth_noise_deg: float = 0.3
    velocity_noise_mps: float = 0.08
    rcs_noise_db: float = 2.0
    #: mean extra returns per detected car (on top of one), scales with size and proximity
    returns_per_car: float = 2.0
    #: mean random ground-clutter returns per sweep and radar
    clutter_per_sweep: float = 42.0
    #: detection probability of a persistent kerb scatterer in the field of view
    kerb_detect_prob: float = 0.35
    kerb_spacing_m: float = 4.0
    #: probability that a vehicle return spawns a multipath ghost
    ghost_prob: float = 0.06
    #: cap on raw returns of one radar in one sweep (the ARS 408 reports at most ~250 clusters)
    max_returns_per_sweep: int = 125
    #: BEVCar's remove_close radius in the sensor frame
    remove_close_m: float = 2.2
    #: unsynchronised radars (random phase per frame); False: all radars in phase with RADAR_FRONT
    random_phase: bool = True

    def without_clutter(self) -> RadarConfig:
        """The same radar with clutter, kerb scatterers and ghosts off (for geometric checks)."""
        return replace(self, clutter_per_sweep=0.0, kerb_detect_prob=0.0, ghost_prob=0.0)


def _category_scale(category: str) -> tuple[float, float, float]:
    """(detection factor, returns factor, RCS offset dB vs. a car) per category."""
    if category.startswith("vehicle.bicycle"):
        return 0.45, 0.3, -12.0
    if category.startswith("vehicle.motorcycle"):
        return 0.65, 0.4, -7.0
    if category.startswith(
        ("vehicle.truck", "vehicle.bus", "vehicle.trailer", "vehicle.construction")
    ):
        return 1.0, 1.8, 8.0
    return 1.0, 1.0, 0.0


_KERB_CACHE: dict[int, tuple[StaticMap, NDArray[np.float64]]] = {}


def kerb_scatterers(static_map: StaticMap, spacing_m: float) -> NDArray[np.float64]:
    """(K, 2) world points every ``spacing_m`` along the walkway outlines (kerbs, poles, fences);
    persistent in the world so clutter is consistent across sweeps and frames. Cached per map."""
    key = id(static_map)
    hit = _KERB_CACHE.get(key)
    if hit is not None and hit[0] is static_map:
        return hit[1]
    pts = []
    for poly in static_map.walkway:
        p = np.asarray(poly, dtype=np.float64)
        if len(p) < 2:
            continue
        ring = np.vstack([p, p[:1]])
        seg = np.linalg.norm(np.diff(ring, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        # deterministic, irregular spacing (fixed hash of the map size, not a random draw)
        ts = np.arange(0.5 * spacing_m, s[-1], spacing_m)
        ts = ts + 0.35 * spacing_m * np.sin(ts * 1.7)
        pts.append(np.stack([np.interp(ts, s, ring[:, 0]), np.interp(ts, s, ring[:, 1])], axis=1))
    out = np.concatenate(pts) if pts else np.zeros((0, 2))
    if len(_KERB_CACHE) > 4:
        _KERB_CACHE.clear()
    _KERB_CACHE[key] = (static_map, out)
    return out


def in_field_of_view(
    r_m: NDArray[np.float64], az_rad: NDArray[np.float64], cfg: RadarConfig
) -> NDArray[np.bool_]:
    """Whether returns at range ``r_m`` and azimuth ``az_rad`` (radar frame) are inside either beam."""
    a = np.abs(np.rad2deg(az_rad))
    near = ((r_m <= cfg.near_range_m) & (a <= cfg.near_fov_deg)) | (
        (r_m <= cfg.near_ext_range_m) & (a <= cfg.near_ext_fov_deg)
    )
    far = (r_m <= cfg.far_range_m) & (a <= cfg.far_fov_deg)
    return (near | far) & (r_m >= cfg.min_range_m)


def _detection_prob(
    r_m: NDArray[np.float64], az_rad: NDArray[np.float64], cfg: RadarConfig
) -> NDArray[np.float64]:
    """Detection probability of a car-sized target: high up close, fading towards each beam's end."""
    a = np.abs(np.rad2deg(az_rad))
    near = np.where(r_m < 25.0, 0.97, 0.97 - 0.5 * (r_m - 25.0) / (cfg.near_range_m - 25.0))
    near = np.where(a <= cfg.near_fov_deg, near, np.where(r_m <= cfg.near_ext_range_m, 0.8, 0.0))
    near = np.where(r_m <= cfg.near_range_m, near, 0.0)
    far = np.where(a <= cfg.far_fov_deg, np.clip(0.95 - 0.7 * r_m / cfg.far_range_m, 0.0, 1.0), 0.0)
    far = np.where(r_m <= cfg.far_range_m, far, 0.0)
    return np.clip(np.maximum(near, far), 0.0, 1.0)


@dataclass
class _Returns:
    """Raw returns of all radar sweeps before field encoding (radar frame of each sweep)."""

    s: NDArray[np.int64]  # (M,) sensor-sweep index (sensor * n_sweeps + sweep)
    xy: NDArray[np.float64]  # (M, 2) radar-frame position, metres
    v_rel: NDArray[np.float64]  # (M,) radial velocity relative to the radar, m/s (+ = receding)
    v_gnd: NDArray[np.float64]  # (M,) radial velocity relative to the ground, m/s
    rcs: NDArray[np.float64]  # (M,) dBsm
    kind: NDArray[np.int8]  # (M,) 0 vehicle, 1 static clutter, 2 ghost
    speed: NDArray[np.float64]  # (M,) ground speed of the source, m/s
    cross: NDArray[np.bool_]  # (M,) source moves mostly across the line of sight

    def take(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> _Returns:
        return _Returns(*(getattr(self, f)[keep] for f in _Returns.__dataclass_fields__))

    @staticmethod
    def cat(parts: list[_Returns]) -> _Returns:
        return _Returns(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in _Returns.__dataclass_fields__)
        )


def _rotate(
    v: NDArray[np.float64], c: NDArray[np.float64], s: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rotate (..., 2) vectors by the angle with cosine ``c`` and sine ``s`` (broadcast over ...)."""
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _segment_hits_boxes(
    end_xy: NDArray[np.float64],
    s_idx: NDArray[np.int64],
    corners: NDArray[np.float64],
    centres: NDArray[np.float64],
    yaws: NDArray[np.float64],
    half_lw: NDArray[np.float64],
    own: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """(M,) whether the segment radar origin -> end_xy[m] crosses any box other than own[m].

    Everything in the radar frame of each return's sensor sweep ``s_idx`` (M,): corners (S, V, 4, 2),
    centres (S, V, 2), yaws (S, V), half_lw (V, 2). A cheap azimuth/range screen picks candidate
    pairs, then an exact slab test in the box frame decides. The last 10 cm before the end point
    are ignored so a return on a box's edge is not occluded by that edge.
    """
    M = len(end_xy)
    if M == 0 or centres.shape[1] == 0:
        return np.zeros(M, bool)
    c_az = np.arctan2(corners[..., 1], corners[..., 0])  # (S, V, 4)
    az_lo, az_hi = c_az.min(-1), c_az.max(-1)
    r_lo = np.linalg.norm(corners, axis=-1).min(-1)
    p_az = np.arctan2(end_xy[:, 1], end_xy[:, 0])
    p_r = np.linalg.norm(end_xy, axis=1)
    cand = (
        (p_az[:, None] >= az_lo[s_idx])
        & (p_az[:, None] <= az_hi[s_idx])
        & (p_r[:, None] > r_lo[s_idx])
    )
    cand[np.arange(M), own] = False
    mi, vi = np.nonzero(cand)
    hit = np.zeros(M, bool)
    if len(mi) == 0:
        return hit
    si = s_idx[mi]
    ctr, yaw, half = centres[si, vi], yaws[si, vi], half_lw[vi]
    c, s = np.cos(yaw), np.sin(yaw)
    o_b = _rotate(-ctr, c, -s)  # radar origin in the box frame (P, 2)
    d = _rotate(end_xy[mi] - ctr, c, -s) - o_b
    t_max = np.clip(1.0 - 0.1 / np.maximum(p_r[mi], 1e-6), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o_b) * inv
        t2 = (half - o_b) * inv
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    pair_hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin <= t_max)
    hit[mi[pair_hit]] = True
    return hit


class RadarSimulator:
    """The five radars of the rig; call :meth:`simulate` once per keyframe.

    All radars and sweeps are simulated together as S = 5 * n_sweeps "sensor sweeps" (vectorised
    over sweeps, vehicles and returns), which keeps a frame at a few milliseconds.
    """

    def __init__(
        self, ego_T_radar: NDArray[np.float64], config: RadarConfig = RadarConfig()
    ) -> None:
        self.ego_T_radar = np.asarray(ego_T_radar, dtype=np.float64)
        if self.ego_T_radar.shape != (len(RADAR_NAMES), 4, 4):
            raise ValueError(
                f"ego_T_radar must be ({len(RADAR_NAMES)}, 4, 4), got {self.ego_T_radar.shape}"
            )
        self.config = config

    def sweep_lags_s(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """(5 radars, n_sweeps) time lag of every sweep behind the keyframe, seconds (>= 0)."""
        cfg = self.config
        phase = (
            rng.uniform(0.0, cfg.sweep_period_s, len(RADAR_NAMES))
            if cfg.random_phase
            else np.zeros(5)
        )
        phase[0] = 0.0  # RADAR_FRONT defines the keyframe time
        return phase[:, None] + cfg.sweep_period_s * np.arange(cfg.n_sweeps)[None, :]

    def simulate(self, world: WorldState, rng: np.random.Generator) -> RadarPoints:
        """Accumulated returns of all radars and sweeps (contract layout, see module docstring)."""
        cfg = self.config
        n_sw = cfg.n_sweeps
        tau = self.sweep_lags_s(rng).reshape(-1)  # (S,)
        sensor = np.repeat(np.arange(len(RADAR_NAMES)), n_sw)  # (S,)
        sweep = np.tile(np.arange(n_sw), len(RADAR_NAMES))  # (S,)
        world_T_ego = np.asarray(world.ego.world_T_ego, dtype=np.float64)
        ego_speed = float(world.ego.speed_mps)
        ego_yaw_w = float(np.arctan2(world_T_ego[1, 0], world_T_ego[0, 0]))
        E = self.ego_T_radar[sensor]  # (S, 4, 4)
        r_yaw = np.arctan2(E[:, 1, 0], E[:, 0, 0])  # radar yaw in the ego frame
        # ego at t - tau is shifted back along the keyframe ego x axis (constant velocity)
        ego_shift_x = -ego_speed * tau  # (S,)
        r_pos_ego = E[:, :2, 3] + np.stack([ego_shift_x, np.zeros_like(tau)], 1)
        ce, se = np.cos(ego_yaw_w), np.sin(ego_yaw_w)
        r_pos_w = world_T_ego[:2, 3] + _rotate(r_pos_ego, ce, se)  # (S, 2)
        r_yaw_w = ego_yaw_w + r_yaw
        cw, sw = np.cos(r_yaw_w), np.sin(r_yaw_w)  # world <- radar rotation per sensor sweep
        v_radar = np.stack(
            [np.cos(r_yaw) * ego_speed, -np.sin(r_yaw) * ego_speed], 1
        )  # radar's own velocity, radar frame

        parts = [
            self._vehicle_returns(world, rng, tau, r_pos_w, r_yaw_w, cw, sw, v_radar),
            self._clutter_returns(world, rng, r_pos_w, cw, sw, v_radar),
        ]
        ret = (
            _Returns.cat([p for p in parts if p is not None])
            if any(p is not None for p in parts)
            else None
        )
        if ret is None or len(ret.s) == 0:
            return RadarPoints.empty()
        # cap per sensor sweep (random subset) and assign cluster ids 0..n-1 within each sweep
        key = rng.random(len(ret.s))
        order = np.lexsort((key, ret.s))
        ret = ret.take(order)
        first = np.searchsorted(ret.s, ret.s, side="left")
        rank = np.arange(len(ret.s)) - first
        keep = rank < cfg.max_returns_per_sweep
        ret, rank = ret.take(keep), rank[keep]
        pts = self._encode(ret, rng, tau[ret.s])
        pts[:, RADAR_FIELD_INDEX["id"]] = rank
        # remove_close in the sensor frame, as BEVCar's loader does
        far = ~((np.abs(pts[:, 0]) < cfg.remove_close_m) & (np.abs(pts[:, 1]) < cfg.remove_close_m))
        pts, ret = pts[far], ret.take(far)
        # sensor frame -> ego at t - tau -> keyframe ego frame (xyz only; velocities stay in the radar frame)
        Es = E[ret.s]
        xyz = np.einsum("nij,nj->ni", Es[:, :3, :3], pts[:, :3]) + Es[:, :3, 3]
        xyz[:, 0] += ego_shift_x[ret.s]
        pts[:, :3] = xyz
        return RadarPoints(
            pts.astype(np.float32), sensor[ret.s].astype(np.int8), sweep[ret.s].astype(np.int8)
        )

    # -- returns of vehicles -----------------------------------------------------------------------

    def _vehicle_returns(
        self,
        world: WorldState,
        rng: np.random.Generator,
        tau: NDArray[np.float64],
        r_pos_w: NDArray[np.float64],
        r_yaw_w: NDArray[np.float64],
        cw: NDArray[np.float64],
        sw: NDArray[np.float64],
        v_radar: NDArray[np.float64],
    ) -> _Returns | None:
        """Surface returns (and their multipath ghosts) of every vehicle in every sensor sweep."""
        cfg = self.config
        veh = world.vehicles
        V, S = len(veh), len(tau)
        if V == 0:
            return None
        centres_w = np.array([v.centre_xy_m for v in veh], dtype=np.float64)
        vel_w = np.array([v.velocity_xy_mps for v in veh], dtype=np.float64)
        yaw_w = np.array([v.heading_rad for v in veh], dtype=np.float64)
        half_lw = 0.5 * np.array([[v.length_m, v.width_m] for v in veh], dtype=np.float64)
        scales = np.array([_category_scale(v.category) for v in veh], dtype=np.float64)
        area = 4 * half_lw[:, 0] * half_lw[:, 1]
        # back-extrapolated vehicles in each sensor sweep's radar frame: (S, V, ...)
        c_, s_ = cw[:, None], sw[:, None]
        ctr = _rotate(
            centres_w[None] - vel_w[None] * tau[:, None, None] - r_pos_w[:, None], c_, -s_
        )
        yaw = yaw_w[None] - r_yaw_w[:, None]
        vel = _rotate(np.broadcast_to(vel_w, (S, V, 2)), c_, -s_)
        c, s = np.cos(yaw), np.sin(yaw)
        fwd = np.stack([c, s], -1) * half_lw[None, :, :1]
        left = np.stack([-s, c], -1) * half_lw[None, :, 1:]
        corners = np.stack(
            [ctr + fwd + left, ctr + fwd - left, ctr - fwd - left, ctr - fwd + left], 2
        )  # (S,V,4,2)
        a, b = corners, np.roll(corners, -1, axis=2)  # edges a -> b: front, right, rear, left
        mid = 0.5 * (a + b)
        u_f, u_l = np.stack([c, s], -1), np.stack([-s, c], -1)
        normal = np.stack([u_f, -u_l, -u_f, u_l], 2)  # outward edge normals (S, V, 4, 2)
        facing = -(normal * mid).sum(-1) / (
            np.linalg.norm(mid, axis=-1) + 1e-9
        )  # cos incidence, > 0 faces the radar
        weight = np.where(facing > 0, np.linalg.norm(b - a, axis=-1) * facing, 0.0)  # (S, V, 4)
        pts_r = np.concatenate(
            [corners, ctr[:, :, None]], 2
        )  # corners + centre for FOV / detection
        pr = np.linalg.norm(pts_r, axis=-1)
        paz = np.arctan2(pts_r[..., 1], pts_r[..., 0])
        in_fov = in_field_of_view(pr, paz, cfg).any(-1)
        p_det = _detection_prob(pr, paz, cfg).max(-1) * scales[None, :, 0]
        rng_c = pr[..., 4]
        detected = in_fov & (weight.sum(-1) > 0) & (rng.random((S, V)) < p_det)
        si, vi0 = np.nonzero(detected)
        if len(si) == 0:
            return None
        size = np.clip(area[vi0] / 8.3, 0.3, 4.0)
        lam = (
            cfg.returns_per_car
            * scales[vi0, 1]
            * np.sqrt(size)
            * np.clip(1.3 - rng_c[si, vi0] / 60.0, 0.25, 1.3)
        )
        n = 1 + rng.poisson(lam)
        sm, vm = np.repeat(si, n), np.repeat(vi0, n)
        n_m = np.repeat(n, n)
        w_m = weight[sm, vm]
        cum = np.cumsum(w_m, axis=1)
        pick = (cum < rng.random(len(sm))[:, None] * cum[:, -1:]).sum(1).clip(0, 3)
        t = rng.random(len(sm))[:, None]
        a_m, b_m = a[sm, vm, pick], b[sm, vm, pick]
        xy = a_m + t * (b_m - a_m)
        r = np.linalg.norm(xy, axis=1)
        keep = in_field_of_view(r, np.arctan2(xy[:, 1], xy[:, 0]), cfg)
        occluded = _segment_hits_boxes(xy, sm, corners, ctr, yaw, half_lw, vm)
        keep &= ~(occluded & (rng.random(len(sm)) < 0.9))
        sm, vm, xy, n_m = sm[keep], vm[keep], xy[keep], n_m[keep]
        u = xy / np.maximum(np.linalg.norm(xy, axis=1, keepdims=True), 1e-9)
        v_t = vel[sm, vm]
        v_g = (v_t * u).sum(1)
        v_r = ((v_t - v_radar[sm]) * u).sum(1)
        speed = np.linalg.norm(v_t, axis=1)
        cross = np.abs(v_g) < 0.5 * speed
        rcs = (
            10.0 * np.log10(np.clip(area[vm], 0.5, None))
            + scales[vm, 2]
            + 1.0
            - 10.0 * np.log10(n_m)
        )  # energy shared
        out = [_Returns(sm, xy, v_r, v_g, rcs, np.zeros(len(sm), np.int8), speed, cross)]
        # multipath ghosts: behind the target, roughly along the same line of sight
        g = rng.random(len(sm)) < cfg.ghost_prob
        if g.any():
            f = rng.uniform(1.6, 2.1, int(g.sum()))
            gr = np.linalg.norm(xy[g], axis=1) * f
            gaz = np.arctan2(xy[g, 1], xy[g, 0]) + rng.normal(0, np.deg2rad(2.0), len(gr))
            gxy = np.stack([gr * np.cos(gaz), gr * np.sin(gaz)], 1)
            out.append(
                _Returns(
                    sm[g],
                    gxy,
                    v_r[g] * f,
                    v_g[g] * f,
                    rcs[g] - 8.0,
                    np.full(len(gr), 2, np.int8),
                    speed[g],
                    cross[g],
                )
            )
        return _Returns.cat(out)

    # -- static clutter ----------------------------------------------------------------------------

    def _clutter_returns(
        self,
        world: WorldState,
        rng: np.random.Generator,
        r_pos_w: NDArray[np.float64],
        cw: NDArray[np.float64],
        sw: NDArray[np.float64],
        v_radar: NDArray[np.float64],
    ) -> _Returns | None:
        """Static returns: persistent kerb scatterers of the map plus random ground clutter."""
        cfg = self.config
        S = len(r_pos_w)
        s_parts, xy_parts = [], []
        if cfg.kerb_detect_prob > 0:
            kerbs_w = kerb_scatterers(world.static_map, cfg.kerb_spacing_m)
            if len(kerbs_w):
                kr = _rotate(
                    kerbs_w[None] - r_pos_w[:, None], cw[:, None], -sw[:, None]
                )  # (S, K, 2)
                rr = np.linalg.norm(kr, axis=-1)
                sel = in_field_of_view(rr, np.arctan2(kr[..., 1], kr[..., 0]), cfg) & (rr < 60.0)
                sel &= rng.random(sel.shape) < cfg.kerb_detect_prob
                si, ki = np.nonzero(sel)
                s_parts.append(si)
                xy_parts.append(kr[si, ki])
        if cfg.clutter_per_sweep > 0:
            n_cl = rng.poisson(cfg.clutter_per_sweep, S)
            si = np.repeat(np.arange(S), n_cl)
            m = len(si)
            far_share = rng.random(m) < 0.15
            r = np.where(
                far_share,
                rng.uniform(5, 150, m),
                cfg.near_range_m * np.sqrt(rng.uniform(0.0016, 1.0, m)),
            )
            lim = np.where(
                far_share,
                cfg.far_fov_deg,
                np.where(r < cfg.near_ext_range_m, cfg.near_ext_fov_deg, cfg.near_fov_deg),
            )
            az = np.deg2rad(rng.uniform(-1, 1, m) * lim)
            s_parts.append(si)
            xy_parts.append(np.stack([r * np.cos(az), r * np.sin(az)], 1))
        if not s_parts:
            return None
        si = np.concatenate(s_parts)
        xy = np.concatenate(xy_parts)
        m = len(si)
        u = xy / np.maximum(np.linalg.norm(xy, axis=1, keepdims=True), 1e-9)
        v_r = -(u * v_radar[si]).sum(1)
        return _Returns(
            si,
            xy,
            v_r,
            np.zeros(m),
            rng.normal(-2.0, 5.0, m),
            np.ones(m, np.int8),
            np.zeros(m),
            np.zeros(m, bool),
        )

    def _encode(
        self, ret: _Returns, rng: np.random.Generator, tau_s: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Noise + every nuScenes radar field; (M, 19) in RADAR_FIELDS order, xyz in the radar frame."""
        cfg = self.config
        M = len(ret.xy)
        out = np.zeros((M, len(RADAR_FIELDS)), np.float64)
        if M == 0:
            return out
        r = np.linalg.norm(ret.xy, axis=1)
        az = np.arctan2(ret.xy[:, 1], ret.xy[:, 0])
        sig_r = cfg.range_noise_m + cfg.range_noise_per_m * r
        r_n = np.maximum(r + rng.normal(0, 1, M) * sig_r, cfg.min_range_m)
        az_n = az + rng.normal(0, np.deg2rad(cfg.azimuth_noise_deg), M)
        ux, uy = np.cos(az_n), np.sin(az_n)
        dv = rng.normal(0, cfg.velocity_noise_mps, M)
        v_rel = ret.v_rel + dv
        v_gnd = ret.v_gnd + dv
        out[:, _F["x"]] = r_n * ux
        out[:, _F["y"]] = r_n * uy
        out[:, _F["z"]] = 0.0  # the ARS 408 measures no elevation
        # dynamic property
        moving = ret.speed > 0.5
        dyn = np.where(moving, 0, 1)
        dyn = np.where(moving & (v_gnd < -0.5) & ~ret.cross, 2, dyn)  # oncoming
        dyn = np.where(moving & ret.cross, 6, dyn)  # crossing moving
        veh_stopped = (ret.kind == 0) & ~moving
        dyn = np.where(veh_stopped, np.where(rng.random(M) < 0.6, 7, 1), dyn)
        static = ret.kind == 1
        dyn = np.where(static, rng.choice([1, 3, 5], M, p=[0.7, 0.2, 0.1]), dyn)
        dyn = np.where(rng.random(M) < 0.03, 4, dyn)  # unknown
        out[:, _F["dyn_prop"]] = dyn
        out[:, _F["rcs"]] = (
            np.round((ret.rcs + rng.normal(0, cfg.rcs_noise_db, M)) * 2.0) / 2.0
        )  # 0.5 dB steps
        out[:, _F["vx"]] = v_rel * ux
        out[:, _F["vy"]] = v_rel * uy
        out[:, _F["vx_comp"]] = v_gnd * ux
        out[:, _F["vy_comp"]] = v_gnd * uy
        out[:, _F["is_quality_valid"]] = 1
        ghost = ret.kind == 2
        amb = np.where(static & (rng.random(M) < 0.3), 4, 3)
        amb = np.where(ghost & (rng.random(M) < 0.5), 1, amb)
        out[:, _F["ambig_state"]] = amb
        # quality classes (sensor codes 0..31, coarser with range); not metres
        out[:, _F["x_rms"]] = np.clip(np.round(17 + 3 * r / 100 + rng.integers(0, 3, M)), 0, 31)
        out[:, _F["y_rms"]] = np.clip(np.round(17 + 6 * r / 100 + rng.integers(0, 4, M)), 0, 31)
        out[:, _F["vx_rms"]] = np.clip(np.round(17 + rng.integers(0, 3, M)), 0, 31)
        out[:, _F["vy_rms"]] = np.clip(np.round(3 + rng.integers(0, 3, M)), 0, 31)
        remarks = np.array([0x04, 0x08, 0x09, 0x0A, 0x0B, 0x0C, 0x0F, 0x10, 0x11])
        invalid = np.array([0x01, 0x02, 0x03, 0x05, 0x06, 0x07, 0x0D, 0x0E])
        u = rng.random(M)
        inv = np.zeros(M)
        p_rem = np.where(ghost, 0.3, np.where(static, 0.12, 0.04))
        p_inv = np.where(ghost, 0.3, np.where(static, 0.08, 0.01))
        inv = np.where(u < p_rem, remarks[rng.integers(0, len(remarks), M)], inv)
        inv = np.where(
            (u >= p_rem) & (u < p_rem + p_inv), invalid[rng.integers(0, len(invalid), M)], inv
        )
        out[:, _F["invalid_state"]] = inv
        pdh = np.where(ret.kind == 0, 1, rng.integers(1, 6, M))
        out[:, _F["pdh0"]] = np.where(ghost, rng.integers(3, 8, M), pdh)
        out[:, _F["time"]] = tau_s
        return out


def simulate_radar(
    world: WorldState,
    ego_T_radar: NDArray[np.float64],
    rng: np.random.Generator,
    config: RadarConfig = RadarConfig(),
) -> RadarPoints:
    """Functional shortcut for :meth:`RadarSimulator.simulate`."""
    return RadarSimulator(ego_T_radar, config).simulate(world, rng)
