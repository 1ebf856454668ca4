"""highway-env as a second closed-loop backend, emitting the same WorldState as the SUMO world.

Why: highway-env is light and fast for vehicle-channel robustness studies; exposing its state as
:class:`sim.world.state.WorldState` lets the same sensors, GT, perception and planner run on it.

Conventions handled here (docs/sim-conventions.md, "highway-env"):

* highway-env's world y axis points to the *right* of a vehicle heading +x (screen axes). The
  testbed's world frame is right-handed (y left), so every point is mapped ``(x, y) -> (x, -y)``
  and every heading ``h -> -h``;
* vehicle positions are box centres; the ego's rear-axle pose is centre - 1.0 m along heading;
* the reward code of merge / roundabout (and the multi-agent info of intersection) assumes
  discrete meta-actions and crashes with ContinuousAction already in ``reset()``: the wrapper
  replaces ``_reward``, ``_rewards`` and ``_info`` on the instance and steps the dynamics through
  ``_simulate`` (no observation, no reward), with simulation = policy frequency = 10 Hz;
* map classes: drivable area = lane polygons (chopped in 40 m pieces); STRIPED lines become lane
  dividers, or road dividers when the lane across has the opposite heading. Walkways, crossings,
  stop lines and car parks have no counterpart and stay empty.

Scenarios: ``highway``, ``merge``, ``roundabout``, ``intersection`` (and ``highway-fast``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environment ids with gymnasium)
import numpy as np
from gymnasium.envs.registration import load_env_creator
from highway_env.road.lane import LineType
from numpy.typing import NDArray

from bevcontract.errors import ScenarioError
from sim.world.route import RouteJunction, RoutePath
from sim.world.state import (
    EGO_ID,
    EGO_REAR_AXLE_TO_CENTRE_M,
    Collision,
    EgoState,
    StaticMap,
    VehicleBox,
    WorldState,
)

ENV_IDS: dict[str, str] = {
    "highway": "highway-v0",
    "highway-fast": "highway-fast-v0",
    "merge": "merge-v0",
    "roundabout": "roundabout-v0",
    "intersection": "intersection-v1",
}
#: Episode length per scenario: at least 1.5 x what the oracle planner needs for the route
#: (measured over seeds 0-9: highway 25 s, merge 24 s, roundabout 37 s, intersection 33 s).
DURATION_S: dict[str, float] = {
    "highway": 40.0,
    "highway-fast": 40.0,
    "merge": 40.0,
    "roundabout": 60.0,
    "intersection": 50.0,
}
#: Traffic of the intersection scenario (see HighwayWorld.__init__).
INTERSECTION_TRAFFIC: dict[str, float] = {"initial_vehicle_count": 5, "spawn_probability": 0.25}
_STEP_S = 0.1
#: The ego's give-way line sits this far (m) before the intersection interior. highway-env's IDM
#: vehicles cut the corner when they turn into the exit lane beside the ego's approach (seed 8 of
#: intersection-v1 drove into an ego waiting 1 m before the interior); real stop lines are set
#: back from the conflict area for the same reason.
_GIVE_WAY_SETBACK_M = 3.0
#: intersection-v1's junction box: |x|, |y| below its outer distance (right-turn radius 9 m +
#: half a 4 m lane) plus a car length (a car stuck mid-turn pokes out of the interior). Another
#: vehicle standing with its centre inside it for GRIDLOCK_S is gridlocked and removed. Measured
#: over seeds 0-19 with the oracle ego: 20 / 20 successes at (16 m, 3 s); 19 / 20 at (13.5 m,
#: 3 s) and at (16 m, 8 s), each one NPC gridlock. highway-env's vehicles do not wait inside the
#: box otherwise (they queue before it), so the crossing traffic that is the hazard is untouched.
_INTERSECTION_INTERIOR_M = 16.0
GRIDLOCK_S = 3.0
_ROUTE_MAX_M = 500.0


@dataclass(frozen=True)
class HighwayScenario:
    """The scenario fields the closed loop reads (mirrors scenarios.spec.Scenario)."""

    name: str
    duration_s: float = 40.0
    step_length_s: float = _STEP_S
    seed: int = 0


def _gives_way(lane_index: Any) -> bool:
    """Whether the ego gives way on entering this lane: the interior of intersection-v1 seen from
    the ego's minor approach (``ir*`` -> ``il*``; the horizontal road has the right of way)."""
    return (
        bool(lane_index)
        and str(lane_index[0]).startswith("ir")
        and str(lane_index[1]).startswith("il")
    )


