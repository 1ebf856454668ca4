"""Closed-loop driving metrics (definitions in docs/metrics.md) of one episode.

Why: to set perception quality against driving, every episode yields CARLA-comparable (RC, IP,
DS) and nuPlan-style (CLS-tb) scores plus perception-attributed events (phantom braking from
false-positive vehicles, missed obstacles from false negatives), all computed from data
(WorldState, BEV arrays, planner outputs); the recorder never sees the environment.

Per-episode keys (all JSON-serialisable floats / ints / bools; NaN is written as null):

* ``route_completion`` RC in [0, 100]; ``progress_m``; ``route_length_m``; ``duration_s``;
  ``distance_km``; ``end_reason`` (success, collision, offroad, blocked, timeout, duration);
* ``collision`` (0/1), ``collision_at_fault``, ``collision_rear_end`` (ego hit from behind),
  ``collision_kind``; ``red_light_violations``; ``off_route_pct``;
* ``infraction_penalty`` IP (vehicle 0.60, red light 0.70, off-route ``1 - pct/100``),
  ``driving_score`` DS = RC * IP;
* ``nc``, ``dac``, ``ddc``, ``making_progress``, ``ep`` (relative progress against the oracle
  run of the same seed; 1 in oracle mode or when unknown), ``ttc_ok``, ``speed_compliance``,
  ``comfortable``, ``comfort_segments`` (Bench2Drive fraction), ``cls`` (nuPlan-style score),
  ``success`` (SR);
* ``min_ttc_s`` (front tracks, constant-velocity projection, 3 s horizon; 3.0 when never below);
* ``phantom_events``, ``phantom_duration_s``, ``phantom_dv_mps``, ``phantom_peak_deficit_mps2``,
  ``phantom_hard``, ``phantom_rear_risk``, ``unattributed_overbraking``;
* ``missed_events``, ``perception_collisions``, ``near_misses``, ``reaction_latency_s`` (mean,
  null if none), ``corridor_recall``;
* ``iou_vehicle``, ``iou_vehicle_0-20m``, ``iou_vehicle_20-35m``, ``iou_vehicle_35-50m``,
  ``iou_corridor``, ``iou_drivable``, ``iou_map``: **per-episode means of per-frame IoU** in %
  (NaN-skipping) over the scored frames (``iou_frames`` of them), with
  the official thresholds of :func:`metrics.iou.frame_iou` (vehicle ``p > 0.5`` inside the valid
  mask, also inside the corridor; map ``p >= 0.4``, mean over the classes present in the frame).
  They are not the dataset-level IoU of :class:`metrics.iou.IoUAccumulator`; for that,
  ``iou_vehicle_i`` / ``iou_vehicle_u`` and ``iou_corridor_i`` / ``iou_corridor_u`` are the summed
  intersection and union cells (valid mask applied), which :mod:`metrics.driving` sums over the
  episodes of a condition (perfect-perception episodes score no counts);
* ``mean_abs_accel_divergence``.

Aggregation over episodes (means, CIs, per-km rates) is :mod:`metrics.driving`.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from bevcontract import DEFAULT_GRID, VEHICLE_CHANNEL, BEVTarget, ring_masks
from metrics.iou import VEHICLE_THRESHOLD, frame_iou
from sim.closedloop.planner import PlanOutput, SLICE_M, default_ego_T_ref, ego_xy_to_rowcol_affine
from sim.sensors.gt import vehicle_blobs
from sim.world.state import EGO_REAR_AXLE_TO_CENTRE_M, WorldState

P_VEHICLE, P_RED_LIGHT = 0.60, 0.70
TTC_HORIZON_S, TTC_STEP_S, TTC_MIN_S = 3.0, 0.1, 0.95
#: Phantom braking events kept in an episode record with their trace (the count is complete).
PHANTOM_TRACE_MAX = 10
#: nuPlan comfort bounds.
COMFORT = {"lon_min": -4.05, "lon_max": 2.40, "lat": 4.89, "yaw_rate": 0.95, "yaw_acc": 1.93, "lon_jerk": 4.13, "jerk": 8.37}
_RING_NAMES = ("0-20m", "20-35m", "35-50m")


@dataclass(frozen=True)
class StepRecord:
    """What the recorder needs of one step, taken after perception and planning of that step.

    ``s_m`` / ``lat_m``: the ego's arc length and signed lateral offset on its route;
    ``plan_orc``: the shadow planner's decision on the GT BEV (the oracle reference);
    ``score_iou``: whether this step's frame enters the per-episode IoU means (an environment
    with ``iou_every=k`` scores every k-th frame, the only frames whose GT carries visibility).
    """

    world: WorldState
    target: BEVTarget
    probs: NDArray[np.floating]
    plan_sys: PlanOutput
    plan_orc: PlanOutput
    s_m: float
    lat_m: float
    lane_width_m: float
    speed_limit_mps: float
    score_iou: bool = True


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Maximal [start, end) runs of True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def ttc_front_rear(world: WorldState, horizon_s: float = TTC_HORIZON_S) -> tuple[float, float]:
    """(front TTC, rear TTC) in s by constant-velocity projection of the ego and nearby vehicles.

    Boxes are covered by three discs each; inf when no overlap within the horizon. Not defined
    while the ego stands still (front TTC inf then).
    """
    ego = world.ego.box()
    if not world.vehicles:
        return math.inf, math.inf
    c0 = np.asarray(ego.centre_xy_m)
    cents = np.array([v.centre_xy_m for v in world.vehicles])
    near = np.nonzero(np.sum((cents - c0) ** 2, axis=1) < 60.0**2)[0]
    if not len(near):
        return math.inf, math.inf
    fwd = np.array([math.cos(ego.heading_rad), math.sin(ego.heading_rad)])
    vs = [world.vehicles[i] for i in near]
    t = np.arange(0.0, horizon_s + 1e-9, TTC_STEP_S)

    def discs(centre: NDArray, heading: NDArray, length: NDArray, width: NDArray, vel: NDArray) -> tuple[NDArray, NDArray]:
        # centre (N,2) -> (T, N, 3, 2) disc centres, radius (N,)
        u = np.stack([np.cos(heading), np.sin(heading)], -1)
        offs = np.array([-1.0, 0.0, 1.0])[None, :, None] * (length / 3.0)[:, None, None] * u[:, None, :]
        pos = centre[None, :, None, :] + vel[None, :, None, :] * t[:, None, None, None] + offs[None]
        return pos, np.hypot(length / 6.0, width / 2.0)

    ep, er = discs(c0[None], np.array([ego.heading_rad]), np.array([ego.length_m]), np.array([ego.width_m]), np.array([ego.velocity_xy_mps]))
    op, orad = discs(
        cents[near], np.array([v.heading_rad for v in vs]), np.array([v.length_m for v in vs]),
        np.array([v.width_m for v in vs]), np.array([v.velocity_xy_mps for v in vs]),
    )
    d = np.linalg.norm(ep[:, 0, :, None, :][:, None] - op[:, :, None, :, :], axis=-1)  # (T, N, 3, 3)
    hit = (d < (er[0] + orad)[None, :, None, None]).any(axis=(2, 3))  # (T, N)
    first = np.where(hit.any(0), t[np.argmax(hit, axis=0)], np.inf)
    ahead = (cents[near] - c0) @ fwd > 0
    front = float(first[ahead].min()) if ahead.any() and world.ego.speed_mps >= 0.05 else math.inf
    rear = float(first[~ahead].min()) if (~ahead).any() else math.inf
    return front, rear


class EpisodeRecorder:
    """Accumulates per-step evidence; :meth:`finish` returns the episode's metric dict."""

    def __init__(self, route_length_m: float, dt_s: float, perfect_perception: bool, ego_T_ref: NDArray[np.floating] | None = None) -> None:
        self.route_length_m = float(route_length_m)
        self.dt = float(dt_s)
        self.perfect = perfect_perception
        self.rowcol_A = ego_xy_to_rowcol_affine(default_ego_T_ref() if ego_T_ref is None else ego_T_ref)
        self._rings = ring_masks(DEFAULT_GRID)
        self._k = np.ones((5, 5), np.uint8)  # dilation by r = 1 m (2 cells)
        self.rows: dict[str, list[float]] = {k: [] for k in (
            "t", "s", "v", "yaw", "lat", "a_sys", "a_orc", "k_sys", "k_orc", "emerg_sys", "emerg_orc", "a_fp",
            "missed", "relevant", "covered", "ttc", "ttc_rear", "v_lim", "dac_ok", "off_route",
        )}
        self.iou: dict[str, list[float]] = {k: [] for k in ("vehicle", *[f"vehicle_{r}" for r in _RING_NAMES], "corridor", "drivable", "map")}
        # summed intersection / union cells of the scored frames: dataset-level IoU over episodes
        self.iou_counts: dict[str, int] = {"vehicle_i": 0, "vehicle_u": 0, "corridor_i": 0, "corridor_u": 0}
        self.collisions: list[tuple[float, Any]] = []
        # the term that set each step's acceleration, of the planner on the perceived BEV and of
        # the shadow planner on the GT (sim.closedloop.planner.REASONS): phantom braking is traced
        # to the term that braked
        self.reasons: dict[str, list[str]] = {"sys": [], "orc": []}

    def _perception_evidence(
        self, target: BEVTarget, probs: NDArray[np.floating], plan_orc: PlanOutput, v: float, score_iou: bool = True
    ) -> tuple[float, bool, int, int]:
        pv = (probs[VEHICLE_CHANNEL] > VEHICLE_THRESHOLD).astype(np.uint8)
        gv = target.vehicle
        rows, cols, sl = plan_orc.corridor_rows, plan_orc.corridor_cols, plan_orc.corridor_slice
        corr = np.zeros(gv.shape, bool)
        corr[rows, cols] = True
        if score_iou:
            # IoU of this frame (%), the official rules (metrics.iou); NaN where the union is empty
            f = frame_iou(probs, target, corridor=corr, rings=self._rings)
            self.iou["vehicle"].append(f["vehicle_iou"])
            for r in _RING_NAMES:
                self.iou[f"vehicle_{r}"].append(f[f"vehicle_iou_{r}"])
            self.iou["corridor"].append(f["corridor_iou"])
            self.iou["drivable"].append(f["map_iou_drivable_area"])
            self.iou["map"].append(f["map_miou"])
            for k in ("vehicle_i", "vehicle_u", "corridor_i", "corridor_u"):
                self.iou_counts[k] += int(f[k])
        # phantom evidence: FP area in the corridor
        gdil = cv2.dilate(gv, self._k)
        a_fp = float(np.count_nonzero((pv > 0) & (gdil == 0) & corr)) * 0.25  # count_nonzero: ~8x a bool sum
        # missed obstacles: GT blobs in the corridor with coverage < 0.3
        missed, relevant, covered = False, 0, 0
        if gv.any() and len(rows):
            blobs = vehicle_blobs(gv)
            n = blobs.n
            lab = blobs.labels[rows, cols]
            inside = lab > 0
            if inside.any():
                pdil = cv2.dilate(pv, self._k)
                # per blob its area and dilated-perception cover, over the vehicle cells only
                # (entry 0, the background, is never read)
                area = np.bincount(blobs.lab, minlength=n)
                cov = np.bincount(blobs.lab, weights=pdil.ravel()[blobs.flat].astype(np.float64), minlength=n) / np.maximum(area, 1)
                gap = np.full(n, np.inf)
                np.minimum.at(gap, lab[inside], sl[inside] * SLICE_M - plan_orc.front_offset_m)
                for comp in np.unique(lab[inside]):
                    g = gap[comp]
                    is_lead = math.isfinite(plan_orc.lead_gap_m) and abs(g - plan_orc.lead_gap_m) < 1.0
                    if g < 2.0 * v + 5.0 or (is_lead and plan_orc.lead_ttc_s < 3.0):
                        relevant += 1
                        if cov[comp] < 0.3:
                            missed = True
                        else:
                            covered += 1
        return a_fp, missed, relevant, covered

    def record(self, step: StepRecord) -> None:
        """Log one step (call after perception and planning of that step)."""
        world, target, probs = step.world, step.target, step.probs
        plan_sys, plan_orc, s_m, lat_m = step.plan_sys, step.plan_orc, step.s_m, step.lat_m
        lane_width_m, speed_limit_mps = step.lane_width_m, step.speed_limit_mps
        r = self.rows
        ego = world.ego
        fwd = ego.world_T_ego[:2, 0]
        v = float(ego.speed_mps)
        r["t"].append(float(world.time_s))
        r["s"].append(float(s_m))
        r["v"].append(v)
        r["yaw"].append(float(math.atan2(fwd[1], fwd[0])))
        r["lat"].append(float(lat_m))
        r["a_sys"].append(plan_sys.accel_mps2)
        r["a_orc"].append(plan_orc.accel_mps2)
        self.reasons["sys"].append(plan_sys.reason)
        self.reasons["orc"].append(plan_orc.reason)
        r["k_sys"].append(plan_sys.curvature_1pm)
        r["k_orc"].append(plan_orc.curvature_1pm)
        r["emerg_sys"].append(float(plan_sys.emergency))
        r["emerg_orc"].append(float(plan_orc.emergency))
        r["v_lim"].append(float(speed_limit_mps))
        r["off_route"].append(float(abs(lat_m) > lane_width_m / 2.0))
        front, rear = ttc_front_rear(world)
        r["ttc"].append(front)
        r["ttc_rear"].append(rear)
        # drivable-area compliance: every footprint corner within 0.3 m of GT drivable area
        drv = target.map[0]
        L, W = ego.length_m, ego.width_m
        off = EGO_REAR_AXLE_TO_CENTRE_M
        corners = np.array([[off + L / 2, W / 2], [off + L / 2, -W / 2], [off - L / 2, W / 2], [off - L / 2, -W / 2]])
        rc = corners @ self.rowcol_A[:, :2].T + self.rowcol_A[:, 2]
        rr = np.clip(np.floor(rc[:, 0] + 0.5).astype(int), 0, 199)
        cc = np.clip(np.floor(rc[:, 1] + 0.5).astype(int), 0, 199)
        # on the drivable area dilated by one cell (3 x 3), read at the four corners only
        near = [drv[max(0, a - 1) : a + 2, max(0, b - 1) : b + 2].any() for a, b in zip(rr.tolist(), cc.tolist())]
        r["dac_ok"].append(float(all(near)))
        if self.perfect:
            if step.score_iou:
                for k in self.iou:
                    self.iou[k].append(100.0)
            a_fp, missed, relevant, covered = 0.0, False, 0, 0
        else:
            a_fp, missed, relevant, covered = self._perception_evidence(target, probs, plan_orc, v, step.score_iou)
        r["a_fp"].append(a_fp)
        r["missed"].append(float(missed))
        r["relevant"].append(float(relevant))
        r["covered"].append(float(covered))
        for c in world.collisions:
            self.collisions.append((float(world.time_s), c))

    # --- episode summary ----------------------------------------------------------------------

    def _comfort(self, v: NDArray, yaw: NDArray) -> tuple[float, float]:
        n = len(v)
        if n < 8:
            return 1.0, 1.0
        dt = self.dt
        yaw_u = np.unwrap(yaw)
        lon = savgol_filter(v, 7, 2, deriv=1, delta=dt)
        jerk = savgol_filter(v, 7, 2, deriv=2, delta=dt)
        yr = savgol_filter(yaw_u, 7, 2, deriv=1, delta=dt)
        ya = savgol_filter(yaw_u, 7, 2, deriv=2, delta=dt)
        lat = v * yr
        ok = (
            (lon >= COMFORT["lon_min"]) & (lon <= COMFORT["lon_max"]) & (np.abs(lat) <= COMFORT["lat"])
            & (np.abs(yr) <= COMFORT["yaw_rate"]) & (np.abs(ya) <= COMFORT["yaw_acc"])
            & (np.abs(jerk) <= COMFORT["lon_jerk"]) & (np.abs(jerk) <= COMFORT["jerk"])
        )
        segs = [ok[i : i + 20].all() for i in range(0, n, 20) if len(ok[i : i + 20]) >= 5]
        return float(ok.all()), float(np.mean(segs)) if segs else 1.0

    def finish(self, end_reason: str, red_light_violations: int = 0, oracle_progress_m: float | None = None) -> dict[str, Any]:
        """The episode's metrics (see the module docstring for the keys)."""
        r = {k: np.asarray(v, dtype=np.float64) for k, v in self.rows.items()}
        dt = self.dt
        n = len(r["t"])
        s0 = r["s"][0] if n else 0.0
        progress = float(max(0.0, (r["s"].max() if n else 0.0) - s0))
        if end_reason == "success":
            progress = max(progress, self.route_length_m)
        rc = float(np.clip(100.0 * progress / max(self.route_length_m, 1e-6), 0.0, 100.0))
        col = self.collisions[0][1] if self.collisions else None
        t_col = self.collisions[0][0] if self.collisions else math.nan
        off_pct = float(100.0 * r["off_route"].mean()) if n else 0.0
        ip = (P_VEHICLE if col is not None else 1.0) * P_RED_LIGHT**red_light_violations * (1.0 - off_pct / 100.0)
        ep = 1.0
        if oracle_progress_m is not None:
            ep = float(min(1.0, max(progress, 2.0) / max(oracle_progress_m, 2.0)))
        nc = 0.0 if (col is not None and col.ego_at_fault) else 1.0
        dac = float(r["dac_ok"].all()) if n else 1.0
        ddc = 1.0
        w = max(1, int(round(1.0 / dt)))
        if n > w:
            back = r["s"][:-w] - r["s"][w:]
            worst = float(back.max())
            ddc = 1.0 if worst < 2.0 else (0.5 if worst < 6.0 else 0.0)
        mp = 1.0 if ep >= 0.2 else 0.0
        ttc = r["ttc"]
        min_ttc = float(min(TTC_HORIZON_S, ttc.min())) if n else TTC_HORIZON_S
        ttc_ok = 1.0 if min_ttc >= TTC_MIN_S else 0.0
        duration = n * dt
        over = np.maximum(0.0, r["v"] - r["v_lim"]).sum() * dt if n else 0.0
        spd = float(max(0.0, 1.0 - over / (2.23 * max(duration, dt))))
        comf, comf_seg = self._comfort(r["v"], r["yaw"])
        cls = nc * dac * ddc * mp * (5 * ep + 5 * ttc_ok + 4 * spd + 2 * comf) / 16.0
        out: dict[str, Any] = {
            "end_reason": end_reason,
            "steps": n,
            "duration_s": duration,
            "progress_m": progress,
            "route_length_m": self.route_length_m,
            "distance_km": float(np.sum(np.maximum(np.diff(r["s"]), 0.0)) / 1000.0) if n > 1 else 0.0,
            "route_completion": rc,
            "collision": int(col is not None),
            "collision_at_fault": int(col is not None and col.ego_at_fault),
            "collision_rear_end": int(col is not None and col.kind == "rear"),
            "collision_kind": col.kind if col is not None else "",
            "red_light_violations": int(red_light_violations),
            "off_route_pct": off_pct,
            "infraction_penalty": ip,
            "driving_score": rc * ip,
            "nc": nc, "dac": dac, "ddc": ddc, "making_progress": mp, "ep": ep,
            "ttc_ok": ttc_ok, "speed_compliance": spd, "comfortable": comf, "comfort_segments": comf_seg,
            "cls": cls,
            "success": int(end_reason == "success" and col is None and red_light_violations == 0 and dac == 1.0),
            "min_ttc_s": min_ttc,
        }
        out.update(self._events(r, t_col, col))
        for k, vals in self.iou.items():
            a = np.asarray(vals, dtype=np.float64)
            out[f"iou_{k}"] = float(np.nanmean(a)) if np.isfinite(a).any() else math.nan
        out.update({f"iou_{k}": v for k, v in self.iou_counts.items()})
        out["iou_frames"] = len(self.iou["vehicle"])
        out["mean_abs_accel_divergence"] = float(np.mean(np.abs(r["a_sys"] - r["a_orc"]))) if n else 0.0
        return out

    def _trace(self, r: dict[str, NDArray], s0: int, s1: int, lo: int) -> dict[str, Any]:
        """A phantom braking event traced to its cause: the planner term that set the acceleration
        over most of the event (the earliest on a tie), what the shadow planner on the GT did at
        its start, and the false-positive vehicle area in the corridor behind it."""
        terms = Counter(self.reasons["sys"][s0:s1])
        top = max(terms.values())
        term = next(t for t in self.reasons["sys"][s0:s1] if terms[t] == top)
        return {
            "t_s": round(float(r["t"][s0] - r["t"][0]), 2),
            "duration_s": round((s1 - s0) * self.dt, 2),
            "term": term,
            "oracle_term": self.reasons["orc"][s0],
            "accel_mps2": round(float(r["a_sys"][s0:s1].min()), 2),
            "oracle_accel_mps2": round(float(r["a_orc"][s0]), 2),
            "fp_corridor_m2": round(float(r["a_fp"][lo:s1].max(initial=0.0)), 2),
        }

    def _events(self, r: dict[str, NDArray], t_col: float, col: Any) -> dict[str, Any]:
        dt = self.dt
        t, a_sys, a_orc = r["t"], r["a_sys"], r["a_orc"]
        min_len = max(1, int(round(0.3 / dt)))
        n_ph = n_un = hard = rear = 0
        dur = dv = peak = 0.0
        traced: list[dict[str, Any]] = []
        for s0, s1 in _runs((a_sys - a_orc < -1.0) & (a_sys < -1.0)):
            if s1 - s0 < min_len:
                continue
            lo = max(0, s0 - int(round(0.5 / dt)))
            if r["a_fp"][lo:s1].max(initial=0.0) > 0.5:
                n_ph += 1
                traced.append(self._trace(r, s0, s1, lo))
                dur += (s1 - s0) * dt
                deficit = np.minimum(0.0, a_sys[s0:s1] - a_orc[s0:s1])
                dv += float(-deficit.sum() * dt)
                peak = max(peak, float(-deficit.min()))
                hard += int(a_sys[s0:s1].min() <= -4.05 or r["emerg_sys"][s0:s1].any())
                hi = min(len(t), s1 + int(round(3.0 / dt)))
                rear += int(r["ttc_rear"][s0:hi].min(initial=math.inf) < 1.5)
            else:
                n_un += 1
        n_miss = per_col = 0
        lat: list[float] = []
        for s0, s1 in _runs(r["missed"] > 0):
            if s1 - s0 < min_len:
                continue
            n_miss += 1
            if col is not None and t[s0] - 1e-9 <= t_col <= t[s1 - 1] + 2.0:
                per_col += 1
            lo = max(0, s0 - int(round(1.0 / dt)))
            orc = np.nonzero(a_orc[lo:] < -1.0)[0]
            if len(orc):
                i0 = lo + int(orc[0])
                sysb = np.nonzero(a_sys[i0:] < -1.0)[0]
                if len(sysb):
                    lat.append(float(sysb[0] * dt))
        rel = r["relevant"].sum()
        return {
            "phantom_events": n_ph,
            "phantom_terms": dict(Counter(e["term"] for e in traced)),
            "phantom_trace": traced[:PHANTOM_TRACE_MAX],
            "plan_reasons": dict(Counter(self.reasons["sys"])),
            "phantom_duration_s": dur,
            "phantom_dv_mps": dv,
            "phantom_peak_deficit_mps2": peak,
            "phantom_hard": hard,
            "phantom_rear_risk": rear,
            "unattributed_overbraking": n_un,
            "missed_events": n_miss,
            "perception_collisions": per_col,
            "near_misses": int((r["ttc"] < TTC_MIN_S).any() and col is None),
            "reaction_latency_s": float(np.mean(lat)) if lat else math.nan,
            "corridor_recall": float(r["covered"].sum() / rel) if rel else math.nan,
        }
