"""A deterministic, attributable BEV planner (design and rationale: docs/planner.md).

Why this design: it has no learned parameters, so closed-loop outcomes reflect perception, and
every decision can be traced to a BEV channel: vehicle cells in the corridor -> IDM lead gap
(phantom braking / missed obstacles), perceived stop lines and crossings -> stopping targets at
red signals, perceived drivable area -> end-of-road stops. Route and reference path are
privileged simulator data (:class:`RouteView`); the planner never sees the environment.

Pipeline per step (10 Hz):

1. corridor = ego footprint width + 2 x 0.3 m swept along the reference path in 0.5 m slices up
   to ``H = min(50 m, 4 s * v + 10 m)``; a slice is *occupied* when at least
   ``min_hits`` lateral samples (0.5 m apart, i.e. about 0.5 m^2) have P(vehicle) >= tau;
2. lead gap = distance from the ego's front bumper to the first occupied slice; an alpha-beta
   tracker on the gap gives the lead speed (v_lead = 0 while the track is younger than 3 frames);
3. IDM (a_max 1.5, b 2.0, T 1.5 s, s0 2 m, v0 = speed limit) on the lead and on every stopping
   target (treated as a standing obstacle), clamped to [-6, 2] m/s^2; emergency brake at
   -6 m/s^2 when the TTC to the lead along the path is < 1 s;
4. pure pursuit (lookahead max(3 m, 1 s * v)) on the reference path -> curvature (1/m).

Additions needed for a < 2 % oracle collision rate in the SUMO suites (all configurable in
:class:`PlannerConfig`):

* assured clear distance: v0 is capped so the ego can stop within the BEV range
  (``sqrt(2 * 5 m/s^2 * 44 m)`` ~ 21 m/s); the 50 m grid cannot see further;
* curve speed: a constant deceleration that reaches each curve ahead at ``a_lat <= 2.5 m/s^2``;
* give way at minor links and permissive greens (``RouteView.yield_at_m``): wait at the entry
  while perceived vehicles occupy 30 m around the conflict point (ego corridor excluded);
* pedestrians on a crossing in the path (``RouteView.pedestrian_at_m``, privileged because
  BEVCar does not segment pedestrians): a stopping target 2 m before them;
* junction caution: inside junction interiors (and 12 m after) the first 8 m of the corridor are
  widened by 1.5 m per side, so crossing or corner-cutting vehicles are braked for.

All of them read only the perceived BEV (plus privileged route data), so their failures are
perception failures and stay attributable.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcontract import DEFAULT_GRID, BEVGrid, invert_rigid, rig_cameras, REF_CAMERA_INDEX
from sim.world.route import SLICE_M, RouteView  # the planner's route input (also re-exported)
from sim.world.state import EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTRE_M, EGO_WIDTH_M

#: BEV channels the planner reads.
DRIVABLE_CH, CROSSING_CH, STOP_LINE_CH, VEHICLE_CH = 0, 2, 4, 7
#: Braking for a curve starts once reaching its speed needs this much deceleration (m/s^2).
CURVE_BRAKE_ONSET_MPS2 = 1.0
#: A waiting ego gives way to vehicles that moved within this many frames (1 s at 10 Hz).
YIELD_MOTION_FRAMES = 10
#: Closer than this (m) to a stopping target the ego stands still instead of creeping on.
STOP_HOLD_M = 0.3
#: A required stop (stop line, give-way entry) is kept while it needs at most this deceleration.
FEASIBLE_STOP_DECEL_MPS2 = 5.0
#: Below this speed a required stop is always kept (the ego creeps up to its line).
CREEP_SPEED_MPS = 3.0
#: A stopping target up to this far behind the front bumper still counts (the ego stands on it).
STOP_BEHIND_TOLERANCE_M = 0.5
#: Below this speed the ego is waiting (the give-way zone is then judged by motion).
WAITING_SPEED_MPS = 0.5
#: Below this speed the ego stands; on an empty road it does not brake further.
STANDSTILL_MPS = 0.05
#: The corridor reaches HORIZON_TIME_S of travel plus HORIZON_BASE_M (capped by horizon_max_m).
HORIZON_TIME_S = 4.0
HORIZON_BASE_M = 10.0
#: The planner's terms in priority order (a tie goes to the earlier); ``emergency`` overrides all.
TERMS: tuple[str, ...] = ("lead", "curve", "stop", "pedestrian", "yield", "drivable_end")
#: Every reason a plan can give: the terms, ``free`` (lead term on an empty corridor), the
#: emergency brake and ``no path``.
REASONS: tuple[str, ...] = ("free", *TERMS, "emergency", "no path")


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters (defaults explained in docs/planner.md)."""

    tau: float = 0.5
    a_max_mps2: float = 1.5
    b_comf_mps2: float = 2.0
    headway_s: float = 1.5
    s0_m: float = 2.0
    accel_min_mps2: float = -6.0
    accel_max_mps2: float = 2.0
    emergency_ttc_s: float = 1.0
    corridor_margin_m: float = 0.3
    horizon_max_m: float = 50.0
    min_hits: int = 2
    track_min_age: int = 3
    alpha: float = 0.5
    beta: float = 0.2
    persist_frames: int = 1
    lookahead_min_m: float = 3.0
    lookahead_s: float = 1.0
    curvature_max_1pm: float = 0.5
    lat_accel_max_mps2: float = 2.5
    stop_margin_m: float = 1.0
    pedestrian_gap_m: float = 2.0
    stop_search_before_m: float = 15.0
    stop_search_after_m: float = 3.0
    stop_fallback: bool = True
    drivable_gap_m: float = 3.0
    drivable_check_m: float = 20.0
    yield_radius_m: float = 30.0
    near_range_m: float = 8.0
    near_widen_m: float = 1.5
    yield_min_cells: int = 4
    sight_distance_m: float = 44.0
    sight_decel_mps2: float = 5.0
    ego_length_m: float = EGO_LENGTH_M
    ego_width_m: float = EGO_WIDTH_M


