"""Driving scenarios for the SUMO world: network, traffic demand, ego route and scripted events.

A scenario is a small YAML file in this folder (see ``urban_grid.yaml`` for every key). Networks
are either a ready ``.net.xml`` (``network.file``), plain XML sources built with netconvert
(``network.plain``) or netgenerate options (``network.netgenerate``); built networks are cached
under the user cache dir keyed by a hash of their sources (see :mod:`scenarios.build`).

Public API::

    list_scenarios() -> list[str]
    load_scenario(name_or_path) -> Scenario
    scenario_from_net(path, ...) -> Scenario
    load_suite(name_or_path="default") -> list[Scenario]
    suite_seeds(name_or_path="default") -> list[int]

Scripted events are typed (:mod:`scenarios.events`: ``SpawnLead``, ``LeadBrake``, ``CutIn``,
``StoppedVehicle``, ``CutOut``, ``SpawnVehicle``, all :class:`EventSpec`); the ego's id and body are in :mod:`scenarios.vehicles`.
Module order (no cycles): vehicles -> events -> build (network, routes) -> spec (schema, loading)
-> demand (the per-episode routes file).
"""

from __future__ import annotations

from scenarios.events import (
    EVENT_TYPES,
    CutIn,
    CutOut,
    LeadBrake,
    SpawnLead,
    SpawnVehicle,
    StoppedVehicle,
)
from scenarios.spec import (
    HELD_OUT_SUMO_NETS,
    SCENARIO_DIR,
    SUITE_DIR,
    DemandSpec,
    EgoSpec,
    EventSpec,
    FlowSpec,
    NetworkSpec,
    Scenario,
    ScenarioError,
    list_scenarios,
    list_suites,
    load_scenario,
    load_suite,
    scenario_from_net,
    suite_seeds,
)

from scenarios import procedural  # noqa: E402,F401  registers the procedural:KIND:SEED names

__all__ = [
    "EVENT_TYPES",
    "HELD_OUT_SUMO_NETS",
    "SCENARIO_DIR",
    "SUITE_DIR",
    "CutIn",
    "CutOut",
    "DemandSpec",
    "EgoSpec",
    "EventSpec",
    "FlowSpec",
    "LeadBrake",
    "NetworkSpec",
    "Scenario",
    "ScenarioError",
    "SpawnLead",
    "SpawnVehicle",
    "StoppedVehicle",
    "list_scenarios",
    "list_suites",
    "load_scenario",
    "load_suite",
    "scenario_from_net",
    "suite_seeds",
]