def _turns_around(lane: Any, nxt: Any) -> bool:
    """Whether ``nxt`` starts heading back (> 120 degrees) against the end of ``lane``."""
    d = float(nxt.heading_at(0.0)) - float(lane.heading_at(lane.length))
    return abs((d + math.pi) % (2 * math.pi) - math.pi) > math.radians(120.0)


def _flip(xy: Any) -> NDArray[np.float64]:
    p = np.asarray(xy, dtype=np.float64).copy()
    p[..., 1] = -p[..., 1]
    return p


class HighwayWorld:
    """A highway-env environment driven by (accel, curvature) commands, emitting WorldStates."""

    def __init__(self, name: str, duration_s: float | None = None, vehicles_count: int = 20) -> None:
        if name not in ENV_IDS:
            raise ScenarioError(
                f"unknown highway-env scenario {name!r}; use one of {sorted(ENV_IDS)}"
            )
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame (read at display init)
        self.scenario = HighwayScenario(name, float(duration_s or DURATION_S[name]))
        config = {
            "action": {"type": "ContinuousAction", "acceleration_range": (-6.0, 3.0), "steering_range": (-math.pi / 4, math.pi / 4)},
            "observation": {"type": "AttributesObservation", "attributes": ["time"]},
            "simulation_frequency": 10,
            "policy_frequency": 10,
            "duration": 1e6,
            "offroad_terminal": False,
        }
        if name.startswith("highway"):
            config["vehicles_count"] = vehicles_count
        if name == "intersection":
            # highway-env's own density (10 + a spawn at p 0.6 per second) gridlocks its IDM
            # vehicles in the junction about as often as not, whoever drives the ego; at this
            # density crossing traffic (the challenger included) still meets the ego every episode
            config.update(INTERSECTION_TRAFFIC)
        base = load_env_creator(gym.spec(ENV_IDS[name]).entry_point)
        # discrete-action reward / info code crashes with continuous actions (already in the
        # constructor's reset): a subclass without them
        cls = type(f"Continuous{base.__name__}", (base,), {
            "_reward": lambda self, action: 0.0,
            "_rewards": lambda self, action: {},
            "_info": lambda self, obs, action=None: {},
        })
        self.env = cls(config=config)
        self._static: StaticMap | None = None
        self._time = 0.0
        self._route: Any = None
        self._collided = False
        self._standing_s = {}
        self.removed_gridlocked = 0

    @property
    def done(self) -> bool:
        return self._time >= self.scenario.duration_s - 1e-9

    def close(self) -> None:
        """Release the environment (safe to call twice)."""
        if self.env is not None:
            self.env.close()

    # --- lifecycle ------------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> WorldState:
        self.env.reset(seed=int(seed or 0))
        self._time = 0.0
        self._collided = False
        self._standing_s: dict[int, float] = {}
        self.removed_gridlocked = 0
        self._static = self._build_static_map()
        self._route = None
        return self._state()

    def step(self, accel_mps2: float | None = None, curvature_1pm: float | None = None) -> WorldState:
        ego = self.env.vehicle
        a = 0.0 if accel_mps2 is None else float(accel_mps2)
        kappa = 0.0 if curvature_1pm is None else float(curvature_1pm)
        # bicycle referenced at the centre: yaw rate = v sin(beta) / (L/2) -> sin(beta) = kappa L / 2
        sb = float(np.clip(kappa * ego.LENGTH / 2.0, -0.99, 0.99))
        beta = math.asin(sb)
        delta = math.atan(2.0 * math.tan(beta))
        # highway-env's heading is clockwise in our frame: flip the steering sign
        delta = -delta
        # highway-env lets a vehicle reverse (Vehicle.MIN_SPEED is -40 m/s); the ego only drives
        # forward, so braking is capped at what stops it exactly within this step.
        a = max(a, -max(float(ego.speed), 0.0) / _STEP_S)
        acc_n = float(np.clip((a - (-6.0)) / 9.0 * 2.0 - 1.0, -1.0, 1.0))
        steer_n = float(np.clip(delta / (math.pi / 4), -1.0, 1.0))
        self.env.time += 1.0 / self.env.config["policy_frequency"]
        self.env._simulate(np.array([acc_n, steer_n]))
        ego.speed = max(float(ego.speed), 0.0)  # the action's rounding must not leave it reversing
        self._time += _STEP_S
        if self.scenario.name == "intersection":
            self._clear_gridlock()
        return self._state()

    def _clear_gridlock(self) -> None:
        """Remove other vehicles that have stood inside the junction interior for GRIDLOCK_S.

        Why: highway-env's IDM vehicles deadlock each other inside intersection-v1 when several
        turn into one exit at once (seeds 8 and 11 of 0-19 froze the junction for good, with the
        oracle ego waiting outside). highway-env has no teleport; SUMO's time-to-teleport solves
        the same problem by removing the stuck vehicle, and so does this.
        """
        road = self.env.road
        ego = self.env.vehicle
        keep = []
        for v in road.vehicles:
            if v is ego:
                keep.append(v)
                continue
            inside = bool(np.all(np.abs(np.asarray(v.position)) < _INTERSECTION_INTERIOR_M))
            key = id(v)
            if inside and abs(float(v.speed)) < 0.1:
                self._standing_s[key] = self._standing_s.get(key, 0.0) + _STEP_S
            else:
                self._standing_s.pop(key, None)
            if self._standing_s.get(key, 0.0) >= GRIDLOCK_S:
                self._standing_s.pop(key, None)
                self.removed_gridlocked += 1
                continue
            keep.append(v)
        road.vehicles = keep

    # --- geometry -------------------------------------------------------------------------------

    def _build_static_map(self) -> StaticMap:
        net = self.env.road.network
        drivable: list[NDArray[np.float64]] = []
        lane_div: list[NDArray[np.float64]] = []
        road_div: list[NDArray[np.float64]] = []
        for lane in net.lanes_list():
            length = float(lane.length)
            n_piece = max(1, int(math.ceil(length / 40.0)))
            for k in range(n_piece):
                s0, s1 = k * length / n_piece, (k + 1) * length / n_piece
                ss = np.linspace(s0, s1, max(2, int((s1 - s0) / 2.0) + 1))
                w = [lane.width_at(s) / 2.0 for s in ss]
                left = np.array([lane.position(s, -hw) for s, hw in zip(ss, w)])
                right = np.array([lane.position(s, hw) for s, hw in zip(ss, w)])
                drivable.append(_flip(np.vstack([left, right[::-1]])))
                for side, sign in ((0, -1.0), (1, 1.0)):
                    lt = lane.line_types[side]
                    if lt not in (LineType.STRIPED, LineType.CONTINUOUS):
                        continue
                    line = left if side == 0 else right
                    sm = 0.5 * (s0 + s1)
                    probe = lane.position(sm, sign * (lane.width_at(sm) / 2.0 + 0.5))
                    opposite = False
                    try:
                        other = net.get_lane(net.get_closest_lane_index(probe))
                        if other is not lane and other.on_lane(probe):
                            so, _ = other.local_coordinates(probe)
                            dh = abs((other.heading_at(so) - lane.heading_at(sm) + math.pi) % (2 * math.pi) - math.pi)
                            opposite = dh > math.pi / 2
                    except (KeyError, ValueError, IndexError):
                        opposite = False
                    if opposite:
                        road_div.append(_flip(line))
                    elif lt == LineType.STRIPED:
                        lane_div.append(_flip(line))
        allpts = np.vstack(drivable)
        bounds = (float(allpts[:, 0].min()), float(allpts[:, 1].min()), float(allpts[:, 0].max()), float(allpts[:, 1].max()))
        return StaticMap(drivable_area=tuple(drivable), road_divider=tuple(road_div), lane_divider=tuple(lane_div), bounds_xy_m=bounds)

    def route_path(self) -> RoutePath:
        """The ego's reference path: its lane and successors (its planned route where it has one)."""
        net = self.env.road.network
        ego = self.env.vehicle
        rng = np.random.default_rng(0)
        index = ego.lane_index
        pts: list[NDArray[np.float64]] = []
        speeds: list[float] = []
        total = 0.0
        # (point index where the lane starts, lane length) of every give-way junction on the way
        give_way: list[tuple[int, float]] = []
        route = list(getattr(ego, "route", None) or [])
        seen = set()
        for _ in range(40):
            lane = net.get_lane(index)
            s_start = float(lane.local_coordinates(ego.position)[0]) if not pts else 0.0
            ss = np.arange(max(0.0, s_start - 10.0), lane.length, 1.0)
            if len(ss) and _gives_way(index):
                give_way.append((sum(len(q) for q in pts), float(lane.length)))
            if len(ss):
                p = np.array([lane.position(s, 0.0) for s in ss])
                pts.append(p)
                speeds += [float(lane.speed_limit or 20.0)] * len(ss)
                total += float(ss[-1] - ss[0])
            seen.add(index)
            if total >= _ROUTE_MAX_M:
                break
            try:
                nxt = net.next_lane(index, route=route or None, position=ego.position, np_random=rng)
            except (KeyError, IndexError, ValueError):
                break
            if nxt == index or nxt in seen or _turns_around(lane, net.get_lane(nxt)):
                break  # the route ends here (the network's only way on is back where it came from)
            index = nxt
        xy = _flip(np.vstack(pts))
        seglen = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seglen)])
        end = min(float(s[-1]), _ROUTE_MAX_M + 10.0)
        keep = s <= end + 1e-6
        width = float(net.get_lane(ego.lane_index).width_at(0.0))
        junctions = [
            RouteJunction(float(s[k]) - _GIVE_WAY_SETBACK_M, "", -1, False, minor=True, length_m=length + _GIVE_WAY_SETBACK_M)
            for k, length in give_way
            if k < len(s) and s[k] <= end
        ]
        return RoutePath(xy[keep], np.array(speeds)[keep], width, junctions, end_s_m=end)

    # --- state ----------------------------------------------------------------------------------

    def _box(self, v: Any, vid: str) -> VehicleBox:
        c = _flip(v.position)
        h = -float(v.heading)
        spd = float(v.speed)
        return VehicleBox(
            vid, (float(c[0]), float(c[1])), 0.0, h, float(v.LENGTH), float(v.WIDTH), 1.5,
            (spd * math.cos(h), spd * math.sin(h)), "vehicle.car", (160, 160, 160),
        )

    def _state(self) -> WorldState:
        ego_v = self.env.vehicle
        ego_box = self._box(ego_v, EGO_ID)
        h = ego_box.heading_rad
        c, s = math.cos(h), math.sin(h)
        rx = ego_box.centre_xy_m[0] - EGO_REAR_AXLE_TO_CENTRE_M * c
        ry = ego_box.centre_xy_m[1] - EGO_REAR_AXLE_TO_CENTRE_M * s
        world_T_ego = np.array([[c, -s, 0, rx], [s, c, 0, ry], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
        li = ego_v.lane_index
        ego = EgoState(world_T_ego, float(ego_v.speed), 0.0, float(ego_v.LENGTH), float(ego_v.WIDTH), (), f"{li[0]}-{li[1]}_{li[2]}" if li else "", 1.5)
        others = []
        for i, v in enumerate(self.env.road.vehicles):
            if v is ego_v:
                continue
            if np.hypot(*(np.asarray(v.position) - ego_v.position)) > 90.0:
                continue
            others.append((v, self._box(v, f"v{id(v) % 100000}_{i}")))
        collisions: tuple[Collision, ...] = ()
        if ego_v.crashed:  # reported on every step while in contact, like the SUMO backend
            self._collided = True
            collisions = (self._collision(ego, ego_box, others),)
        return WorldState(self._time, ego, tuple(b for _, b in others), self._static, np.zeros((0, 2)), collisions, True)

    def _collision(self, ego: EgoState, ego_box: VehicleBox, others: list[tuple[Any, VehicleBox]]) -> Collision:
        """The contact, classified with nuPlan's at-fault rule (as the SUMO backend does)."""
        c0 = np.asarray(ego_box.centre_xy_m)
        if not others:
            return Collision("static", True, "geometry", ego.speed_mps, 0.0, "static", "front")
        v, box = min(others, key=lambda vb: float(np.hypot(*(np.asarray(vb[1].centre_xy_m) - c0))))
        fwd = ego.world_T_ego[:2, 0]
        left = np.array([-fwd[1], fwd[0]])
        rel = np.asarray(box.centre_xy_m) - c0
        u = float(rel @ fwd) / (ego_box.length_m / 2 + box.length_m / 2)
        w = float(rel @ left) / (ego_box.width_m / 2 + box.width_m / 2)
        kind = "front" if u >= abs(w) else "rear" if -u >= abs(w) else "lateral"
        other_speed = float(v.speed)
        if ego.speed_mps < 0.05:
            at_fault = False
        elif other_speed < 0.05:
            at_fault = True
        else:
            at_fault = kind != "rear"
        return Collision(box.vid, at_fault, "geometry", ego.speed_mps, other_speed, "vehicle.car", kind)