@dataclass(frozen=True)
class PlanOutput:
    """One planner decision and the evidence behind it (for attribution)."""

    accel_mps2: float
    curvature_1pm: float
    lead_gap_m: float
    lead_speed_mps: float
    lead_ttc_s: float
    emergency: bool
    stop_target_m: float
    reason: str
    corridor_rows: NDArray[np.int64] = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    corridor_cols: NDArray[np.int64] = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    corridor_slice: NDArray[np.int64] = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    front_offset_m: float = 0.0

    def corridor_mask(self, grid: BEVGrid = DEFAULT_GRID) -> NDArray[np.bool_]:
        """(Z, X) bool corridor of this step."""
        m = np.zeros((grid.Z, grid.X), dtype=bool)
        m[self.corridor_rows, self.corridor_cols] = True
        return m


@dataclass(frozen=True)
class Term:
    """One candidate acceleration of the planner and why.

    ``stop_target_m``: the stopping target it brakes for (m ahead of the front bumper), reported
    in :attr:`PlanOutput.stop_target_m` when the term is the running minimum at its turn (or
    always, ``target_counts_always``: a feasible required stop)."""

    reason: str
    accel_mps2: float
    stop_target_m: float = math.inf
    target_counts_always: bool = False


@dataclass(frozen=True)
class _Cells:
    """BEV cells sampled along the path: ``idx`` (K,) path sample indices, ``r`` / ``c`` (K, L)
    row / col (clipped into the grid) of L lateral samples each, ``ok`` (K, L) inside the grid."""

    idx: NDArray[np.int64]
    r: NDArray[np.int64]
    c: NDArray[np.int64]
    ok: NDArray[np.bool_]


@dataclass(frozen=True)
class _Geometry:
    """Everything of one plan that depends on the route and the speed only, not on perception:
    path arc length and normals (ego frame), curve acceleration, pure-pursuit curvature and the
    BEV cells each term samples (corridor, widened junction near field, stop-line search,
    drivable centre line). The corridor's cell list (rows, cols, slice index of its in-grid cells)
    goes into every PlanOutput."""

    s: NDArray[np.float64]
    normal: NDArray[np.float64]
    a_curve: float
    curvature_1pm: float
    corridor: _Cells
    corridor_rows: NDArray[np.int64]
    corridor_cols: NDArray[np.int64]
    corridor_slices: NDArray[np.int64]
    near: _Cells | None
    stop: _Cells | None
    drivable: _Cells


@dataclass(frozen=True)
class _Step:
    """What every term of one plan reads: BEV (8, Z, X), route, path samples (ego frame), their
    geometry, speed, capped desired speed, time step."""

    probs: NDArray[np.floating]
    route: RouteView
    path: NDArray[np.float64]
    geom: _Geometry
    v: float
    v0: float
    dt_s: float


