"""A small, deterministic example world and frame (no SUMO needed).

Why: other packages (corruptions, perception, reports) need a realistic default input for tests
and examples that does not depend on the simulator backend being installed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from bevcontract import SensorFrame, make_rigid
from sim.sensors.rig import SensorRig, SensorRigConfig
from sim.world.state import EgoState, StaticMap, VehicleBox, WorldState

#: Heading of the demo road in the world (deliberately not axis-aligned, to exercise transforms).
DEMO_ROAD_HEADING_RAD: float = 0.3
#: World position of the demo road's origin (s = 0, t = 0).
DEMO_ROAD_ORIGIN_XY_M: tuple[float, float] = (120.0, 80.0)


def demo_road_to_world(
    s_m: NDArray[np.float64] | float, t_m: NDArray[np.float64] | float
) -> NDArray[np.float64]:
    """Road coordinates (s along the road, t to its left) -> world (x, y), shape (..., 2)."""
    c, sn = np.cos(DEMO_ROAD_HEADING_RAD), np.sin(DEMO_ROAD_HEADING_RAD)
    s, t = np.asarray(s_m, dtype=np.float64), np.asarray(t_m, dtype=np.float64)
    x = DEMO_ROAD_ORIGIN_XY_M[0] + c * s - sn * t
    y = DEMO_ROAD_ORIGIN_XY_M[1] + sn * s + c * t
    return np.stack([x, y], axis=-1)


def _rect(s0: float, s1: float, t0: float, t1: float) -> NDArray[np.float64]:
    """A road-aligned rectangle as a (4, 2) world polygon."""
    return demo_road_to_world(np.array([s0, s1, s1, s0]), np.array([t0, t0, t1, t1]))


def _line(s0: float, s1: float, t: float) -> NDArray[np.float64]:
    """A road-aligned polyline at lateral offset ``t`` (sampled every 10 m)."""
    s = np.linspace(s0, s1, int((s1 - s0) / 10) + 1)
    return demo_road_to_world(s, np.full_like(s, t))


def demo_map() -> StaticMap:
    """A straight four-lane road (3.5 m lanes, right-hand traffic) with walkways, a zebra crossing
    30 m ahead of the ego, a stop line and a car park."""
    L = 200.0
    corners = np.concatenate([_rect(-L, L, -12, 32)])
    return StaticMap(
        drivable_area=(_rect(-L, L, -7.0, 7.0),),
        carpark_area=(_rect(-45.0, -10.0, 10.0, 30.0),),
        ped_crossing=(_rect(28.0, 32.0, -7.0, 7.0),),
        walkway=(_rect(-L, L, 7.0, 10.0), _rect(-L, L, -10.0, -7.0)),
        stop_line=(_rect(26.6, 27.0, -7.0, 0.0),),
        road_divider=(_line(-L, L, 0.0),),
        lane_divider=(_line(-L, L, 3.5), _line(-L, L, -3.5)),
        bounds_xy_m=(
            float(corners[:, 0].min()),
            float(corners[:, 1].min()),
            float(corners[:, 0].max()),
            float(corners[:, 1].max()),
        ),
    )


def _vehicle(
    vid: str,
    s: float,
    t: float,
    forward: bool,
    speed_mps: float,
    dims: tuple[float, float, float],
    category: str,
    colour: tuple[int, int, int],
) -> VehicleBox:
    """A vehicle on the demo road, driving along (+s) or against (-s) the road direction."""
    heading = DEMO_ROAD_HEADING_RAD + (0.0 if forward else np.pi)
    xy = demo_road_to_world(s, t)
    v = speed_mps * np.array([np.cos(heading), np.sin(heading)])
    return VehicleBox(
        vid,
        (float(xy[0]), float(xy[1])),
        0.0,
        float(heading),
        dims[0],
        dims[1],
        dims[2],
        (float(v[0]), float(v[1])),
        category,
        colour,
    )


def demo_world(time_s: float = 10.0) -> WorldState:
    """The hand-built demo scene: ego in the inner right lane at 8 m/s, eight other road users."""
    car = (4.5, 1.85, 1.5)
    vehicles = (
        _vehicle("lead", 15.0, -1.75, True, 7.5, car, "vehicle.car", (170, 30, 30)),
        _vehicle(
            "truck", 26.0, -5.25, True, 8.5, (9.0, 2.5, 3.4), "vehicle.truck", (210, 210, 205)
        ),
        _vehicle("oncoming", 40.0, 1.75, False, 10.0, car, "vehicle.car", (30, 60, 150)),
        _vehicle(
            "follower", -12.0, -1.75, True, 8.0, (4.2, 1.8, 1.55), "vehicle.car", (40, 40, 44)
        ),
        _vehicle(
            "moto", 7.0, -5.25, True, 9.0, (2.1, 0.8, 1.5), "vehicle.motorcycle", (200, 160, 20)
        ),
        _vehicle(
            "bus", -30.0, 5.25, False, 9.0, (11.5, 2.6, 3.2), "vehicle.bus.rigid", (220, 120, 30)
        ),
        _vehicle("parked1", -20.0, 14.0, True, 0.0, car, "vehicle.car", (120, 160, 130)),
        _vehicle(
            "parked2", -28.0, 14.0, False, 0.0, (4.8, 1.9, 1.8), "vehicle.car", (235, 235, 235)
        ),
    )
    ego_xy = demo_road_to_world(0.0, -1.75)
    c, s = np.cos(DEMO_ROAD_HEADING_RAD), np.sin(DEMO_ROAD_HEADING_RAD)
    world_T_ego = make_rigid(
        np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [ego_xy[0], ego_xy[1], 0.0]
    )
    pedestrians = np.stack([demo_road_to_world(20.0, 8.5), demo_road_to_world(30.5, 3.0)])
    return WorldState(
        time_s=time_s,
        ego=EgoState(world_T_ego=world_T_ego, speed_mps=8.0),
        vehicles=vehicles,
        static_map=demo_map(),
        pedestrians=pedestrians,
    )


def demo_frame(width: int = 224, height: int = 112, seed: int = 0) -> SensorFrame:
    """A small deterministic SensorFrame of :func:`demo_world` (default 112 x 224 images)."""
    rig = SensorRig(SensorRigConfig(width=width, height=height))
    return rig.render(demo_world(), frame_id=f"demo-{seed}", rng=np.random.default_rng(seed))


def advance_world(world: WorldState, dt_s: float) -> WorldState:
    """The world ``dt_s`` later at constant velocities (ego along its x axis), no map change.

    Why: lets the demo world move (CLIs, sweeps tests) without a simulator backend.
    """
    T = np.asarray(world.ego.world_T_ego, dtype=np.float64).copy()
    T[:2, 3] += dt_s * world.ego.speed_mps * T[:2, 0]
    vehicles = tuple(
        replace(
            v,
            centre_xy_m=(
                v.centre_xy_m[0] + dt_s * v.velocity_xy_mps[0],
                v.centre_xy_m[1] + dt_s * v.velocity_xy_mps[1],
            ),
        )
        for v in world.vehicles
    )
    return replace(
        world, time_s=world.time_s + dt_s, ego=replace(world.ego, world_T_ego=T), vehicles=vehicles
    )


def demo_sequence(
    n: int, width: int = 224, height: int = 112, seed: int = 0, dt_s: float = 0.1
) -> list[SensorFrame]:
    """``n`` consecutive frames of the demo world, ``dt_s`` apart, oldest first (the last one is
    ``demo_frame``'s scene ``(n - 1) * dt_s`` later). For consumers that need a frame history
    (e.g. temporal corruptions)."""
    if n < 1:
        raise ValueError(f"demo_sequence needs n >= 1 frames, got {n}")
    rig = SensorRig(SensorRigConfig(width=width, height=height))
    w0 = demo_world()
    return [
        rig.render(
            advance_world(w0, k * dt_s), f"demo-{seed}-{k:03d}", np.random.default_rng([seed, k])
        )
        for k in range(n)
    ]
