"""The SUMO world: runs a Scenario through libsumo and emits one :class:`WorldState` per step.

This module is the only one that imports libsumo; everything else talks to SUMO through
:class:`SumoWorld` (e.g. :meth:`SumoWorld.traffic_light_states`, :meth:`SumoWorld.fault_text`).

One simulation per process: libsumo has no connection labels and silently replaces a running
simulation when started again, so a process has at most one *live* SumoWorld, its owner:

* ``reset()`` of a world while another world of the process is live raises
  :class:`SumoAlreadyRunningError`, which names the live world and the fix (``close()`` it, or run
  the second world in its own process: gymnasium's AsyncVectorEnv, Ray);
* a world's own ``reset()`` restarts its simulation in place, so reset after reset just works;
* ``close()`` (or dropping the last reference to the world) frees libsumo for the next world.

Ego control (``step(accel_mps2, curvature_1pm)``):

* both None: SUMO's car-following and lane-change models drive the ego along its route;
* ``accel_mps2`` only: longitudinal control. The commanded speed ``v + a * dt`` (>= 0) is set with
  every SUMO safety check off (:data:`SPEED_MODE_NO_CHECKS`) and no autonomous lane changes, so
  the ego can crash; SUMO keeps it on its lane and route;
* ``curvature_1pm`` given: the ego becomes a kinematic unicycle integrated here (arc of
  curvature kappa over ``v * dt``) and is placed with ``moveToXY(keepRoute=2)`` each step, so it
  can leave its lane or the road. Once lateral control is used it stays on for the episode;
  a later ``curvature_1pm=None`` means straight ahead, ``accel_mps2=None`` means constant speed.

Collisions: SUMO's own checks (``--collision.action warn``, physical overlap only, junctions on)
plus an oriented-footprint overlap test of the ego against nearby vehicles (SUMO skips egos
moved off their lane). Both land in ``WorldState.collisions`` with the contact kind (front /
rear / lateral) and nuPlan's at-fault rule (see :class:`sim.world.state.Collision`). With ``warn`` the
vehicles keep overlapping, so a contact is reported on every step until they separate; closed-loop
metrics should end the episode on the first ego collision.

Scripted events (``scenario.events``, typed in :mod:`scenarios.events`) are resolved per episode
(parameters written as ranges are drawn from the episode seed, :meth:`EventSpec.resolve`) and fire
at their ``at_s`` through the dispatch table :data:`EVENT_HANDLERS`; what happened is appended to
``SumoWorld.event_log``. Events that wait for a condition (a cut-out's trigger gap, a stopped
vehicle's release) poll it once per step.
"""

from __future__ import annotations

import contextlib
import math
import weakref
import zlib
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any, Self

import libsumo
import numpy as np
import traci.constants as tc
from numpy.typing import NDArray

from bevcontract.errors import ScenarioError, UsageError
from scenarios.build import check_route, random_route, read_net, sumo_binary
from scenarios.demand import write_demand
from scenarios.events import (
    CutIn,
    CutOut,
    EventSpec,
    LeadBrake,
    SpawnLead,
    SpawnVehicle,
    StoppedVehicle,
)
from scenarios.spec import Scenario, load_scenario
from sim.world.netmap import static_map
from sim.world.route import RoutePath, sumo_route_path
from sim.world.state import (
    EGO_HEIGHT_M,
    EGO_ID,
    EGO_LENGTH_M,
    EGO_REAR_AXLE_TO_CENTRE_M,
    EGO_WIDTH_M,
    Collision,
    EgoState,
    StaticMap,
    VehicleBox,
    WorldState,
)

# SUMO speed modes (vehicle.setSpeedMode), a bit field: bit0 keep a safe speed, bit1 respect the
# maximum acceleration, bit2 respect the maximum deceleration, bit3 respect right of way at
# intersections, bit4 brake hard rather than pass a red light, bit5 (inverted sense) *disregard*
# right of way inside intersections.
#: bits 0-4: every check on (SUMO's default); hand speed control back to the car-following model.
SPEED_MODE_DEFAULT = 31
#: bit5 only: every check off, foes inside intersections ignored too, so the ego can crash.
SPEED_MODE_NO_CHECKS = 32
#: no bit: the checks of bits 0-4 off; foes already inside an intersection are still respected.
SPEED_MODE_SCRIPTED = 0
# SUMO lane-change modes (vehicle.setLaneChangeMode), 2-bit fields: bits 0-1 strategic, 2-3
# cooperative, 4-5 speed gain, 6-7 keep right (1 = only if not in conflict with a TraCI request),
# 8-9 how a TraCI-requested change respects others (0 not at all, 1 avoid collisions, 2 also keep
# safe gaps), 10-11 sublane changes.
#: 0b01_10_01_01_01_01: SUMO's default (autonomous changes, safe gaps for TraCI changes).
LANE_CHANGE_MODE_DEFAULT = 1621
#: no autonomous change; TraCI-requested changes are made without any safety check.
LANE_CHANGE_MODE_NONE = 0

#: SUMO vClass -> nuScenes category.
CATEGORY_OF_VCLASS: dict[str, str] = {
    "passenger": "vehicle.car",
    "private": "vehicle.car",
    "taxi": "vehicle.car",
    "delivery": "vehicle.car",
    "evehicle": "vehicle.car",
    "hov": "vehicle.car",
    "custom1": "vehicle.car",
    "custom2": "vehicle.car",
    "truck": "vehicle.truck",
    "trailer": "vehicle.trailer",
    "bus": "vehicle.bus.rigid",
    "coach": "vehicle.bus.rigid",
    "tram": "vehicle.bus.bendy",
    "motorcycle": "vehicle.motorcycle",
    "moped": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "scooter": "vehicle.bicycle",
    "emergency": "vehicle.emergency.ambulance",
    "authority": "vehicle.emergency.police",
    "army": "vehicle.military",
}
#: Plausible body colours (RGB): common car paints, then commercial vehicles.
_CAR_COLOURS: tuple[tuple[int, int, int], ...] = (
    (235, 235, 235),
    (20, 20, 22),
    (128, 130, 135),
    (190, 192, 196),
    (30, 50, 110),
    (140, 20, 25),
    (60, 65, 70),
    (200, 200, 190),
    (25, 80, 50),
    (170, 120, 40),
    (90, 30, 40),
    (70, 110, 160),
)
_LARGE_COLOURS: tuple[tuple[int, int, int], ...] = (
    (240, 240, 240),
    (230, 190, 30),
    (200, 40, 30),
    (40, 90, 160),
    (220, 220, 210),
    (60, 120, 60),
)

