"""Scripted events: one typed dataclass per kind, holding its parameters and their defaults.

Why: the schema (which keys a kind takes, their types, ranges and defaults) lives in one place,
is checked when a scenario file is loaded (a typo lists the allowed keys) and again when an
event is built in code, so the simulator receives complete, valid values and never guesses a
default. The SUMO world dispatches on the event's type (``sim.world.sumo``).

YAML form: ``{kind: <kind>, at_s: <time>, <param>: <value>, ...}``; see :data:`EVENT_TYPES`.

Per-seed variation: a numeric parameter (``at_s`` included) may be written ``[lo, hi]`` and a
string parameter with allowed values as a list of them; each episode then draws the value from
its seed (:meth:`EventSpec.resolve`, uniform; integers inclusive), so one scenario file gives a
different, reproducible hazard per seed. The simulator only ever receives resolved events.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from bevcontract.errors import ScenarioError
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


def _schema_fields(cls: Any) -> tuple[dataclasses.Field[Any], ...]:
    """The fields that are YAML parameters (``vary`` is bookkeeping, not a key)."""
    return tuple(f for f in dataclasses.fields(cls) if "kind" in f.metadata)


#: Per-seed draws of an event: (field name, (lo, hi)) for numbers, (field name, choices) for strings.
Vary = tuple[tuple[str, tuple[Any, ...]], ...]


@dataclass(frozen=True)
class EventSpec:
    """A scripted event fired once when simulation time reaches ``at_s`` (base of every kind).

    ``vary`` holds the parameters written as ranges or choice lists; their fields hold the
    lower bound (or first choice) until :meth:`resolve` draws the episode's values.
    """

    at_s: float = _param(dataclasses.MISSING, float, lo=0.0)
    vary: Vary = field(default=(), kw_only=True)
    #: The YAML ``kind`` of the event.
    kind: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in _schema_fields(self):
            object.__setattr__(self, f.name, check_param(f, getattr(self, f.name), self.kind))
        fields = {f.name: f for f in _schema_fields(self)}
        for name, spec in self.vary:
            f = fields.get(name)
            if f is None:
                raise ScenarioError(f"{self.kind}: cannot vary unknown parameter {name!r}")
            for v in spec:
                check_param(f, v, self.kind)
            if f.metadata["kind"] in (float, int) and (len(spec) != 2 or spec[0] > spec[1]):
                raise ScenarioError(
                    f"key '{self.kind}.{_yaml_key(f)}' range must be [lo, hi] with lo <= hi, got {list(spec)}"
                )

    @classmethod
    def yaml_keys(cls) -> tuple[str, ...]:
        """The keys this kind accepts in a scenario file besides ``kind`` (``at_s`` first)."""
        return tuple(_yaml_key(f) for f in _schema_fields(cls))

    def latest(self, name: str) -> Any:
        """The largest value parameter ``name`` can take in an episode (the top of its range)."""
        for varied, spec in self.vary:
            if varied == name:
                return max(spec)
        return getattr(self, name)

    def resolve(self, rng: np.random.Generator) -> EventSpec:
        """This event with every varied parameter drawn from ``rng`` (the episode's values)."""
        if not self.vary:
            return self
        kinds = {f.name: f.metadata["kind"] for f in _schema_fields(self)}
        values: dict[str, Any] = {}
        for name, spec in self.vary:
            if kinds[name] is int:
                values[name] = int(rng.integers(int(spec[0]), int(spec[1]) + 1))
            elif kinds[name] is float:
                values[name] = float(rng.uniform(float(spec[0]), float(spec[1])))
            else:
                values[name] = spec[int(rng.integers(len(spec)))]
        return replace(self, vary=(), **values)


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
    ``lane`` / ``pos_m`` when ``edge`` is given.

    ``hold_s`` None: it stands for the whole episode. Otherwise it drives off once the ego has
    waited for ``hold_s`` right behind it or standing within ``release_gap_m`` of it (queued
    behind others): a double-parked van, a car waiting to turn. The ego must stop for it, and a
    driver that does can still finish the route.
    """

    ahead_of_ego_m: float = _param(100.0, float, lo=0.0)
    edge: str | None = _param(None, str)
    lane: int = _param(0, int, lo=0)
    pos_m: float = _param(50.0, float, lo=0.0)
    vtype: str = _param("car", str, choices=VEHICLE_TYPES, key="type")
    hold_s: float | None = _param(None, float, lo=0.0)
    release_gap_m: float = _param(30.0, float, lo=0.0)
    kind: ClassVar[str] = "stopped_vehicle"


@dataclass(frozen=True)
class CutOut(EventSpec):
    """The ego's leader (within ``search_m``) keeps its speed and, once its gap to the vehicle
    ahead of it is at most ``trigger_gap_m``, swerves into the ``side`` lane within ``duration_s``.

    Why: the classic late reveal. Behind the leader there is usually a slower or standing vehicle
    (a ``stopped_vehicle`` placed ahead), which the ego can see only once the leader is gone.
    The event gives up after ``timeout_s`` without a trigger.
    """

    trigger_gap_m: float = _param(25.0, float, lo=0.0)
    side: str = _param("left", str, choices=("left", "right"))
    duration_s: float = _param(1.5, float, lo=0.0)
    search_m: float = _param(100.0, float, lo=0.0)
    timeout_s: float = _param(60.0, float, lo=0.0)
    kind: ClassVar[str] = "cut_out"


@dataclass(frozen=True)
class SpawnVehicle(EventSpec):
    """A vehicle inserted at ``edge`` / ``lane`` / ``pos_m`` at ``speed_mps``, driving normally
    to ``to_edge`` (None: to the end of ``edge``).

    Why: traffic that meets the ego at a conflict point at a time the scenario chooses (and the
    seed varies): crossing traffic at an unprotected turn, a vehicle beside the ego at a merge.
    """

    edge: str = _param("", str)
    lane: int = _param(0, int, lo=0)
    pos_m: float = _param(0.0, float, lo=0.0)
    speed_mps: float = _param(10.0, float, lo=0.0)
    to_edge: str | None = _param(None, str)
    vtype: str = _param("car", str, choices=VEHICLE_TYPES, key="type")
    kind: ClassVar[str] = "spawn_vehicle"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.edge:
            raise ScenarioError(f"key '{self.kind}.edge' is required (the edge id to insert on)")


#: Every event kind by its YAML ``kind``.
EVENT_TYPES: dict[str, type[EventSpec]] = {
    cls.kind: cls for cls in (SpawnLead, LeadBrake, CutIn, StoppedVehicle, CutOut, SpawnVehicle)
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
        try:
            finite = math.isfinite(value)
        except OverflowError:  # an integer too large for a float
            finite = False
        if not finite:
            raise ScenarioError(f"key '{name}' must be a finite number, got {value!r}")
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
    fields = {_yaml_key(f): f for f in _schema_fields(cls)}
    for key in data:
        if key != "kind" and key not in fields:
            raise ScenarioError(
                f"{src}: unknown key '{section}.{key}' for kind {kind!r}; "
                f"allowed keys are {['kind', *fields]}"
            )
    values: dict[str, Any] = {}
    vary: list[tuple[str, tuple[Any, ...]]] = []
    try:
        for k, v in data.items():
            if k == "kind":
                continue
            f = fields[k]
            if isinstance(v, list):  # a per-seed range [lo, hi] or a list of choices
                if not v or (f.metadata["kind"] is str and not f.metadata["choices"]):
                    raise ScenarioError(
                        f"key '{section}.{k}' must be a single value"
                        + (" or a non-empty list of choices" if f.metadata["choices"] else "")
                        + (" or a range [lo, hi]" if f.metadata["kind"] in (float, int) else "")
                        + f", got {v!r}"
                    )
                checked = tuple(check_param(f, x, section) for x in v)
                vary.append((f.name, checked))
                values[f.name] = checked[0]
            else:
                values[f.name] = check_param(f, v, section)
        return cls(**values, vary=tuple(vary))
    except ScenarioError as exc:
        raise ScenarioError(f"{src}: {exc}") from None
