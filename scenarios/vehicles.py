"""The vehicles of a scenario: the ego's id and body, and the background vehicle types.

Why here: the SUMO demand file (``scenarios.demand``), the scenario schema (``vehicle_mix``, event
``type``) and the world state, sensors, GT and planner (``sim``) must agree on these values, and
``scenarios`` is the lowest layer that all of them import (``sim.world.state`` re-exports the
ego's names for the ``sim`` side). The ego's body is nuScenes' data-collection car, a Renault Zoe
(see ``bevcontract/nuscenes_rig.json``, ``vehicle``).
"""

from __future__ import annotations

#: SUMO vehicle id of the ego (also the ``vid`` of the ego's VehicleBox).
EGO_ID: str = "ego"
#: Body length of the ego (bumper to bumper).
EGO_LENGTH_M: float = 4.084
#: Body width of the ego without mirrors.
EGO_WIDTH_M: float = 1.73
#: Box height of the ego.
EGO_HEIGHT_M: float = 1.56
#: Distance between the axles (the kinematic bicycle of the closed loop).
EGO_WHEELBASE_M: float = 2.588
#: Distance from the ego's rear axle (the ego-frame origin) forward to its box centre. BEVCar's
#: public code uses +1.0 m for the Renault Zoe; every producer converts with this one constant.
EGO_REAR_AXLE_TO_CENTRE_M: float = 1.0

#: SUMO vType parameters: (vClass, length_m, width_m, height_m, max_speed_mps, accel_mps2,
#: decel_mps2).
VType = tuple[str, float, float, float, float, float, float]
#: The ego's SUMO vType.
EGO_VTYPE: VType = ("passenger", EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M, 50.0, 3.0, 6.0)
#: Background vehicle types by the id a scenario uses (``demand.vehicle_mix``, event ``type``).
#: Extents follow typical European vehicles (nuScenes car ~4.6 x 1.9 m).
VTYPES: dict[str, VType] = {
    "car": ("passenger", 4.6, 1.85, 1.5, 50.0, 2.6, 4.5),
    "van": ("delivery", 5.6, 2.05, 2.3, 38.0, 2.0, 4.0),
    "truck": ("truck", 9.5, 2.5, 3.4, 25.0, 1.3, 4.0),
    "bus": ("bus", 12.0, 2.55, 3.2, 25.0, 1.2, 4.0),
    "motorcycle": ("motorcycle", 2.2, 0.9, 1.5, 45.0, 4.0, 7.0),
    "bicycle": ("bicycle", 1.75, 0.65, 1.7, 6.0, 1.2, 3.0),
}
#: Vehicle type ids a scenario may name.
VEHICLE_TYPES: tuple[str, ...] = tuple(VTYPES)