_SUMO_OPTIONS: tuple[str, ...] = (
    "--collision.action",
    "warn",
    "--collision.mingap-factor",
    "0",
    "--collision.check-junctions",
    "true",
    "--time-to-teleport",
    "-1",
    # a background vehicle whose route SUMO found disconnected would block its lane for good
    "--time-to-teleport.disconnected",
    "1",
    "--ignore-route-errors",
    "true",
    "--no-step-log",
    "true",
    "--duration-log.disable",
    "true",
    "--xml-validation",
    "never",
)
#: Scripted vehicles that SUMO cannot insert within this time (blocked spot) are cancelled.
_INSERT_TIMEOUT_S = 3.0
#: Radius (m) around the ego within which footprints are tested for overlap.
_COLLISION_RADIUS_M = 12.0

def _is_crossing(road_id: str) -> bool:
    """Whether a person's road is a pedestrian crossing (internal edge ``:<junction>_c<k>``)."""
    if not road_id.startswith(":"):
        return False
    tail = road_id.rsplit("_", 1)[-1]
    return len(tail) > 1 and tail[0] == "c" and tail[1:].isdigit()


# --- one libsumo simulation per process (see the module docstring) ----------------------------

# The live SumoWorld that owns this process's libsumo simulation, held weakly so that a world
# dropped without close() is finalised (its __del__ closes libsumo) instead of blocking the next.
_OWNER: weakref.ref[SumoWorld] | None = None


class SumoAlreadyRunningError(UsageError, RuntimeError):
    """A second libsumo simulation was requested in a process that already runs one.

    A :class:`UsageError` (the caller asked for something that cannot work and the message names
    the fix); also a RuntimeError, the kind callers of earlier versions caught.
    """


def _owner() -> SumoWorld | None:
    return _OWNER() if _OWNER is not None else None


def _claim(world: SumoWorld) -> None:
    """Make ``world`` the owner, or raise SumoAlreadyRunningError naming the live one and the fix."""
    global _OWNER
    live = _owner()
    if live is not None and live is not world:
        raise SumoAlreadyRunningError(
            f"libsumo runs only one simulation per process and SumoWorld({live.scenario.name!r}) "
            f"is still running; call its close() first (SumoDriveEnv.close() closes its world), "
            f"or run SumoWorld({world.scenario.name!r}) in another process (gymnasium "
            "AsyncVectorEnv, Ray)"
        )
    if live is None and libsumo.simulation.isLoaded():
        raise SumoAlreadyRunningError(
            "libsumo already runs a simulation in this process that was started outside "
            "SumoWorld; close it (libsumo.close()) or use another process"
        )
    _OWNER = weakref.ref(world)


def _release(world: SumoWorld) -> None:
    """Drop ``world``'s ownership (a no-op for a world that does not own libsumo)."""
    global _OWNER
    if _OWNER is not None and _OWNER() in (world, None):
        _OWNER = None


def vehicle_colour(vid: str, category: str) -> tuple[int, int, int]:
    """A deterministic, plausible body colour for vehicle ``vid`` (stable across runs and seeds)."""
    h = zlib.crc32(vid.encode())
    palette = (
        _LARGE_COLOURS
        if category.startswith(("vehicle.bus", "vehicle.truck", "vehicle.trailer"))
        else _CAR_COLOURS
    )
    return palette[h % len(palette)]


def nav_deg_to_yaw_rad(angle_deg: float) -> float:
    """SUMO navigational angle (0 = north, clockwise, degrees) -> math yaw (CCW from +x, radians)."""
    return math.radians(90.0 - angle_deg)