@dataclass(frozen=True)
class _Corridor:
    """The corridor's BEV cells (row, col, slice index each) and the gap to the perceived lead."""

    lead_gap_m: float
    rows: NDArray[np.int64]
    cols: NDArray[np.int64]
    slices: NDArray[np.int64]


def _minimum(terms: tuple[Term | None, ...]) -> tuple[float, str, float]:
    """(acceleration, reason, stop target) of the terms in priority order: the running minimum
    (strictly lower replaces, so ties keep the earlier term)."""
    best: Term | None = None
    stop_target = math.inf
    for t in terms:
        if t is None:
            continue
        if best is None or t.accel_mps2 < best.accel_mps2:
            best = t
            stop_target = min(stop_target, t.stop_target_m)
        elif t.target_counts_always:
            stop_target = min(stop_target, t.stop_target_m)
    assert best is not None  # the lead and curve terms are always there
    return best.accel_mps2, best.reason, stop_target


def default_ego_T_ref() -> NDArray[np.float64]:
    """CAM_FRONT pose in the ego frame of the nuScenes rig (the BEV grid's frame)."""
    return rig_cameras()[1][REF_CAMERA_INDEX]


def ego_xy_to_rowcol_affine(
    ego_T_ref: NDArray[np.floating], grid: BEVGrid = DEFAULT_GRID
) -> NDArray[np.float64]:
    """(2, 3) affine A with (row, col) = A @ (x_ego, y_ego, 1) on the ground plane."""
    mem_T_ego = grid.mem_T_ref() @ invert_rigid(ego_T_ref)
    a = np.zeros((2, 3))
    a[0] = mem_T_ego[2, [0, 1, 3]]  # row = z_mem
    a[1] = mem_T_ego[0, [0, 1, 3]]  # col = x_mem
    return a


def idm_accel(
    v_mps: float, v0_mps: float, gap_m: float, v_lead_mps: float, cfg: PlannerConfig
) -> float:
    """IDM acceleration for speed v behind an obstacle ``gap_m`` ahead moving at ``v_lead_mps``."""
    v0 = max(v0_mps, 0.1)
    free = 1.0 - (max(v_mps, 0.0) / v0) ** 4
    if not math.isfinite(gap_m):
        return cfg.a_max_mps2 * free
    s_star = cfg.s0_m + max(
        0.0,
        v_mps * cfg.headway_s
        + v_mps * (v_mps - v_lead_mps) / (2.0 * math.sqrt(cfg.a_max_mps2 * cfg.b_comf_mps2)),
    )
    return cfg.a_max_mps2 * (free - (s_star / max(gap_m, 0.1)) ** 2)


#: Planner._geometry: the last (key, value); holding the key's route keeps its identity unique.
_GEOMETRY_CACHE: dict[str, Any] = {}


