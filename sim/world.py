"""World-state snapshot: what the simulator backends (SUMO, highway-env) hand to sensors and GT.

Everything is in the **world** frame of the backend (SUMO network coordinates: x east, y north,
z up, metres), headings in the math convention (radians, counter-clockwise from +x), speeds in m/s.
Sensors, the GT rasteriser and the planner receive these values, never the simulator itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class VehicleBox:
    """One vehicle as an oriented 3-D box standing on the ground.

    Attributes:
        vid: backend id of the vehicle.
        centre_xy_m: (2,) box centre (not SUMO's front bumper) in world metres.
        z_m: ground height under the box (the box spans z_m .. z_m + height_m).
        heading_rad: math-convention heading of the box's forward axis.
        length_m, width_m, height_m: box extents.
        velocity_xy_mps: (2,) world-frame velocity.
        category: nuScenes-style category, e.g. "vehicle.car", "vehicle.truck", "vehicle.bus.rigid",
            "vehicle.motorcycle", "vehicle.bicycle".
        colour_rgb: (3,) uint8 body colour used by the camera renderer.
    """

    vid: str
    centre_xy_m: tuple[float, float]
    z_m: float
    heading_rad: float
    length_m: float
    width_m: float
    height_m: float
    velocity_xy_mps: tuple[float, float]
    category: str = "vehicle.car"
    colour_rgb: tuple[int, int, int] = (160, 160, 160)

    def corners_xy(self) -> NDArray[np.float64]:
        """(4, 2) footprint corners in world metres: front-left, front-right, rear-right, rear-left."""
        c, s = np.cos(self.heading_rad), np.sin(self.heading_rad)
        fwd = np.array([c, s]) * self.length_m / 2
        left = np.array([-s, c]) * self.width_m / 2
        ctr = np.asarray(self.centre_xy_m)
        return np.stack([ctr + fwd + left, ctr + fwd - left, ctr - fwd - left, ctr - fwd + left])


@dataclass(frozen=True)
class StaticMap:
    """Network geometry mapped to BEVCar's seven map classes, in world metres.

    Polygons are (K, 2) float64 arrays (closed implicitly); lines are (K, 2) polylines.

    Attributes:
        drivable_area: lane and junction polygons.
        carpark_area: parking-area polygons.
        ped_crossing: pedestrian-crossing polygons.
        walkway: sidewalk and walking-area polygons.
        stop_line: thin polygons at lane ends before junctions.
        road_divider: polylines between opposite-direction lanes.
        lane_divider: polylines between same-direction lanes.
        bounds_xy_m: (xmin, ymin, xmax, ymax) of the network.
    """

    drivable_area: tuple[NDArray[np.float64], ...] = ()
    carpark_area: tuple[NDArray[np.float64], ...] = ()
    ped_crossing: tuple[NDArray[np.float64], ...] = ()
    walkway: tuple[NDArray[np.float64], ...] = ()
    stop_line: tuple[NDArray[np.float64], ...] = ()
    road_divider: tuple[NDArray[np.float64], ...] = ()
    lane_divider: tuple[NDArray[np.float64], ...] = ()
    bounds_xy_m: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle: pose of its rear-axle origin (nuScenes ego frame) in the world.

    Attributes:
        world_T_ego: (4, 4) ego (x forward, y left, z up; origin at the rear axle) to world.
        speed_mps: forward speed.
        accel_mps2: longitudinal acceleration.
        length_m, width_m: footprint of the ego (Renault Zoe: 4.084 x 1.73 m).
        route_edges: the ego's route as backend edge ids.
    """

    world_T_ego: NDArray[np.float64]
    speed_mps: float
    accel_mps2: float = 0.0
    length_m: float = 4.084
    width_m: float = 1.73
    route_edges: tuple[str, ...] = ()


@dataclass(frozen=True)
class WorldState:
    """Everything sensors and GT need at one simulation step.

    Attributes:
        time_s: simulation time.
        ego: the ego vehicle.
        vehicles: every other vehicle (the ego excluded).
        static_map: the (cached) map geometry.
        pedestrians: optional (P, 2) world positions, for renderers that draw them.
    """

    time_s: float
    ego: EgoState
    vehicles: tuple[VehicleBox, ...]
    static_map: StaticMap
    pedestrians: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
