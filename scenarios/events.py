"""Scripted events: one typed dataclass per kind, holding its parameters and their defaults.

Why: the schema (which keys a kind takes, their types, ranges and defaults) lives in one place,
is checked when a scenario file is loaded (a typo lists the allowed keys) and again when an
event is built in code, so the simulator receives complete, valid values and never guesses a
default. The SUMO world dispatches on the event's type (``sim.world.sumo``).

YAML form: ``{kind: <kind>, at_s: <time>, <param>: <value>, ...}``; see :data:`EVENT_TYPES`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from bevcar.contract.errors import ScenarioError
from scenarios.vehicles import VEHICLE_TYPES


def _param(
    default: Any,
    kind: type,
    *,
    lo: float | None = None,
    choices: tuple[str, ...] = (),
    key: str | None = None,
) -> Any:
    """A dataclass field with its YAML schema: value type, lower bound, allowed values, YAML key."""
    return field(default=default, metadata={"kind": kind, "lo": lo, "choices": choices, "key": key})


def _yaml_key(f: dataclasses.Field[Any]) -> str:
    return f.metadata.get("key") or f.name


@dataclass(frozen=True)
class EventSpec:
    """A scripted event fired once when simulation time reaches ``at_s`` (base of every kind)."""

    at_s: float = _param(dataclasses.MISSING, float, lo=0.0)
    #: The YAML ``kind`` of the event.
    kind: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_param(f, getattr(self, f.name), self.kind))

    @classmethod
    def yaml_keys(cls) -> tuple[str, ...]:
        """The keys this kind accepts in a scenario file besides ``kind`` (``at_s`` first)."""
        return tuple(_yaml_key(f) for f in dataclasses.fields(cls))


@dataclass(frozen=True)
class SpawnLead(EventSpec):
    """Spawn a vehicle ``gap_m`` ahead of the ego in its lane (it keeps that lane).

    ``speed_mps`` None: the ego's speed at the event.
    """

    gap_m: float = _param(30.0, float, lo=0.0)
    speed_mps: float | None = _param(None, float, lo=0.0)
    vtype: str = _param("car", str, choices=VEHICLE_TYPES, key="type")
    kind: ClassVar[str] = "spawn_lead"


@dataclass(frozen=True)
class LeadBrake(EventSpec):
    """The ego's current leader (within ``search_m``) brakes to ``to_speed_mps``, safety checks off.

    It holds that speed for ``hold_s`` (forever when None) and then drives on normally.
    """

    decel_mps2: float = _param(8.0, float, lo=0.1)
    to_speed_mps: float = _param(0.0, float, lo=0.0)
    hold_s: float | None = _param(None, float, lo=0.0)
    search_m: float = _param(100.0, float, lo=0.0)
    kind: ClassVar[str] = "lead_brake"


@dataclass(frozen=True)
class CutIn(EventSpec):
    """A vehicle in the ``side`` neighbour lane ahead of the ego changes into the ego's lane.

    It drives at the ego's speed + ``speed_delta_mps`` and takes ``duration_s`` for the change;
    where no neighbour is near, one of ``vtype`` is spawned ``gap_m`` ahead in that lane.
    """

    gap_m: float = _param(10.0, float, lo=0.0)
    side: str = _param("left", str, choices=("left", "right"))
    speed_delta_mps: float = _param(-2.0, float)
    duration_s: float = _param(2.0, float, lo=0.0)
    vtype: str = _param("car", str, choices=VEHICLE_TYPES, key="type")
    kind: ClassVar[str] = "cut_in"


@dataclass(frozen=True)
class StoppedVehicle(EventSpec):
    """A vehicle standing still: ``ahead_of_ego_m`` ahead in the ego's lane, or at ``edge`` /
    ``lane`` / ``pos_m`` when ``edge`` is given."""

    ahead_of_ego_m: float = _param(100.0, float, lo=0.0)
    edge: str | None = _param(None, str)
    lane: int = _param(0, int, lo=0)
    pos_m: float = _param(50.0, float, lo=0.0)
    vtype: str = _param("car", str, choices=VEHICLE_TYPES, key="type")
    kind: ClassVar[str] = "stopped_vehicle"


#: Every event kind by its YAML ``kind``.
EVENT_TYPES: dict[str, type[EventSpec]] = {
    cls.kind: cls for cls in (SpawnLead, LeadBrake, CutIn, StoppedVehicle)
}
#: The parameters each kind accepts besides ``kind`` and ``at_s`` (YAML keys).
EVENT_PARAMS: dict[str, tuple[str, ...]] = {
    kind: cls.yaml_keys()[1:] for kind, cls in EVENT_TYPES.items()
}


def check_param(f: dataclasses.Field[Any], value: Any, section: str) -> Any:
    """``value`` checked against field ``f``'s schema (ints become floats for float fields)."""
    name = f"{section}.{_yaml_key(f)}" if section else _yaml_key(f)
    kind, lo, choices = f.metadata["kind"], f.metadata["lo"], f.metadata["choices"]
    if value is None:
        if f.default is None:
            return None
        raise ScenarioError(f"key '{name}' must not be empty")
    if kind in (float, int):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"key '{name}' must be a number, got {value!r}")
        if kind is int and not isinstance(value, int):
            raise ScenarioError(f"key '{name}' must be an integer, got {value!r}")
        if lo is not None and value < lo:
            raise ScenarioError(f"key '{name}' must be >= {lo}, got {value!r}")
        return kind(value)
    if not isinstance(value, str):
        raise ScenarioError(f"key '{name}' must be a string, got {value!r}")
    if choices and value not in choices:
        raise ScenarioError(f"key '{name}' must be one of {list(choices)}, got {value!r}")
    return value


def parse_event(data: Any, src: str, section: str) -> EventSpec:
    """One event from its YAML mapping at ``section`` (e.g. ``events[0]``) of file ``src``."""
    if not isinstance(data, dict) or "kind" not in data or "at_s" not in data:
        raise ScenarioError(
            f"{src}: '{section}' needs 'kind' (one of {list(EVENT_TYPES)}) and 'at_s'"
        )
    kind = data["kind"]
    cls = EVENT_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ScenarioError(
            f"{src}: '{section}.kind' is {kind!r}; allowed kinds: {list(EVENT_TYPES)}"
        )
    fields = {_yaml_key(f): f for f in dataclasses.fields(cls)}
    for key in data:
        if key != "kind" and key not in fields:
            raise ScenarioError(
                f"{src}: unknown key '{section}.{key}' for kind {kind!r}; "
                f"allowed keys are {['kind', *fields]}"
            )
    try:
        values = {
            fields[k].name: check_param(fields[k], v, section)
            for k, v in data.items()
            if k != "kind"
        }
    except ScenarioError as exc:
        raise ScenarioError(f"{src}: {exc}") from None
    return cls(**values)