def _clip_convex(subject: NDArray[np.float64], clip: NDArray[np.float64]) -> NDArray[np.float64]:
    """Intersection polygon (K, 2) of two convex polygons (Sutherland-Hodgman); K = 0 if disjoint."""

    def side(p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
        return float((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))

    # Orient the clip polygon counter-clockwise so that "inside" is the left side of each edge.
    area2 = float(
        np.sum(clip[:, 0] * np.roll(clip[:, 1], -1) - np.roll(clip[:, 0], -1) * clip[:, 1])
    )
    clip = clip if area2 > 0 else clip[::-1]
    out = [np.asarray(p, dtype=np.float64) for p in subject]
    for a, b in zip(clip, np.roll(clip, -1, axis=0), strict=True):
        pts, out = out, []
        for j, p in enumerate(pts):
            q = pts[j - 1]
            sp, sq = side(p, a, b), side(q, a, b)
            if sp >= 0:
                if sq < 0:
                    out.append(q + (p - q) * (sq / (sq - sp)))
                out.append(p)
            elif sq >= 0:
                out.append(q + (p - q) * (sq / (sq - sp)))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def _obb_overlap(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Separating-axis test of two convex quadrilaterals (4, 2)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any(pa.max(0) < pb.min(0)) or np.any(pb.max(0) < pa.min(0)):
            return False
    return True


class SumoWorld:
    """A scenario running in libsumo; ``reset`` / ``step`` return WorldState snapshots.

    Example::

        with SumoWorld(load_scenario("highway")) as world:
            state = world.reset(seed=0)
            while not world.done:
                state = world.step()
    """

    def __init__(
        self,
        scenario: Scenario | str | Path,
        *,
        extra_sumo_args: tuple[str, ...] = (),
        verbose: bool = False,
    ) -> None:
        self.scenario: Scenario = (
            scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        )
        self.net_file: Path = self.scenario.net_file()
        self.extra_sumo_args = tuple(extra_sumo_args)
        self.verbose = verbose
        self._running = False
        self._static_map: StaticMap | None = None
        self.event_log: list[str] = []
        self._reset_episode_state()

    # --- lifecycle -----------------------------------------------------------------------------

    def _reset_episode_state(self) -> None:
        self._time_s = 0.0
        self._events: list[EventSpec] = []
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        self._pollers: list[Callable[[], bool]] = []
        self._on_insert: dict[str, Callable[[], None]] = {}
        self._type_info: dict[str, tuple[float, float, float, str]] = {}
        self._colour: dict[str, tuple[int, int, int]] = {}
        self._lon_control = False
        self._lat_control = False
        self._ego_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rear axle x, y, yaw
        self._ego_speed_mps = 0.0
        self._ego_accel_mps2 = 0.0
        self._ego_z_m = 0.0
        self._ego_lane = ""
        self._junction_cache: dict[str, frozenset[str]] = {}
        self._ego_route: tuple[str, ...] = ()
        self._ego_active = False
        self._ego_dims = (EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M)
        self._spawn_count = 0
        self._last_state: WorldState | None = None
        self._timer_seq = 0

    @property
    def static_map(self) -> StaticMap:
        """The scenario's map geometry (computed once, cached per network content)."""
        if self._static_map is None:
            self._static_map = static_map(self.net_file, self.scenario.network.additional)
        return self._static_map

    @property
    def time_s(self) -> float:
        """Current simulation time."""
        return self._time_s

    @property
    def done(self) -> bool:
        """True when the scenario duration is reached or the ego has left the network."""
        return self._running and (
            self._time_s >= self.scenario.duration_s - 1e-9 or not self._ego_active
        )

    def traffic_light_states(self, tls_ids: Iterable[str]) -> dict[str, str]:
        """SUMO's signal state string (one of ``rRyYgGuos`` per link index) per traffic light id."""
        self._check_live("traffic_light_states()")
        return {t: libsumo.trafficlight.getRedYellowGreenState(t) for t in dict.fromkeys(tls_ids)}

    def route_path(self) -> RoutePath:
        """The ego's reference path of this episode (the planner's privileged route input).

        It follows the lanes of the ego's route from the lane the ego departed on. With
        ``ego.route_length_m`` the route ends that far (m, along the path) past the ego's rear
        axle at the start, so success means driving that distance.
        """
        self._check_live("route_path()")
        lane = self._ego_lane
        idx = int(lane.rsplit("_", 1)[1]) if lane and "_" in lane and not lane.startswith(":") else 1
        path = sumo_route_path(read_net(self.net_file), self._ego_route, idx)
        limit = self.scenario.ego.route_length_m
        if limit is None:
            return path
        s0_m, _ = path.project(np.asarray(self._ego_pose[:2]))
        path.reset_hint()
        return path.cut_at(s0_m + float(limit))

    def fault_text(self) -> str:
        """``"teleport: ego"`` when SUMO teleported the ego in the last step (the episode is
        invalid: the ego jumped), else ``""``."""
        self._check_live("fault_text()")
        if EGO_ID in libsumo.simulation.getStartingTeleportIDList():
            return "teleport: ego"
        return ""

    def _check_live(self, what: str) -> None:
        if not self._running or _owner() is not self:
            raise RuntimeError(
                f"SumoWorld.{what} before reset() (or after close()); call reset(seed) first"
            )

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the simulation and release libsumo for this process (safe to call repeatedly)."""
        if self._running:
            try:
                libsumo.close()
            finally:
                self._running = False
        _release(self)

    def __del__(self) -> None:  # best effort: a forgotten world must not block the process
        # Interpreter shutdown may already have torn libsumo down; nothing is left to release then.
        with contextlib.suppress(Exception):
            self.close()

    def _sumo_args(self, seed: int, routes: Path) -> list[str]:
        scn = self.scenario
        args = [
            str(sumo_binary("sumo")),
            "-n",
            str(self.net_file),
            "-r",
            str(routes),
            "--step-length",
            f"{scn.step_length_s}",
            "--seed",
            str(int(seed)),
            "--begin",
            "0",
            *_SUMO_OPTIONS,
        ]
        if scn.network.additional:
            args += ["--additional-files", ",".join(str(p) for p in scn.network.additional)]
        if not self.verbose:
            args += ["--no-warnings", "true"]
        return args + list(self.extra_sumo_args)

    def reset(self, seed: int | None = None) -> WorldState:
        """Start (or restart) the episode with ``seed`` (default: the scenario's) and return t = 1 step.

        Demand, the random ego route and SUMO's own randomness all derive from ``seed``, so the
        same seed gives identical world states. Raises SumoAlreadyRunningError while another
        world of this process is live, ScenarioError for a network or scenario SUMO cannot run.
        """
        seed = self.scenario.seed if seed is None else int(seed)
        self._reset_episode_state()
        self.event_log = []
        net = read_net(self.net_file)
        if self.scenario.ego.route:
            route = self.scenario.ego.route
            check_route(net, route, f"{self.scenario.name}: ego.route")
        else:
            route = random_route(
                net,
                float(self.scenario.ego.random_route_m or 500.0),
                np.random.default_rng([seed, 0xE60]),
                min_start_edge_m=self.scenario.ego.depart_pos_m + 15.0,
                dirs=self.scenario.ego.random_route_dirs,
            )
        routes = write_demand(self.scenario, self.net_file, seed, route)
        route_m = sum(net.getEdge(e).getLength() for e in route)
        args = self._sumo_args(seed, routes)
        _claim(self)  # only now: a failure above leaves libsumo and its ownership untouched
        self._junction_cache.clear()  # a reset may load another network
        try:
            if self._running:
                libsumo.load(args[1:])
            else:
                libsumo.start(args)
                self._running = True
        except libsumo.TraCIException as exc:
            self._abandon()
            # SUMO rejected its inputs (network, additional or demand file): a scenario problem.
            extra = ", ".join(str(p) for p in self.scenario.network.additional) or "none"
            raise ScenarioError(
                f"{self.scenario.name}: SUMO could not load the scenario ({exc}; SUMO's own message "
                f"is on stderr); check the network {self.net_file} and the additional files: {extra}"
            ) from None
        except BaseException:
            self._abandon()
            raise
        draws = np.random.default_rng([seed, 0xE7E])
        self._events = sorted(
            (ev.resolve(draws) for ev in self.scenario.events), key=lambda e: e.at_s
        )
        self._log(
            f"ego route: {len(route)} edges, {route_m:.0f} m, from {route[0]!r} to {route[-1]!r}"
        )
        dt = self.scenario.step_length_s
        for _ in range(max(1, round(5.0 / dt))):
            libsumo.simulationStep()
            self._time_s = float(libsumo.simulation.getTime())
            self._subscribe_departed()
            if EGO_ID in libsumo.vehicle.getIDList():
                break
        else:
            self._abandon()  # a half-started episode must not keep libsumo
            raise ScenarioError(
                f"{self.scenario.name}: the ego could not be inserted within 5 s at edge {route[0]!r} "
                f"pos {self.scenario.ego.depart_pos_m} m (blocked or too short an edge)"
            )
        self._ego_active = True
        tid = libsumo.vehicle.getTypeID(EGO_ID)
        self._ego_dims = (
            libsumo.vehicletype.getLength(tid),
            libsumo.vehicletype.getWidth(tid),
            libsumo.vehicletype.getHeight(tid),
        )
        self._read_ego()
        self._fire_due()
        self._last_state = self._state(())
        return self._last_state

    def _abandon(self) -> None:
        """After a failed start: close whatever libsumo holds and give up ownership."""
        with contextlib.suppress(Exception):
            if libsumo.simulation.isLoaded():
                libsumo.close()
        self._running = False
        _release(self)

    # --- stepping --------------------------------------------------------------------------------

    def step(
        self, accel_mps2: float | None = None, curvature_1pm: float | None = None
    ) -> WorldState:
        """Advance one step (see the module docstring for the meaning of the ego commands)."""
        self._check_live("step()")
        dt = self.scenario.step_length_s
        if self._ego_active:
            self._apply_ego_control(accel_mps2, curvature_1pm, dt)
        libsumo.simulationStep()
        self._time_s = float(libsumo.simulation.getTime())
        self._subscribe_departed()
        collisions: list[Collision] = []
        if self._ego_active:
            arrived = libsumo.simulation.getArrivedIDList()
            if arrived and (EGO_ID in arrived or EGO_ID not in libsumo.vehicle.getIDList()):
                self._ego_active = False
                self._ego_speed_mps = 0.0
            else:
                self._read_ego()
                collisions = self._sumo_collisions()
        self._fire_due()
        state = self._state(collisions)
        self._last_state = state
        return state

    def _apply_ego_control(self, accel: float | None, curv: float | None, dt: float) -> None:
        veh = libsumo.vehicle
        if curv is not None and not self._lat_control:
            self._lat_control = True
        if self._lat_control:
            a = 0.0 if accel is None else float(accel)
            kappa = 0.0 if curv is None else float(curv)
            v0 = self._ego_speed_mps
            v1 = max(0.0, v0 + a * dt)
            ds = 0.5 * (v0 + v1) * dt
            x, y, yaw = self._ego_pose
            dyaw = kappa * ds
            if abs(dyaw) < 1e-9:
                x, y = x + ds * math.cos(yaw), y + ds * math.sin(yaw)
            else:
                r = 1.0 / kappa
                x, y = (
                    x + r * (math.sin(yaw + dyaw) - math.sin(yaw)),
                    y - r * (math.cos(yaw + dyaw) - math.cos(yaw)),
                )
            yaw = (yaw + dyaw + math.pi) % (2 * math.pi) - math.pi
            self._ego_pose = (x, y, yaw)
            self._ego_accel_mps2 = (v1 - v0) / dt
            self._ego_speed_mps = v1
            fx, fy = self._front_from_rear(x, y, yaw)
            veh.setSpeedMode(EGO_ID, SPEED_MODE_NO_CHECKS)
            veh.setLaneChangeMode(EGO_ID, LANE_CHANGE_MODE_NONE)
            # keepRoute=2: the exact position, off the lane or the road if need be.
            veh.moveToXY(EGO_ID, "", -1, fx, fy, 90.0 - math.degrees(yaw), 2)
            veh.setSpeed(EGO_ID, v1)
        elif accel is not None:
            if not self._lon_control:
                self._lon_control = True
                veh.setSpeedMode(EGO_ID, SPEED_MODE_NO_CHECKS)
                veh.setLaneChangeMode(EGO_ID, LANE_CHANGE_MODE_NONE)
            veh.setSpeed(EGO_ID, max(0.0, self._ego_speed_mps + float(accel) * dt))
        elif self._lon_control:
            self._lon_control = False
            veh.setSpeed(EGO_ID, -1.0)  # -1: speed back to the car-following model
            veh.setSpeedMode(EGO_ID, SPEED_MODE_DEFAULT)
            veh.setLaneChangeMode(EGO_ID, LANE_CHANGE_MODE_DEFAULT)

    def _front_from_rear(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        d = EGO_REAR_AXLE_TO_CENTRE_M + self._ego_dims[0] / 2.0
        return x + d * math.cos(yaw), y + d * math.sin(yaw)

    def _read_ego(self) -> None:
        v = libsumo.vehicle
        if not self._lat_control:
            fx, fy, z = v.getPosition3D(EGO_ID)
            yaw = nav_deg_to_yaw_rad(v.getAngle(EGO_ID))
            d = EGO_REAR_AXLE_TO_CENTRE_M + self._ego_dims[0] / 2.0
            self._ego_pose = (fx - d * math.cos(yaw), fy - d * math.sin(yaw), yaw)
            self._ego_z_m = z
            self._ego_speed_mps = v.getSpeed(EGO_ID)
            self._ego_accel_mps2 = v.getAcceleration(EGO_ID)
        self._ego_lane = v.getLaneID(EGO_ID)
        if not self._ego_route:
            self._ego_route = tuple(v.getRoute(EGO_ID))

    def _subscribe_departed(self) -> None:
        for vid in libsumo.simulation.getDepartedIDList():
            if vid != EGO_ID:
                libsumo.vehicle.subscribe(
                    vid, [tc.VAR_POSITION3D, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_TYPE]
                )
            hook = self._on_insert.pop(vid, None)
            if hook is not None:
                self._log(f"{vid}: inserted")
                hook()

    def _type(self, tid: str) -> tuple[float, float, float, str]:
        info = self._type_info.get(tid)
        if info is None:
            vt = libsumo.vehicletype
            vclass = vt.getVehicleClass(tid)
            info = (
                vt.getLength(tid),
                vt.getWidth(tid),
                vt.getHeight(tid),
                CATEGORY_OF_VCLASS.get(vclass, "vehicle.car"),
            )
            self._type_info[tid] = info
        return info

    def _vehicles(self) -> tuple[VehicleBox, ...]:
        out = []
        P3, ANG, SPD, TYP = tc.VAR_POSITION3D, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_TYPE
        cos, sin, radians = math.cos, math.sin, math.radians
        types, colours = self._type_info, self._colour
        for vid, r in sorted(libsumo.vehicle.getAllSubscriptionResults().items()):
            tid = r[TYP]
            length, width, height, cat = types[tid] if tid in types else self._type(tid)
            p3 = r[P3]
            if len(p3) < 3 or p3[0] < -1e6:  # not on the network (e.g. teleporting): no 3-D position
                continue
            fx, fy, z = p3
            colour = colours.get(vid)
            if colour is None:
                colour = colours[vid] = vehicle_colour(vid, cat)
            yaw = radians(90.0 - r[ANG])
            c, s = cos(yaw), sin(yaw)
            spd = r[SPD]
            out.append(
                VehicleBox(
                    vid,
                    (fx - 0.5 * length * c, fy - 0.5 * length * s),
                    z,
                    yaw,
                    length,
                    width,
                    height,
                    (spd * c, spd * s),
                    cat,
                    colour,
                )
            )
        return tuple(out)

    def _pedestrians(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(every pedestrian, those on a crossing) as (P, 2) / (Q, 2) world positions.

        A crossing is an internal edge ``:<junction>_c<k>`` (SUMO's naming; walking areas are
        ``_w<k>``, sidewalks are normal edges)."""
        ids = sorted(libsumo.person.getIDList())
        if not ids:
            return np.zeros((0, 2)), np.zeros((0, 2))
        xy = np.array([libsumo.person.getPosition(p) for p in ids], dtype=np.float64)
        on = np.array([_is_crossing(libsumo.person.getRoadID(p)) for p in ids], dtype=bool)
        return xy, xy[on]

    def _ego_state(self) -> EgoState:
        x, y, yaw = self._ego_pose
        c, s = math.cos(yaw), math.sin(yaw)
        world_T_ego = np.array(
            [[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, self._ego_z_m], [0, 0, 0, 1]], dtype=np.float64
        )
        length, width, height = self._ego_dims
        return EgoState(
            world_T_ego,
            float(self._ego_speed_mps),
            float(self._ego_accel_mps2),
            length,
            width,
            self._ego_route,
            self._ego_lane if self._ego_active else "",
            height,
        )

    def _state(self, sumo_collisions: list[Collision]) -> WorldState:
        ego = self._ego_state()
        vehicles = self._vehicles()
        pedestrians, crossing = self._pedestrians()
        collisions: list[Collision] = []
        if self._ego_active:
            geometric = {c.other_id: c for c in self._geometric_collisions(ego, vehicles)}
            for c in sumo_collisions:
                g = geometric.pop(c.other_id, None)
                # Prefer the geometric classification (contact point); keep SUMO's otherwise.
                collisions.append(replace(g, source="sumo+geometry") if g is not None else c)
            collisions += geometric.values()
        return WorldState(
            self._time_s,
            ego,
            vehicles,
            self.static_map,
            pedestrians,
            tuple(collisions),
            self._ego_active,
            crossing,
        )

    def _sumo_collisions(self) -> list[Collision]:
        """SUMO's ego collisions; SUMO's "collider" (the follower) is taken as at fault."""
        out = []
        for col in libsumo.simulation.getCollisions():
            if EGO_ID not in (col.collider, col.victim):
                continue
            at_fault = col.collider == EGO_ID
            other = col.victim if at_fault else col.collider
            other_type = col.victimType if at_fault else col.colliderType
            out.append(
                Collision(
                    other,
                    at_fault,
                    "sumo",
                    float(col.colliderSpeed if at_fault else col.victimSpeed),
                    float(col.victimSpeed if at_fault else col.colliderSpeed),
                    self._type(other_type)[3],
                    "front" if at_fault else "rear",
                )
            )
        return out

    def _ego_in_one_lane(self) -> bool:
        """Whether the ego's footprint lies fully inside its current lane (for lateral fault)."""
        lane = self._ego_lane
        if not lane:
            return False
        lat = libsumo.vehicle.getLateralLanePosition(EGO_ID)
        half = libsumo.lane.getWidth(lane) / 2.0
        return abs(lat) + self._ego_dims[1] / 2.0 <= half + 1e-3

    def _geometric_collisions(
        self, ego: EgoState, vehicles: tuple[VehicleBox, ...]
    ) -> list[Collision]:
        """Footprint overlaps of the ego, classified with nuPlan's at-fault rule.

        Not at fault when the ego stands still (< 0.05 m/s) or is hit at its rear (it never
        reverses, so the follower closed the gap); at fault when the other vehicle stands still;
        otherwise by the contact point (centroid of the overlap) in the ego box: front -> at
        fault, lateral -> at fault iff the ego is not fully inside one lane.
        """
        if not vehicles:
            return []
        box = ego.box()
        ego_c = np.asarray(box.centre_xy_m)
        ego_corners = box.corners_xy()
        fwd = ego.world_T_ego[:2, 0]
        left = np.array([-fwd[1], fwd[0]])
        centres = np.array([v.centre_xy_m for v in vehicles])
        d2 = np.sum((centres - ego_c) ** 2, axis=1)
        near = np.nonzero(d2 < _COLLISION_RADIUS_M**2)[0]
        ego_r = math.hypot(box.length_m, box.width_m) / 2.0  # circumscribed circle of the footprint
        ego_nodes: frozenset[str] | None = None  # looked up on the first overlap only (a libsumo call)
        out = []
        for i in near:
            v = vehicles[i]
            # circumscribed circles apart (1 um margin): the footprints cannot touch, no SAT test
            if math.sqrt(d2[i]) > ego_r + math.hypot(v.length_m, v.width_m) / 2.0 + 1e-6:
                continue
            other = v.corners_xy()
            if not _obb_overlap(ego_corners, other):
                continue
            if ego.lane_id and ego_nodes is None:
                ego_nodes = self._road_junctions(libsumo.lane.getEdgeID(ego.lane_id))
            if ego_nodes is not None and not self._can_meet(ego_nodes, v.vid):
                continue  # a grade-separated crossing (bridge / underpass): the 2D boxes overlap
            overlap = _clip_convex(ego_corners, other)
            contact = overlap.mean(axis=0) if len(overlap) else 0.5 * (ego_c + centres[i])
            u = float((contact - ego_c) @ fwd) / (box.length_m / 2.0)
            w = float((contact - ego_c) @ left) / (box.width_m / 2.0)
            kind = "front" if u >= abs(w) else "rear" if -u >= abs(w) else "lateral"
            other_speed = float(np.hypot(*v.velocity_xy_mps))
            if ego.speed_mps < 0.05 or kind == "rear":
                # standing, or hit from behind (the ego only drives forward): the other's fault
                at_fault = False
            elif other_speed < 0.05:
                at_fault = True
            elif kind == "lateral":
                at_fault = not self._ego_in_one_lane()
            else:
                at_fault = kind == "front"
            out.append(
                Collision(v.vid, at_fault, "geometry", ego.speed_mps, other_speed, v.category, kind)
            )
        return out

    def _road_junctions(self, road_id: str) -> frozenset[str]:
        """The junctions a road touches: both ends of an edge, or its own junction when internal.

        SUMO networks carry no elevation for most OSM imports (the A10 interchange has none), so
        the footprints of a bridge and the road under it overlap in 2D. Two roads that share no
        junction never meet physically; contact between them is a grade separation, not a crash.
        """
        nodes = self._junction_cache.get(road_id)
        if nodes is None:
            nodes = frozenset((libsumo.edge.getFromJunction(road_id), libsumo.edge.getToJunction(road_id)))
            self._junction_cache[road_id] = nodes
        return nodes

    def _can_meet(self, ego_nodes: frozenset[str], vid: str) -> bool:
        """Whether vehicle ``vid``'s road touches one of the ego road's junctions (or is unknown)."""
        road = libsumo.vehicle.getRoadID(vid)
        return not road or bool(ego_nodes & self._road_junctions(road))

    # --- scripted events -----------------------------------------------------------------------------

    def _log(self, text: str) -> None:
        self.event_log.append(f"t={self._time_s:.2f}s {text}")

    def _after(self, delay_s: float, fn: Callable[[], None]) -> None:
        self._timer_seq += 1
        self._timers.append((self._time_s + delay_s, self._timer_seq, fn))

    def _fire_due(self) -> None:
        eps = 1e-6
        while self._events and self._events[0].at_s <= self._time_s + eps:
            ev = self._events.pop(0)
            if not self._ego_active:
                self._log(f"{ev.kind}: skipped, the ego has left the network")
                continue
            EVENT_HANDLERS[type(ev)](self, ev)
        due = sorted(t for t in self._timers if t[0] <= self._time_s + eps)
        self._timers = [t for t in self._timers if t[0] > self._time_s + eps]
        for _, _, fn in due:
            fn()
        if self._pollers:
            self._pollers = [poll for poll in self._pollers if not poll()]

    def _ego_lane_pos(self) -> tuple[str, int, float, int]:
        """(edge, lane index, lane position of the front bumper, route index) of the ego."""
        v = libsumo.vehicle
        lane = v.getLaneID(EGO_ID)
        if not lane or lane.startswith(":"):
            raise LookupError("the ego is not on a normal lane")
        return (
            v.getRoadID(EGO_ID),
            v.getLaneIndex(EGO_ID),
            v.getLanePosition(EGO_ID),
            v.getRouteIndex(EGO_ID),
        )

    def _place_ahead(self, ahead_m: float, lane_shift: int = 0) -> tuple[list[str], int, float]:
        """Route (remaining ego route from the target edge), lane index and position ``ahead_m`` in front of the ego."""
        edge, lane_idx, pos, ridx = self._ego_lane_pos()
        route = list(self._ego_route[ridx:]) if ridx >= 0 else [edge]
        target = pos + ahead_m
        for i, e in enumerate(route):
            length = libsumo.lane.getLength(f"{e}_0")
            if target <= length - 1.0 or i == len(route) - 1:
                n_lanes = libsumo.edge.getLaneNumber(e)
                idx = lane_idx + lane_shift
                allowed = libsumo.lane.getAllowed(f"{e}_{idx}") if 0 <= idx < n_lanes else ()
                if not 0 <= idx < n_lanes or (allowed and "passenger" not in allowed):
                    raise LookupError(f"edge {e!r} has no car lane {idx}")
                return route[i:], idx, min(target, length - 1.0)
            target -= length
        raise LookupError("ego route exhausted")

    def _spawn(
        self, route: list[str], lane: int, pos: float, speed: float, vtype: str, tag: str
    ) -> str:
        self._spawn_count += 1
        vid = f"{tag}{self._spawn_count}"
        speed = min(speed, libsumo.vehicletype.getMaxSpeed(vtype))  # SUMO refuses faster departures
        rid = f"r_{vid}"
        libsumo.route.add(rid, route)
        libsumo.vehicle.add(
            vid,
            rid,
            typeID=vtype,
            depart="now",
            departLane=str(lane),
            departPos=f"{pos:.2f}",
            departSpeed=f"{max(0.0, speed):.2f}",
        )
        self._after(_INSERT_TIMEOUT_S, lambda: self._cancel_if_pending(vid))
        return vid

    def _cancel_if_pending(self, vid: str) -> None:
        """Drop a scripted vehicle SUMO could not insert in time (a late event would mislead)."""
        if vid in self._on_insert:
            del self._on_insert[vid]
            with contextlib.suppress(libsumo.TraCIException):
                libsumo.vehicle.remove(vid)
            self._log(f"{vid}: not inserted within {_INSERT_TIMEOUT_S:.0f} s (blocked), cancelled")

    def _spawn_lead(self, ev: SpawnLead) -> None:
        try:
            route, lane, pos = self._place_ahead(
                ev.gap_m + libsumo.vehicletype.getLength(ev.vtype)
            )
        except LookupError as exc:
            self._log(f"spawn_lead: skipped ({exc})")
            return
        speed = self._ego_speed_mps if ev.speed_mps is None else ev.speed_mps
        vid = self._spawn(route, lane, pos, speed, ev.vtype, "lead")

        def hold_lane() -> None:
            libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_NONE)

        self._on_insert[vid] = hold_lane
        self._log(f"spawn_lead: {vid} on lane {route[0]}_{lane} at {pos:.1f} m")

    def _lead_brake(self, ev: LeadBrake) -> None:
        leader = libsumo.vehicle.getLeader(EGO_ID, ev.search_m)
        if not leader or not leader[0]:
            self._log("lead_brake: skipped, no leader within search_m")
            return
        vid = leader[0]
        to_speed = ev.to_speed_mps
        v0 = libsumo.vehicle.getSpeed(vid)
        duration = max((v0 - to_speed) / ev.decel_mps2, self.scenario.step_length_s)
        libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_SCRIPTED)
        libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_NONE)
        libsumo.vehicle.slowDown(vid, to_speed, duration)
        self._log(f"lead_brake: {vid} {v0:.1f} -> {to_speed:.1f} m/s at {ev.decel_mps2:.1f} m/s^2")

        def hold_speed() -> None:
            if vid in libsumo.vehicle.getIDList():
                libsumo.vehicle.setSpeed(vid, to_speed)

        def release() -> None:
            # back to normal driving, lane changes included (a leader that must change lanes
            # for its route would otherwise block its lane for good)
            if vid in libsumo.vehicle.getIDList():
                libsumo.vehicle.setSpeed(vid, -1.0)
                libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_DEFAULT)
                libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_DEFAULT)

        self._after(duration, hold_speed)
        if ev.hold_s is not None:
            self._after(duration + ev.hold_s, release)

    def _cut_in(self, ev: CutIn) -> None:
        """A vehicle in the neighbouring lane ahead of the ego changes into the ego's lane.

        The nearest existing neighbour ahead within ``max(3 * gap_m, 60 m)`` is used, preferably
        one that ends up between the ego and its leader (dense traffic always has one); otherwise
        a vehicle is spawned ``gap_m`` ahead in that lane (subject to SUMO's insertion checks).
        """
        shift = 1 if ev.side == "left" else -1
        speed = max(0.0, self._ego_speed_mps + ev.speed_delta_mps)
        duration = ev.duration_s
        try:
            _, ego_lane, _, _ = self._ego_lane_pos()
        except LookupError as exc:
            self._log(f"cut_in: skipped ({exc})")
            return
        veh = libsumo.vehicle
        leaders = veh.getLeftLeaders(EGO_ID) if shift > 0 else veh.getRightLeaders(EGO_ID)
        limit = max(3.0 * ev.gap_m, 60.0)
        near = sorted((d, v) for v, d in leaders if 0.0 <= d <= limit)
        leader = veh.getLeader(EGO_ID, limit)
        if leader and leader[0]:
            # Prefer a neighbour that ends up between the ego and its current leader.
            between = [(d, v) for d, v in near if d < leader[1]]
            near = between or near

        def release(vid: str) -> None:
            if vid in veh.getIDList():
                veh.setSpeed(vid, -1.0)
                veh.setLaneChangeMode(vid, LANE_CHANGE_MODE_DEFAULT)

        def cut(vid: str) -> None:
            veh.setLaneChangeMode(vid, LANE_CHANGE_MODE_NONE)
            veh.setSpeed(vid, speed)
            veh.changeLane(vid, ego_lane, duration)
            self._after(duration + 3.0, lambda: release(vid))

        if near:
            vid = near[0][1]
            cut(vid)
            self._log(f"cut_in: {vid} ({near[0][0]:.1f} m ahead) into lane {ego_lane}")
            return
        try:
            route, lane, pos = self._place_ahead(
                ev.gap_m + libsumo.vehicletype.getLength(ev.vtype), shift
            )
        except LookupError as exc:
            self._log(f"cut_in: skipped ({exc})")
            return
        vid = self._spawn(route, lane, pos, speed, ev.vtype, "cutin")

        def cut_if_ahead() -> None:
            # SUMO may insert it a little later, when the ego has closed up: a vehicle that is
            # no longer ahead would swerve into the ego's side, which is no cut-in
            x, y, yaw = self._ego_pose
            fx, fy = self._front_from_rear(x, y, yaw)
            vx, vy = veh.getPosition(vid)  # its front bumper
            gap = (vx - fx) * math.cos(yaw) + (vy - fy) * math.sin(yaw)
            gap -= libsumo.vehicletype.getLength(ev.vtype)
            if gap < 0.5 * ev.gap_m:
                self._log(f"cut_in: {vid} only {gap:.1f} m ahead at insertion, no cut")
                return
            cut(vid)

        self._on_insert[vid] = cut_if_ahead
        self._log(
            f"cut_in: spawned {vid} in lane {lane} at {pos:.1f} m to cut into lane {ego_lane}"
        )

    def _stopped_vehicle(self, ev: StoppedVehicle) -> None:
        if ev.edge is not None:
            route, lane, pos = [ev.edge], ev.lane, ev.pos_m
        else:
            try:
                route, lane, pos = self._place_ahead(ev.ahead_of_ego_m)
            except LookupError as exc:
                self._log(f"stopped_vehicle: skipped ({exc})")
                return
            route = route[:1] if ev.hold_s is None else route
        vid = self._spawn(route, lane, pos, 0.0, ev.vtype, "stopped")

        def stay() -> None:
            libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_SCRIPTED)
            libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_NONE)
            libsumo.vehicle.setSpeed(vid, 0.0)
            if ev.hold_s is not None:
                self._pollers.append(self._release_when_ego_waited(vid, ev.hold_s, ev.release_gap_m))

        self._on_insert[vid] = stay
        self._log(f"stopped_vehicle: {vid} on lane {route[0]}_{lane} at {pos:.1f} m")

    def _release_when_ego_waited(self, vid: str, hold_s: float, gap_m: float) -> Callable[[], bool]:
        """A poller: ``vid`` drives off once the ego has been within ``gap_m`` behind it for ``hold_s``."""
        since: list[float] = []

        def poll() -> bool:
            if vid not in libsumo.vehicle.getIDList():
                return True
            if not since:
                if self._ego_active and self._ego_waits_behind(vid, gap_m):
                    since.append(self._time_s)
                return False
            if self._time_s - since[0] < hold_s - 1e-6:
                return False
            libsumo.vehicle.setSpeed(vid, -1.0)
            libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_DEFAULT)
            libsumo.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_DEFAULT)
            self._log(f"stopped_vehicle: {vid} drives off after the ego waited {hold_s:.1f} s")
            return True

        return poll

    def _ego_waits_behind(self, vid: str, gap_m: float) -> bool:
        """The ego stands (< 1 m/s) right behind ``vid`` (its leader within ``gap_m``) or within
        ``gap_m`` of it (queued behind other vehicles that wait for it too)."""
        if self._ego_speed_mps > 1.0:
            return False
        leader = libsumo.vehicle.getLeader(EGO_ID, gap_m)
        if leader and leader[0] == vid:
            return True
        x, y = libsumo.vehicle.getPosition(vid)
        ex, ey = self._front_from_rear(*self._ego_pose)
        return math.hypot(x - ex, y - ey) < gap_m

    def _cut_out(self, ev: CutOut) -> None:
        """The ego's leader holds its speed and swerves out once close to the vehicle ahead of it."""
        veh = libsumo.vehicle
        leader = veh.getLeader(EGO_ID, ev.search_m)
        if not leader or not leader[0]:
            self._log("cut_out: skipped, no leader within search_m")
            return
        vid = leader[0]
        speed = veh.getSpeed(vid)
        veh.setSpeedMode(vid, SPEED_MODE_SCRIPTED)
        veh.setLaneChangeMode(vid, LANE_CHANGE_MODE_NONE)
        veh.setSpeed(vid, speed)
        t_end = self._time_s + ev.timeout_s
        shift = 1 if ev.side == "left" else -1
        self._log(f"cut_out: {vid} armed at {speed:.1f} m/s, trigger gap {ev.trigger_gap_m:.1f} m")

        def release() -> None:
            if vid in veh.getIDList():
                veh.setSpeed(vid, -1.0)
                veh.setSpeedMode(vid, SPEED_MODE_DEFAULT)
                veh.setLaneChangeMode(vid, LANE_CHANGE_MODE_DEFAULT)

        def poll() -> bool:
            if vid not in veh.getIDList():
                return True
            ahead = veh.getLeader(vid, ev.trigger_gap_m)
            if not (ahead and ahead[0]):
                if self._time_s < t_end:
                    return False
                self._log(f"cut_out: {vid} found nothing within {ev.trigger_gap_m:.1f} m, released")
                release()
                return True
            lane = veh.getLaneIndex(vid) + shift
            road = veh.getRoadID(vid)
            if road.startswith(":") or not 0 <= lane < libsumo.edge.getLaneNumber(road):
                self._log(f"cut_out: {vid} has no lane {lane} on {road!r}, released")
                release()
                return True
            veh.changeLane(vid, lane, ev.duration_s)
            self._log(f"cut_out: {vid} swerves to lane {lane}, {ahead[1]:.1f} m behind {ahead[0]}")
            self._after(ev.duration_s + 2.0, release)
            return True

        self._pollers.append(poll)

    def _spawn_vehicle(self, ev: SpawnVehicle) -> None:
        route = [ev.edge]
        if ev.to_edge is not None and ev.to_edge != ev.edge:
            found = libsumo.simulation.findRoute(ev.edge, ev.to_edge, vType=ev.vtype)
            if not found.edges:
                self._log(f"spawn_vehicle: skipped, no route from {ev.edge!r} to {ev.to_edge!r}")
                return
            route = list(found.edges)
        length = libsumo.lane.getLength(f"{ev.edge}_{ev.lane}")
        vid = self._spawn(route, ev.lane, min(ev.pos_m, length - 1.0), ev.speed_mps, ev.vtype, "veh")
        self._on_insert[vid] = lambda: None  # registered, so a blocked insertion is cancelled
        self._log(f"spawn_vehicle: {vid} on lane {ev.edge}_{ev.lane} at {ev.pos_m:.1f} m, {ev.speed_mps:.1f} m/s")


#: What each scripted event type does in the SUMO world (one handler per scenarios.events kind).
EVENT_HANDLERS: dict[type[EventSpec], Callable[[SumoWorld, Any], None]] = {
    SpawnLead: SumoWorld._spawn_lead,
    LeadBrake: SumoWorld._lead_brake,
    CutIn: SumoWorld._cut_in,
    StoppedVehicle: SumoWorld._stopped_vehicle,
    CutOut: SumoWorld._cut_out,
    SpawnVehicle: SumoWorld._spawn_vehicle,
}


def run_scenario(
    scenario: Scenario | str | Path, seed: int | None = None, steps: int | None = None
) -> list[WorldState]:
    """Convenience: run a scenario with SUMO driving the ego and return every WorldState."""
    with SumoWorld(scenario) as world:
        states = [world.reset(seed)]
        n = (
            steps
            if steps is not None
            else round(world.scenario.duration_s / world.scenario.step_length_s)
        )
        for _ in range(n):
            if world.done:
                break
            states.append(world.step())
        return states