class Planner:
    """The planner of docs/planner.md; stateful only through its lead tracker (reset per episode)."""

    def __init__(
        self,
        config: PlannerConfig = PlannerConfig(),
        ego_T_ref: NDArray[np.floating] | None = None,
        grid: BEVGrid = DEFAULT_GRID,
    ) -> None:
        self.cfg = config
        self.grid = grid
        self.rowcol_A = ego_xy_to_rowcol_affine(
            default_ego_T_ref() if ego_T_ref is None else ego_T_ref, grid
        )
        half = config.ego_width_m / 2.0 + config.corridor_margin_m
        n_lat = max(3, int(round(2 * half / 0.5)) + 1)
        self._lat = np.linspace(-half, half, n_lat)
        self.front_offset_m = EGO_REAR_AXLE_TO_CENTRE_M + config.ego_length_m / 2.0
        self._cell_xy: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the lead track (new episode)."""
        self._gap = math.nan
        self._gap_rate = 0.0
        self._age = 0
        self._seen = 0
        self._zone_hist: deque[NDArray[np.bool_]] = deque(maxlen=YIELD_MOTION_FRAMES)

    def _cells(self, pts_xy: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        rc = pts_xy @ self.rowcol_A[:, :2].T + self.rowcol_A[:, 2]
        r = np.floor(rc[..., 0] + 0.5).astype(np.int64)
        c = np.floor(rc[..., 1] + 0.5).astype(np.int64)
        ok = (r >= 0) & (r < self.grid.Z) & (c >= 0) & (c < self.grid.X)
        return np.clip(r, 0, self.grid.Z - 1), np.clip(c, 0, self.grid.X - 1), ok

    def plan(self, probs: NDArray[np.floating], route: RouteView, speed_mps: float, dt_s: float = 0.1) -> PlanOutput:
        """Accel and curvature for BEV probabilities ``probs`` (8, Z, X) and the route.

        The acceleration is the minimum of the named terms (:data:`TERMS`, in that order; a tie
        goes to the earlier term), clamped, then overridden by the emergency brake; ``reason``
        names the term that set it.
        """
        cfg = self.cfg
        v = max(float(speed_mps), 0.0)
        if v >= WAITING_SPEED_MPS or route.yield_at_m is None:
            self._zone_hist.clear()  # motion in the give-way zone is judged only while waiting
        path = np.asarray(route.path_ego_xy_m, dtype=np.float64)
        if len(path) < 2:
            return PlanOutput(cfg.accel_min_mps2 / 3, 0.0, math.inf, 0.0, math.inf, False, 0.0, "no path")
        geom = self._geometry(route, path, v)
        # assured clear distance: never faster than what stops within the perception range
        v0 = min(float(route.speed_limit_mps), math.sqrt(2.0 * cfg.sight_decel_mps2 * cfg.sight_distance_m))
        ctx = _Step(probs, route, path, geom, v, v0, dt_s)

        corridor = self._corridor(ctx)
        lead_gap = self._persistent(corridor.lead_gap_m)
        v_lead = self._track(lead_gap, v, dt_s)
        ttc = math.inf
        if math.isfinite(lead_gap) and v > v_lead + 1e-3:
            ttc = max(lead_gap, 0.0) / (v - v_lead)

        terms = (
            self.lead_term(ctx, lead_gap, v_lead),
            Term("curve", geom.a_curve),
            self.stop_term(ctx),
            self.pedestrian_term(ctx),
            self.yield_term(ctx, corridor),
            self.drivable_end_term(ctx),
        )
        accel, reason, stop_target = _minimum(terms)

        emergency = ttc < cfg.emergency_ttc_s
        accel = float(min(max(accel, cfg.accel_min_mps2), cfg.accel_max_mps2))  # scalar: no np.clip
        if emergency:
            accel, reason = cfg.accel_min_mps2, "emergency"
        if v < STANDSTILL_MPS and accel < 0:
            accel = 0.0 if reason == "free" else accel
        return PlanOutput(
            accel, geom.curvature_1pm, lead_gap, v_lead, ttc, emergency, stop_target, reason,
            corridor.rows, corridor.cols, corridor.slices, self.front_offset_m,
        )  # fmt: skip

    # --- the corridor and the lead ---------------------------------------------------------------

    def _corridor(self, ctx: _Step) -> _Corridor:
        """The ego corridor's BEV cells ahead (up to the speed-dependent horizon) and the gap to its
        first slice occupied by perceived vehicle cells; in junction interiors the near field is
        widened (crossing and corner-cutting vehicles)."""
        cfg, geom, veh = self.cfg, ctx.geom, ctx.probs[VEHICLE_CH]
        s, cells = geom.s, geom.corridor
        lead_gap = math.inf
        if len(cells.idx):
            occ = (veh[cells.r, cells.c] >= cfg.tau) & cells.ok
            occ_slices = np.nonzero(occ.sum(axis=1) >= cfg.min_hits)[0]
            if len(occ_slices):
                lead_gap = float(s[cells.idx[occ_slices[0]]] - self.front_offset_m)
        near = geom.near
        if near is not None:
            hit = ((veh[near.r, near.c] >= cfg.tau) & near.ok).sum(axis=1) >= cfg.min_hits
            if hit.any():
                lead_gap = min(lead_gap, float(s[near.idx[np.argmax(hit)]] - self.front_offset_m))
        return _Corridor(lead_gap, geom.corridor_rows, geom.corridor_cols, geom.corridor_slices)

    def _persistent(self, lead_gap: float) -> float:
        """The lead gap once seen for ``persist_frames`` frames in a row, else inf."""
        self._seen = self._seen + 1 if math.isfinite(lead_gap) else 0
        return lead_gap if self._seen >= self.cfg.persist_frames else math.inf

    # --- the named terms -----------------------------------------------------------------------

    def lead_term(self, ctx: _Step, lead_gap_m: float, lead_speed_mps: float) -> Term:
        """IDM behind the lead in the corridor (``free``: IDM on an empty road)."""
        a = idm_accel(ctx.v, ctx.v0, lead_gap_m, lead_speed_mps, self.cfg)
        return Term("lead" if math.isfinite(lead_gap_m) else "free", a)

    def _can_stop_at(self, target_m: float, v: float) -> bool:
        """Whether a stop at ``target_m`` is still possible within FEASIBLE_STOP_DECEL_MPS2 (at
        creeping speed it always is)."""
        return target_m > v * v / (2.0 * FEASIBLE_STOP_DECEL_MPS2) or v < CREEP_SPEED_MPS

    def stop_term(self, ctx: _Step) -> Term | None:
        """Stop at a perceived stop line or crossing where the route requires a stop (the
        signal's line itself when none is perceived and ``stop_fallback``); None when no stop is
        required or it can no longer be made without exceeding the emergency deceleration."""
        cfg, s, route, cells = self.cfg, ctx.geom.s, ctx.route, ctx.geom.stop
        if route.stop_at_m is None or cells is None:
            return None
        found = math.inf
        if len(cells.idx):
            r, c = cells.r, cells.c
            mark = ((ctx.probs[STOP_LINE_CH][r, c] >= cfg.tau) | (ctx.probs[CROSSING_CH][r, c] >= cfg.tau)) & cells.ok
            k = np.nonzero(mark.sum(axis=1) >= cfg.min_hits)[0]
            if len(k):
                found = float(s[cells.idx[k[0]]])
        if not math.isfinite(found) and cfg.stop_fallback:
            found = float(route.stop_at_m)
        if not math.isfinite(found):
            return None
        target = found - cfg.stop_margin_m - self.front_offset_m
        if not (target > -STOP_BEHIND_TOLERANCE_M and self._can_stop_at(target, ctx.v)):
            return None
        return Term("stop", self._stop_accel(ctx.v, ctx.v0, target, ctx.dt_s), target, target_counts_always=True)

    def pedestrian_term(self, ctx: _Step) -> Term | None:
        """Stop ``pedestrian_gap_m`` short of a pedestrian on a crossing in the path (privileged:
        BEVCar does not segment pedestrians)."""
        if ctx.route.pedestrian_at_m is None:
            return None
        target = ctx.route.pedestrian_at_m - self.cfg.pedestrian_gap_m - self.front_offset_m
        if target <= -STOP_BEHIND_TOLERANCE_M:
            return None
        return Term("pedestrian", self._stop_accel(ctx.v, ctx.v0, max(target, 0.0), ctx.dt_s), target)

    def yield_term(self, ctx: _Step, corridor: _Corridor) -> Term | None:
        """Wait at the entry of a minor link while perceived vehicles occupy the conflict zone."""
        route = ctx.route
        if route.yield_at_m is None or route.conflict_ego_xy_m is None:
            return None
        entry = route.yield_at_m - self.cfg.stop_margin_m - self.front_offset_m
        if entry <= -STOP_BEHIND_TOLERANCE_M:
            return None
        if not self._zone_busy(ctx.probs, route.conflict_ego_xy_m, corridor.rows, corridor.cols, ctx.v):
            return None
        if not self._can_stop_at(entry, ctx.v):
            return None
        return Term("yield", self._stop_accel(ctx.v, ctx.v0, entry, ctx.dt_s), entry)

    def drivable_end_term(self, ctx: _Step) -> Term | None:
        """Stop before the first gap longer than ``drivable_gap_m`` in the perceived drivable area
        along the path (within ``drivable_check_m``)."""
        cfg, s, cells = self.cfg, ctx.geom.s, ctx.geom.drivable
        centre_idx = cells.idx
        if not len(centre_idx):
            return None
        low = (ctx.probs[DRIVABLE_CH][cells.r, cells.c] < cfg.tau) & cells.ok
        run = 0
        for j, flag in enumerate(low):
            run = run + 1 if flag else 0
            if run * SLICE_M > cfg.drivable_gap_m:
                end = float(s[centre_idx[j - run + 1]]) - self.front_offset_m
                return Term("drivable_end", idm_accel(ctx.v, ctx.v0, max(end, 0.05) + cfg.s0_m, 0.0, cfg), end)
        return None

    def _geometry(self, route: RouteView, path: NDArray[np.float64], v: float) -> _Geometry:
        """The plan's perception-independent part (:class:`_Geometry`) for this route view and speed.

        Why the one-entry cache: the suite plans every step twice on the same route view, once
        on the perceived BEV and once on the GT (the shadow planner that scores phantom braking
        and misses); the geometry is the same for both, and half of the planning time.
        """
        key = (route, path, float(v), self.cfg, self.front_offset_m, self.grid)
        hit = _GEOMETRY_CACHE.get("key")
        if hit is not None and hit[0] is route and hit[1] is path and hit[2:] == key[2:]:
            return _GEOMETRY_CACHE["value"]
        value = self._new_geometry(route, path, v)
        _GEOMETRY_CACHE["key"], _GEOMETRY_CACHE["value"] = key, value
        return value

    def _new_geometry(self, route: RouteView, path: NDArray[np.float64], v: float) -> _Geometry:
        cfg, front = self.cfg, self.front_offset_m
        s = np.arange(len(path)) * SLICE_M
        seg = np.diff(path, axis=0)
        tang = np.vstack([seg, seg[-1:]])
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
        normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)

        def swept(idx: NDArray[np.int64], lat: NDArray[np.float64]) -> _Cells:
            # (K, L, 2) ego xy: path sample k shifted by lat[l] along its normal
            r, c, ok = self._cells(path[idx, None, :] + normal[idx, None, :] * lat[None, :, None])
            return _Cells(idx, r, c, ok)

        horizon = min(cfg.horizon_max_m, HORIZON_TIME_S * v + HORIZON_BASE_M) + front
        sel = np.nonzero((s >= front + SLICE_M) & (s <= horizon))[0]
        corridor = swept(sel, self._lat)
        near = None
        if route.junction_zones_m and len(sel):
            sj = s[sel]
            inz = np.zeros(len(sel), bool)
            for a, b in route.junction_zones_m:
                inz |= (sj >= a) & (sj <= b + front)
            k = np.nonzero(((sj - front) <= cfg.near_range_m) & inz)[0]
            if len(k):
                half = self._lat[-1]
                wide = np.concatenate([np.linspace(-half - cfg.near_widen_m, -half, 4), np.linspace(half, half + cfg.near_widen_m, 4)])
                near = swept(sel[k], wide)
        stop = None
        if route.stop_at_m is not None:
            lo, hi = route.stop_at_m - cfg.stop_search_before_m, route.stop_at_m + cfg.stop_search_after_m
            stop = swept(np.nonzero((s >= max(lo, front)) & (s <= hi))[0], self._lat)
        centre_idx = np.nonzero((s >= front) & (s <= front + cfg.drivable_check_m))[0]
        r, c, ok = self._cells(path[centre_idx])
        ok_c = corridor.ok
        return _Geometry(
            s, normal, self._curve_accel(path, s, v), self._pure_pursuit(path, s, v),
            corridor, corridor.r[ok_c], corridor.c[ok_c], np.broadcast_to(sel[:, None], ok_c.shape)[ok_c],
            near, stop, _Cells(centre_idx, r, c, ok),
        )  # fmt: skip

    def _stop_accel(self, v: float, v0: float, target_m: float, dt_s: float) -> float:
        """IDM towards a standing obstacle at the stopping target; at the target: stand still.

        Why the second part: IDM's equilibrium gap is s0, so at the target it creeps on at a
        few cm/s and would pass a red signal's stop line after some seconds of waiting.
        """
        if target_m <= STOP_HOLD_M:
            return -min(v / max(dt_s, 1e-3), -self.cfg.accel_min_mps2)
        return idm_accel(v, v0, max(target_m, 0.05) + self.cfg.s0_m, 0.0, self.cfg)

    def _zone_busy(
        self, probs: NDArray[np.floating], centre_xy: tuple[float, float], rows: NDArray[np.int64], cols: NDArray[np.int64], v: float
    ) -> bool:
        """Perceived vehicle cells near the conflict point, the ego's own corridor excluded.

        While the ego waits (v < 0.5 m/s) only *moving* traffic counts: cells whose occupancy
        changed within the last YIELD_MOTION_FRAMES frames. Vehicles queued or parked in the
        zone would otherwise hold the ego forever, often while they wait for the ego.
        """
        if self._cell_xy is None:
            inv = np.linalg.inv(np.vstack([self.rowcol_A, [0.0, 0.0, 1.0]]))
            rr, cc = np.meshgrid(np.arange(self.grid.Z), np.arange(self.grid.X), indexing="ij")
            pts = np.stack([rr.ravel(), cc.ravel(), np.ones(rr.size)])
            xy = inv @ pts
            self._cell_xy = (xy[0].reshape(rr.shape), xy[1].reshape(rr.shape))
        x, y = self._cell_xy
        disc = (x - centre_xy[0]) ** 2 + (y - centre_xy[1]) ** 2 < self.cfg.yield_radius_m**2
        occ = (probs[VEHICLE_CH] >= self.cfg.tau) & disc
        occ[rows, cols] = False
        if v >= 0.5:
            self._zone_hist.clear()
            return np.count_nonzero(occ) >= self.cfg.yield_min_cells
        self._zone_hist.append(occ)
        if len(self._zone_hist) < self._zone_hist.maxlen:
            return True  # just stopped: wait until motion can be judged
        moved = np.logical_xor(self._zone_hist[0], occ)  # (Z, X)
        return np.count_nonzero(moved) >= self.cfg.yield_min_cells

    def _curve_accel(self, path: NDArray[np.float64], s: NDArray[np.float64], v: float) -> float:
        """Constant deceleration that reaches every curve ahead at its comfortable speed (inf if none needed)."""
        if len(path) < 9:
            return math.inf
        step = 4  # 2 m baseline for the heading difference
        d = path[step:] - path[:-step]
        head = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        kappa = np.diff(head) / SLICE_M  # signed
        # mean signed curvature over the pure-pursuit lookahead: the ego cuts a polyline's kinks
        # (the corners of a lane shape) and lateral jogs (lane offsets at a lane drop) over that
        # distance, so they are no sharp curves to brake for
        n_win = max(5, int(round(max(self.cfg.lookahead_min_m, self.cfg.lookahead_s * v) / SLICE_M)))
        kappa = np.abs(np.convolve(kappa, np.ones(n_win) / n_win, mode="same"))
        v_c = np.sqrt(self.cfg.lat_accel_max_mps2 / np.maximum(kappa, 1e-4))
        v_c = np.maximum(v_c, 3.0)
        dist = s[: len(v_c)] + step * SLICE_M / 2
        need = (v_c**2 - v * v) / (2.0 * np.maximum(dist - self.front_offset_m, 1.0))
        a = float(need.min())
        if a > -CURVE_BRAKE_ONSET_MPS2:
            # no curve needs braking yet (a far one must not hold the speed down all the way
            # to it); in a curve at its speed: hold speed (no acceleration beyond it)
            return math.inf if float(v_c[:8].min()) > v + 0.5 else 0.0
        return max(a, -self.cfg.b_comf_mps2 * 1.5)

    def _track(self, gap: float, v: float, dt: float) -> float:
        """Alpha-beta filter on the gap; returns the lead speed estimate (0 while the track is young)."""
        cfg = self.cfg
        if not math.isfinite(gap):
            self._gap, self._gap_rate, self._age = math.nan, 0.0, 0
            return 0.0
        if not math.isfinite(self._gap) or abs(gap - (self._gap + self._gap_rate * dt)) > 5.0:
            self._gap, self._gap_rate, self._age = gap, -v, 1
            return 0.0
        pred = self._gap + self._gap_rate * dt
        res = gap - pred
        self._gap = pred + cfg.alpha * res
        self._gap_rate += cfg.beta * res / dt
        self._age += 1
        if self._age < cfg.track_min_age:
            return 0.0
        return max(0.0, v + self._gap_rate)

    def _pure_pursuit(self, path: NDArray[np.float64], s: NDArray[np.float64], v: float) -> float:
        cfg = self.cfg
        look = max(cfg.lookahead_min_m, cfg.lookahead_s * v)
        d = np.hypot(path[:, 0], path[:, 1])
        idx = np.nonzero(d >= look)[0]
        j = int(idx[0]) if len(idx) else len(path) - 1
        x, y = path[j]
        l2 = x * x + y * y
        if l2 < 1e-6:
            return 0.0
        kappa = 2.0 * y / l2
        return float(min(max(kappa, -cfg.curvature_max_1pm), cfg.curvature_max_1pm))
