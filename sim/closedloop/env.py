"""Gymnasium environment ``bevcar/SumoDrive-v0``: drive the ego through a scenario in closed loop.

Registration happens (idempotently) when this module is imported; gymnasium has no entry-point
discovery, so use ``gym.make("sim.closedloop.env:bevcar/SumoDrive-v0", scenario="highway")`` (the module
prefix imports this module first, also inside AsyncVectorEnv / Ray workers).

Backends: SUMO scenarios (``scenario="highway"``, any name of ``scenarios.list_scenarios()`` or a
YAML path) and highway-env (``scenario="highway-env:highway"``, ``merge``, ``roundabout``,
``intersection``; see :mod:`sim.world.highway`). Both emit the same WorldState, so sensors,
perception and the planner are shared.

Spaces:

* action ``Box([-1, -1], [1, 1], float32)``: ``a[0] * 6`` m/s^2 longitudinal acceleration (clipped to
  [-6, 3]); ``a[1]`` = steering angle ``a[1] * 0.5`` rad (``action="steer"``, kinematic bicycle,
  wheelbase 2.588 m) or curvature ``a[1] * 0.5`` 1/m (``action="curvature"``).
  :meth:`SumoDriveEnv.action_from` converts physical commands.
* observation ``"bev"`` (default): the perception provider's BEV probabilities, Box(0, 1,
  (8, 200, 200), float32) in OUTPUT_CHANNELS order in the contract grid; ``"sensors"``: a Dict of
  ``images`` (6, H, W, 3) uint8, ``radar`` (3500, 19) float32 zero padded, ``radar_count`` (1,)
  int32 and ``ego_speed_mps`` (1,) float32. Every call returns new arrays.

Reward (per step): ``0.1 * progress_m`` along the route, ``-10`` on an ego collision, ``-5`` on
leaving the road (> 1 m), ``-1`` per red-light violation. Termination: success (route end),
collision, off-road. Truncation: timeout ``L / (0.4 v_limit) + 20 s`` or the scenario
duration, blocked (< 1 m progress in 30 s, not counting waits at red signals).

Constructor options: ``perception`` ("oracle" | "surrogate" | "network" | a provider | a callable,
with ``perception_kwargs``), ``duration_s`` (cap the scenario duration), ``perception_every``
(perceive every k-th step and hold, e.g. 5 = the 2 Hz keyframe rate), ``image_size`` (sensor
rendering size, "tiny" by default). Cameras and radar are rendered only when the provider or the
observation needs them. ``info`` holds scenario, seed, time_s, speed_mps, progress_m,
route_length_m, lateral_offset_m, red_light_violations, collided (and end_reason after a step).
The privileged route input of the planner is :meth:`SumoDriveEnv.route_view`.

libsumo runs one simulation per process: the environment uses "last reset wins" semantics. A
reset closes whichever SumoDriveEnv instance of this process owns libsumo; stepping a detached
instance raises a clear RuntimeError. Use AsyncVectorEnv or Ray (one process per env) for
parallel runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bevcar.contract import DEFAULT_GRID, OUTPUT_CHANNELS, RADAR_FIELDS, RADAR_MAX_POINTS, BEVTarget
from sim.closedloop.planner import SLICE_M, RouteView, default_ego_T_ref
from sim.world.state import EGO_REAR_AXLE_TO_CENTRE_M, WorldState

ENV_ID = "bevcar/SumoDrive-v0"
ACCEL_SCALE_MPS2 = 6.0
ACCEL_MAX_MPS2 = 3.0
STEER_SCALE_RAD = 0.5
CURVATURE_SCALE_1PM = 0.5
WHEELBASE_M = 2.588
HIGHWAY_PREFIX = "highway-env:"
_OFFROAD_M = 1.0
_BLOCKED_WINDOW_S = 30.0
_AHEAD_M = 80.0

#: The one env instance of this process that owns libsumo ("last reset wins").
_LIBSUMO_OWNER: SumoDriveEnv | None = None


class UsageError(ValueError):
    """Bad user input at a boundary (env options, CLI)."""


# --- route geometry ---------------------------------------------------------------------------


@dataclass
class RouteJunction:
    """A junction entry on the route: where a stop may be required."""

    s_m: float
    tls_id: str
    link_index: int
    stop_sign: bool
    minor: bool = False
    length_m: float = 0.0


class RoutePath:
    """The ego's reference path: a world-frame polyline with arc length, speed limits and junctions.

    Why: route and reference path are privileged simulator data (section 7); progress, route
    completion and off-route distance are measured against it.
    """

    def __init__(
        self,
        xy_m: NDArray[np.float64],
        speed_mps: NDArray[np.float64],
        lane_width_m: float,
        junctions: list[RouteJunction] | None = None,
        end_s_m: float | None = None,
    ) -> None:
        xy = np.asarray(xy_m, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
        xy, sp = xy[keep], np.asarray(speed_mps, dtype=np.float64)[keep]
        seglen = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seglen)])
        self.length_m = float(end_s_m if end_s_m is not None else s[-1])
        # resample at SLICE_M and extend straight past the end so lookahead always works
        ext = xy[-1] + (xy[-1] - xy[-2]) / max(seglen[-1], 1e-9) * _AHEAD_M
        xy = np.vstack([xy, ext])
        sp = np.append(sp, sp[-1])
        s = np.append(s, s[-1] + _AHEAD_M)
        self.s_m = np.arange(0.0, s[-1], SLICE_M)
        self.xy_m = np.stack([np.interp(self.s_m, s, xy[:, 0]), np.interp(self.s_m, s, xy[:, 1])], 1)
        self.speed_mps = np.interp(self.s_m, s, sp)
        self.lane_width_m = float(lane_width_m)
        self.junctions = sorted(junctions or [], key=lambda j: j.s_m)
        self._hint = 0

    def project(self, xy: NDArray[np.floating]) -> tuple[float, float]:
        """(s, signed lateral offset, left positive) of a world point, searching near the last hit."""
        p = np.asarray(xy, dtype=np.float64)
        lo = max(0, self._hint - 40)
        hi = min(len(self.s_m), self._hint + 200)
        d2 = np.sum((self.xy_m[lo:hi] - p) ** 2, axis=1)
        j = lo + int(np.argmin(d2))
        if d2[j - lo] > 25.0:  # lost: global search
            d2 = np.sum((self.xy_m - p) ** 2, axis=1)
            j = int(np.argmin(d2))
        self._hint = j
        j1 = min(j, len(self.s_m) - 2)
        a, b = self.xy_m[j1], self.xy_m[j1 + 1]
        t = b - a
        seg = float(np.hypot(*t))
        t = t / max(seg, 1e-9)
        rel = p - a
        u = float(np.clip(rel @ t, -SLICE_M, SLICE_M * 2))
        lat = float(t[0] * rel[1] - t[1] * rel[0])
        return float(self.s_m[j1] + u), lat

    def reset_hint(self) -> None:
        self._hint = 0

    def view(self, world_T_ego: NDArray[np.floating], s_ego_m: float, stop_at_m: float | None) -> RouteView:
        """The route ahead of the ego in its frame (RouteView for the planner)."""
        j0 = int(np.clip(np.searchsorted(self.s_m, s_ego_m), 0, len(self.s_m) - 1))
        j1 = min(len(self.s_m), j0 + int(_AHEAD_M / SLICE_M))
        pts = self.xy_m[j0:j1]
        m = np.asarray(world_T_ego, dtype=np.float64)
        rel = pts - m[:2, 3]
        ego_xy = rel @ m[:2, :2]  # R^T (p - t)
        # start at the ego's own projection so that slice k lies k * SLICE_M ahead
        ego_xy = np.vstack([[0.0, 0.0], ego_xy[ego_xy[:, 0] > 0.0]]) if len(ego_xy) else np.zeros((1, 2))
        d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ego_xy, axis=0), axis=1))])
        if d[-1] < SLICE_M:
            ego_xy = np.array([[0.0, 0.0], [SLICE_M, 0.0]])
            d = np.array([0.0, SLICE_M])
        ss = np.arange(0.0, d[-1], SLICE_M)
        path = np.stack([np.interp(ss, d, ego_xy[:, 0]), np.interp(ss, d, ego_xy[:, 1])], 1)
        return RouteView(
            path, float(self.speed_mps[j0]), stop_at_m, max(0.0, self.length_m - s_ego_m)
        )


def sumo_route_path(net: Any, route_edges: tuple[str, ...], start_lane_index: int) -> RoutePath:
    """RoutePath along SUMO lanes of ``route_edges`` (internal junction lanes included).

    Lanes are chosen backwards so each connects to the next edge's chosen lane; on the first
    edge the allowed lane nearest the ego's start lane is taken (a lateral shift, not a lane
    change manoeuvre).
    """

    def car_lanes(eid: str) -> list[Any]:
        return [ln for ln in net.getEdge(eid).getLanes() if ln.allows("passenger")]

    n = len(route_edges)
    chosen: list[Any] = [None] * n
    lanes_last = car_lanes(route_edges[-1])
    chosen[-1] = lanes_last[min(len(lanes_last) - 1, max(0, start_lane_index - 1))] if n == 1 else lanes_last[0]
    conn_to_next: list[Any] = [None] * n
    for k in range(n - 2, -1, -1):
        cands = []
        for ln in car_lanes(route_edges[k]):
            for c in ln.getOutgoing():
                if c.getTo().getID() == route_edges[k + 1]:
                    cands.append((ln, c))
        if not cands:
            raise UsageError(f"route edge {route_edges[k]!r} has no lane to {route_edges[k + 1]!r}")
        target_ids = {ln.getID() for ln in car_lanes(route_edges[k + 1])}
        pref = [(ln, c) for ln, c in cands if c.getToLane().getID() == chosen[k + 1].getID()]
        pool = pref or [(ln, c) for ln, c in cands if c.getToLane().getID() in target_ids] or cands
        if k == 0:
            ln, c = min(pool, key=lambda lc: abs(lc[0].getIndex() - start_lane_index))
        else:
            ln, c = pool[0]
        chosen[k], conn_to_next[k] = ln, c
        if not pref:
            chosen[k + 1] = c.getToLane()
    xy: list[tuple[float, float]] = []
    speed: list[float] = []
    junctions: list[RouteJunction] = []
    s_acc = 0.0

    def add(shape: list[tuple[float, ...]], v: float) -> None:
        nonlocal s_acc
        for p in shape:
            if xy:
                s_acc += math.hypot(p[0] - xy[-1][0], p[1] - xy[-1][1])
            xy.append((float(p[0]), float(p[1])))
            speed.append(v)

    widths = []
    for k in range(n):
        ln = chosen[k]
        widths.append(ln.getWidth())
        add(ln.getShape(), ln.getSpeed())
        c = conn_to_next[k]
        if c is not None:
            node_type = net.getEdge(route_edges[k]).getToNode().getType()
            state = c.getState() if hasattr(c, "getState") else ""
            junctions.append(
                RouteJunction(
                    s_acc, c.getTLSID() or "", int(c.getTLLinkIndex()),
                    node_type in ("priority_stop", "allway_stop"), state in ("m", "=", "s", "w"),
                )
            )
            via = c.getViaLaneID()
            s_before = s_acc
            if via:
                try:
                    add(net.getLane(via).getShape(), ln.getSpeed())
                except (KeyError, AttributeError):
                    pass
            junctions[-1].length_m = s_acc - s_before
    return RoutePath(np.array(xy), np.array(speed), float(np.mean(widths)), junctions)


# --- the environment -----------------------------------------------------------------------------


def _bev_rgb(probs: NDArray[np.floating]) -> NDArray[np.uint8]:
    """A small colour rendering of a BEV (rows flipped so forward is up)."""
    p = np.asarray(probs)
    img = np.full((p.shape[1], p.shape[2], 3), 30, dtype=np.float32)
    colours = {0: (90, 90, 90), 2: (200, 200, 60), 3: (60, 120, 60), 4: (220, 40, 40), 5: (240, 200, 0), 6: (220, 220, 220), 7: (40, 120, 250)}
    for ch, col in colours.items():
        a = np.clip(p[ch], 0, 1)[..., None]
        img = img * (1 - a) + np.array(col, np.float32) * a
    return np.ascontiguousarray(img[::-1]).astype(np.uint8)


class SumoDriveEnv(gym.Env):
    """Closed-loop driving in a SUMO (or highway-env) scenario; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "highway",
        *,
        observation: str = "bev",
        action: str = "steer",
        perception: Any = "oracle",
        perception_kwargs: dict[str, Any] | None = None,
        image_size: str = "tiny",
        gt_visibility: bool | None = None,
        duration_s: float | None = None,
        perception_every: int = 1,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if observation not in ("bev", "sensors"):
            raise UsageError(f"observation must be 'bev' or 'sensors', got {observation!r}")
        if action not in ("steer", "curvature"):
            raise UsageError(f"action must be 'steer' or 'curvature', got {action!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UsageError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        from sim.closedloop.perception import make_provider

        self.render_mode = render_mode
        self.scenario_name = str(scenario)
        self.observation_mode = observation
        self.action_mode = action
        self.provider = make_provider(perception, **(perception_kwargs or {}))
        self.image_size = image_size
        self.duration_s = duration_s
        if int(perception_every) < 1:
            raise UsageError(f"perception_every must be >= 1, got {perception_every!r}")
        self.perception_every = int(perception_every)
        self.gt_visibility = (self.provider.name != "oracle") if gt_visibility is None else gt_visibility
        self.ego_T_ref = default_ego_T_ref()
        self.grid = DEFAULT_GRID
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._rig: Any = None
        if observation == "bev":
            self.observation_space = spaces.Box(0.0, 1.0, (len(OUTPUT_CHANNELS), self.grid.Z, self.grid.X), np.float32)
        else:
            from sim.sensors.rig import IMAGE_SIZES

            h, w = IMAGE_SIZES[image_size]
            self.observation_space = spaces.Dict(
                {
                    "images": spaces.Box(0, 255, (6, h, w, 3), np.uint8),
                    "radar": spaces.Box(-1e6, 1e6, (RADAR_MAX_POINTS, len(RADAR_FIELDS)), np.float32),
                    "radar_count": spaces.Box(0, RADAR_MAX_POINTS, (1,), np.int32),
                    "ego_speed_mps": spaces.Box(0.0, 100.0, (1,), np.float32),
                }
            )
        self.world: Any = None
        self._world_key: str | None = None
        self.route: RoutePath | None = None
        self.state: WorldState | None = None
        self.target: BEVTarget | None = None
        self.probs: NDArray[np.float32] | None = None
        self.frame: Any = None
        self.episode_seed = 0
        self._detached = False

    # --- helpers ---------------------------------------------------------------------------

    def action_from(self, accel_mps2: float, curvature_1pm: float) -> NDArray[np.float32]:
        """The normalised action for physical commands (inverse of the action mapping)."""
        a0 = np.clip(accel_mps2 / ACCEL_SCALE_MPS2, -1, 1)
        if self.action_mode == "curvature":
            a1 = curvature_1pm / CURVATURE_SCALE_1PM
        else:
            a1 = math.atan(curvature_1pm * WHEELBASE_M) / STEER_SCALE_RAD
        return np.array([a0, np.clip(a1, -1, 1)], dtype=np.float32)

    def _commands(self, action: NDArray[np.floating]) -> tuple[float, float]:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        accel = float(min(a[0] * ACCEL_SCALE_MPS2, ACCEL_MAX_MPS2))
        if self.action_mode == "curvature":
            kappa = float(a[1] * CURVATURE_SCALE_1PM)
        else:
            kappa = float(math.tan(a[1] * STEER_SCALE_RAD) / WHEELBASE_M)
        return accel, kappa

    def _make_world(self, name: str) -> Any:
        if name.startswith(HIGHWAY_PREFIX):
            from sim.world.highway import HighwayWorld

            return HighwayWorld(name[len(HIGHWAY_PREFIX) :], duration_s=self.duration_s)
        from scenarios import load_scenario
        from sim.world.sumo import SumoWorld

        try:
            scn = load_scenario(name)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if self.duration_s is not None:
            scn = scn.with_(duration_s=float(self.duration_s))
        return SumoWorld(scn)

    def _claim_libsumo(self) -> None:
        global _LIBSUMO_OWNER
        if _LIBSUMO_OWNER is not None and _LIBSUMO_OWNER is not self:
            other = _LIBSUMO_OWNER
            if other.world is not None and not other.scenario_name.startswith(HIGHWAY_PREFIX):
                other.world.close()
            other._detached = True
        _LIBSUMO_OWNER = self
        self._detached = False

    @property
    def is_sumo(self) -> bool:
        return not self.scenario_name.startswith(HIGHWAY_PREFIX)

    def _signal_chars(self) -> dict[str, str]:
        if not self.is_sumo:
            return {}
        import libsumo

        out = {}
        for j in self.route.junctions if self.route else ():
            if j.tls_id and j.tls_id not in out:
                out[j.tls_id] = libsumo.trafficlight.getRedYellowGreenState(j.tls_id)
        return out

    def stop_required_at(self, s_ego_m: float) -> float | None:
        """Path distance to the next junction entry where the signal is red/yellow (or a stop sign)."""
        if self.route is None:
            return None
        chars = self._signal_chars_cache
        for j in self.route.junctions:
            d = j.s_m - s_ego_m
            if d < -1.0:
                continue
            if d > 60.0:
                break
            if j.stop_sign and j.s_m not in self._stopped_at:
                return d
            if j.tls_id:
                st = chars.get(j.tls_id, "")
                if 0 <= j.link_index < len(st) and st[j.link_index] in "rRyYu":
                    return d
            if d > 0:
                break
        return None

    def yield_required_at(self, s_ego_m: float) -> tuple[float, NDArray[np.float64]] | None:
        """(path distance, world conflict point) of the next junction where the ego gives way."""
        if self.route is None:
            return None
        front = EGO_REAR_AXLE_TO_CENTRE_M + 4.084 / 2.0
        for j in self.route.junctions:
            d = j.s_m - s_ego_m
            if d < front - 0.5:
                continue
            if d > 50.0:
                break
            minor = j.minor
            if j.tls_id:
                st = self._signal_chars_cache.get(j.tls_id, "")
                minor = 0 <= j.link_index < len(st) and st[j.link_index] == "g"
            if minor:
                k = int(np.clip(np.searchsorted(self.route.s_m, j.s_m + 8.0), 0, len(self.route.s_m) - 1))
                return d, self.route.xy_m[k]
            break
        return None

    def route_view(self) -> RouteView:
        """The planner's route input at the current state."""
        assert self.state is not None and self.route is not None
        view = self.route.view(self.state.ego.world_T_ego, self.s_ego_m, self.stop_required_at(self.s_ego_m))
        zones = tuple(
            (j.s_m - 2.0 - self.s_ego_m, j.s_m + j.length_m + 12.0 - self.s_ego_m)
            for j in self.route.junctions
            if -60.0 < j.s_m - self.s_ego_m < 60.0
        )
        if zones:
            view = replace(view, junction_zones_m=zones)
        y = self.yield_required_at(self.s_ego_m)
        if y is None:
            return view
        m = self.state.ego.world_T_ego
        cxy = (y[1] - m[:2, 3]) @ m[:2, :2]
        return replace(view, yield_at_m=float(y[0]), conflict_ego_xy_m=(float(cxy[0]), float(cxy[1])))

    def _rear_axle_xy(self, state: WorldState) -> NDArray[np.float64]:
        return state.ego.world_T_ego[:2, 3]

    def _perceive(self, state: WorldState) -> None:
        from sim.sensors.gt import rasterize_target

        self.target = rasterize_target(state, self.ego_T_ref, self.grid, with_visibility=self.gt_visibility)
        if self.probs is not None and self._step_i % self.perception_every != 0:
            return  # hold the last perception (e.g. 2 Hz keyframes: perception_every=5)
        need_frame = self.provider.needs_sensors or self.observation_mode == "sensors"
        self.frame = None
        if need_frame:
            if self._rig is None:
                from sim.sensors.rig import SensorRig, SensorRigConfig

                self._rig = SensorRig(SensorRigConfig.named(self.image_size, condition=self.provider.condition))
            fid = f"closed:{self.scenario_name}:seed{self.episode_seed}:t{state.time_s:.2f}"
            self.frame = self._rig.render(state, fid, np.random.default_rng([self.episode_seed, self._step_i]))
        self.probs = self.provider.perceive(state, self.target, self.frame)

    def _obs(self) -> Any:
        if self.observation_mode == "bev":
            return np.array(self.probs, dtype=np.float32, copy=True)
        f = self.frame
        radar = np.zeros((RADAR_MAX_POINTS, len(RADAR_FIELDS)), np.float32)
        n = min(len(f.radar), RADAR_MAX_POINTS)
        radar[:n] = f.radar.points[:n]
        return {
            "images": np.array(f.images, dtype=np.uint8, copy=True),
            "radar": radar,
            "radar_count": np.array([n], dtype=np.int32),
            "ego_speed_mps": np.array([min(max(self.state.ego.speed_mps, 0.0), 100.0)], dtype=np.float32),
        }

    def _info(self, **extra: Any) -> dict[str, Any]:
        st = self.state
        info = {
            "scenario": self.scenario_name,
            "seed": int(self.episode_seed),
            "time_s": float(st.time_s),
            "speed_mps": float(st.ego.speed_mps),
            "progress_m": float(self.s_ego_m - self.s_start_m),
            "route_length_m": float(self.route_len_m),
            "lateral_offset_m": float(self.lat_m),
            "red_light_violations": int(self.red_violations),
            "collided": bool(self.collided),
        }
        info.update(extra)
        return info

    # --- gym API ----------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Start an episode; ``options={"scenario": name}`` switches the scenario."""
        super().reset(seed=seed)
        options = options or {}
        name = str(options.get("scenario", self.scenario_name))
        world_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        if not name.startswith(HIGHWAY_PREFIX):
            self._claim_libsumo()
        if self.world is None or self._world_key != name:
            if self.world is not None:
                self.world.close()
            self.scenario_name = name
            self.world = self._make_world(name)
            self._world_key = name
        self.episode_seed = world_seed
        self._step_i = 0
        state = self.world.reset(seed=world_seed)
        self.state = state
        self.dt_s = float(self.world.scenario.step_length_s)
        self.route = self._build_route(state)
        self.route.reset_hint()
        self.s_ego_m, self.lat_m = self.route.project(self._rear_axle_xy(state))
        self.s_start_m = self.s_ego_m
        self.route_len_m = max(1.0, self.route.length_m - self.s_start_m)
        v_lim = float(np.mean(self.route.speed_mps))
        self.t_max_s = self.route_len_m / (0.4 * max(v_lim, 1.0)) + 20.0
        self.t0_s = float(state.time_s)
        self.collided = False
        self.red_violations = 0
        self._stopped_at: set[float] = set()
        self._progress_hist: list[tuple[float, float]] = [(self.t0_s, self.s_ego_m)]
        self._signal_chars_cache = self._signal_chars()
        self.provider.reset(world_seed)
        self.probs = None
        self._perceive(state)
        return self._obs(), self._info()

    def _build_route(self, state: WorldState) -> RoutePath:
        if not self.is_sumo:
            return self.world.route_path()
        from scenarios.build import read_net

        net = read_net(self.world.net_file)
        lane = state.ego.lane_id
        idx = int(lane.rsplit("_", 1)[1]) if lane and "_" in lane and not lane.startswith(":") else 1
        return sumo_route_path(net, state.ego.route_edges, idx)

    def step(self, action: NDArray[np.floating]) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Apply the action for one step (0.1 s); see the module docstring for reward and ends."""
        if self.world is None or self.state is None:
            raise RuntimeError("SumoDriveEnv.step() before reset()")
        if self._detached:
            raise RuntimeError(
                "this SumoDriveEnv lost libsumo to another instance's reset() (one simulation per "
                "process); reset() it again or run environments in separate processes"
            )
        accel, kappa = self._commands(action)
        prev_s = self.s_ego_m
        chars_before = self._signal_chars_cache
        state = self.world.step(accel_mps2=accel, curvature_1pm=kappa)
        self._step_i += 1
        self.state = state
        self._signal_chars_cache = self._signal_chars()
        if state.ego_active:
            self.s_ego_m, self.lat_m = self.route.project(self._rear_axle_xy(state))
        else:
            self.s_ego_m = max(self.s_ego_m, self.route.length_m)
        reward = 0.1 * (self.s_ego_m - prev_s)
        # red light: the rear axle passes a junction entry + front offset while red
        front = EGO_REAR_AXLE_TO_CENTRE_M + state.ego.length_m / 2.0
        for j in self.route.junctions:
            if prev_s + front < j.s_m <= self.s_ego_m + front and j.tls_id:
                st = chars_before.get(j.tls_id, "")
                if 0 <= j.link_index < len(st) and st[j.link_index] in "rR":
                    self.red_violations += 1
                    reward -= 1.0
            if j.stop_sign and abs(j.s_m - (self.s_ego_m + front)) < 5.0 and state.ego.speed_mps < 0.1:
                self._stopped_at.add(j.s_m)
        terminated, truncated, reason = False, False, ""
        if state.collisions:
            self.collided = True
            terminated, reason = True, "collision"
            reward -= 10.0
        elif not state.ego_active or self.s_ego_m >= self.route.length_m - 1.0:
            terminated, reason = True, "success"
        elif (
            abs(self.lat_m) - state.ego.width_m / 2 - self.route.lane_width_m / 2 > _OFFROAD_M
            and not any(abs(j.s_m - self.s_ego_m) < 15.0 for j in self.route.junctions)
        ):
            terminated, reason = True, "offroad"
            reward -= 5.0
        t = float(state.time_s)
        waiting = self.stop_required_at(self.s_ego_m) is not None
        if not waiting:
            self._progress_hist.append((t, self.s_ego_m))
        else:
            self._progress_hist = [(t, self.s_ego_m)]
        while len(self._progress_hist) > 1 and self._progress_hist[1][0] <= t - _BLOCKED_WINDOW_S:
            self._progress_hist.pop(0)
        t_first, s_first = self._progress_hist[0]
        if not terminated and t - t_first >= _BLOCKED_WINDOW_S - 1e-6 and self.s_ego_m - s_first < 1.0:
            truncated, reason = True, "blocked"
        if not terminated and not truncated:
            if t - self.t0_s >= self.t_max_s:
                truncated, reason = True, "timeout"
            elif self.world.done:
                truncated, reason = True, "duration"
        self._perceive(state)
        return self._obs(), float(reward), bool(terminated), bool(truncated), self._info(end_reason=reason)

    def render(self) -> NDArray[np.uint8] | None:
        """``rgb_array``: the current BEV (perceived) as a 200 x 200 colour image."""
        if self.render_mode != "rgb_array":
            return None
        if self.probs is None:
            return np.zeros((self.grid.Z, self.grid.X, 3), np.uint8)
        return _bev_rgb(self.probs)

    def close(self) -> None:
        """Release the simulation (safe to call repeatedly)."""
        global _LIBSUMO_OWNER
        if self.world is not None and not self._detached:
            self.world.close()
        self.world = None
        self._world_key = None
        if _LIBSUMO_OWNER is self:
            _LIBSUMO_OWNER = None


def register() -> None:
    """Register ``bevcar/SumoDrive-v0`` once (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="sim.closedloop.env:SumoDriveEnv")


register()
