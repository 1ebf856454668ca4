"""World-state snapshot: what the simulator backends (SUMO, highway-env) hand to sensors and GT.

Everything is in the **world** frame of the backend (SUMO network coordinates: x east, y north,
z up, metres), headings in the math convention (radians, counter-clockwise from +x), speeds in m/s.
Sensors, the GT rasteriser and the planner receive these values, never the simulator itself.

The ego's id and body constants (``EGO_ID``, ``EGO_LENGTH_M``, ``EGO_WIDTH_M``, ``EGO_HEIGHT_M``,
``EGO_WHEELBASE_M``, ``EGO_REAR_AXLE_TO_CENTRE_M``) are defined once in :mod:`scenarios.vehicles`
(the SUMO demand file needs them too) and re-exported here for the ``sim`` side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bevcontract.values import ArrayFieldsEq
from scenarios.vehicles import (
    EGO_HEIGHT_M,
    EGO_ID,
    EGO_LENGTH_M,
    EGO_REAR_AXLE_TO_CENTRE_M,
    EGO_WHEELBASE_M,
    EGO_WIDTH_M,
)

__all__ = [
    "EGO_HEIGHT_M",
    "EGO_ID",
    "EGO_LENGTH_M",
    "EGO_REAR_AXLE_TO_CENTRE_M",
    "EGO_WHEELBASE_M",
    "EGO_WIDTH_M",
    "Collision",
    "EgoState",
    "StaticMap",
    "VehicleBox",
    "WorldState",
]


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


@dataclass(frozen=True, eq=False)
class StaticMap(ArrayFieldsEq):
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
class Collision:
    """A contact of the ego with another vehicle during one step (closed-loop metrics).

    Attributes:
        other_id: backend id of the other vehicle.
        ego_at_fault: nuPlan's rule on the footprint overlap: not at fault while the ego stands
            still; at fault against a stopped vehicle, for a front contact, or for a lateral one
            when the ego is not fully inside one lane; not at fault for a rear contact. (Only
            SUMO's own report available: at fault when the ego is SUMO's "collider".)
        source: "sumo" (SUMO's own check only), "geometry" (the backend's footprint overlap
            test only; SUMO does not check an ego moved off its lane) or "sumo+geometry".
        ego_speed_mps, other_speed_mps: speeds at the moment of contact.
        other_category: nuScenes-style category of the other vehicle.
        kind: where the ego was hit: "front", "rear" or "lateral" (contact point in the ego box).
    """

    other_id: str
    ego_at_fault: bool
    source: str
    ego_speed_mps: float = 0.0
    other_speed_mps: float = 0.0
    other_category: str = "vehicle.car"
    kind: str = ""


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle: pose of its rear-axle origin (nuScenes ego frame) in the world.

    Attributes:
        world_T_ego: (4, 4) ego (x forward, y left, z up; origin at the rear axle) to world.
        speed_mps: forward speed.
        accel_mps2: longitudinal acceleration.
        length_m, width_m: footprint of the ego (default: the Renault Zoe, EGO_LENGTH_M x
            EGO_WIDTH_M).
        route_edges: the ego's route as backend edge ids.
        lane_id: backend lane the ego is on ("" when off-road or unknown).
        height_m: box height of the ego.
    """

    world_T_ego: NDArray[np.float64]
    speed_mps: float
    accel_mps2: float = 0.0
    length_m: float = EGO_LENGTH_M
    width_m: float = EGO_WIDTH_M
    route_edges: tuple[str, ...] = ()
    lane_id: str = ""
    height_m: float = EGO_HEIGHT_M

    def centre_xy_m(self) -> NDArray[np.float64]:
        """(2,) world position of the box centre, EGO_REAR_AXLE_TO_CENTRE_M ahead of the rear axle."""
        return self.world_T_ego[:2, 3] + self.world_T_ego[:2, 0] * EGO_REAR_AXLE_TO_CENTRE_M

    def box(self) -> VehicleBox:
        """The ego as a VehicleBox (centre, heading, extents) in world coordinates."""
        fwd = self.world_T_ego[:2, 0]
        heading = float(np.arctan2(fwd[1], fwd[0]))
        c = self.centre_xy_m()
        v = fwd * self.speed_mps
        centre = (float(c[0]), float(c[1]))
        velocity = (float(v[0]), float(v[1]))
        z = float(self.world_T_ego[2, 3])
        return VehicleBox(
            EGO_ID, centre, z, heading, self.length_m, self.width_m, self.height_m, velocity
        )


@dataclass(frozen=True, eq=False)
class WorldState(ArrayFieldsEq):
    """Everything sensors and GT need at one simulation step.

    Attributes:
        time_s: simulation time.
        ego: the ego vehicle.
        vehicles: every other vehicle (the ego excluded).
        static_map: the (cached) map geometry.
        pedestrians: optional (P, 2) world positions, for renderers that draw them.
        collisions: ego collisions registered in this step (empty when none).
        ego_active: False once the ego has left the simulation (route finished); the ego pose
            then stays at its last value.
        pedestrians_on_crossings: (Q, 2) world positions of the pedestrians walking on a
            crossing (a subset of ``pedestrians``): the planner's privileged pedestrian input,
            since BEVCar does not segment pedestrians.
    """

    time_s: float
    ego: EgoState
    vehicles: tuple[VehicleBox, ...]
    static_map: StaticMap
    pedestrians: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    collisions: tuple[Collision, ...] = ()
    ego_active: bool = True
    pedestrians_on_crossings: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
