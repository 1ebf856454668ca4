"""Scenario files: schema, parsing and validation (the boundary where user YAML becomes typed data).

Every key is checked against an allow-list so that a typo fails loudly with the allowed keys in
the message instead of being ignored. See ``scenarios/urban_grid.yaml`` for a commented example.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import sumo
import yaml

from bevcontract.errors import ScenarioError
from scenarios.build import NetworkSpec, build_network, check_cache_name, check_route, read_net
from scenarios.events import EVENT_PARAMS, EventSpec, parse_event
from scenarios.vehicles import VEHICLE_TYPES

SCENARIO_DIR: Path = Path(__file__).resolve().parent
SUITE_DIR: Path = SCENARIO_DIR / "suites"

__all__ = [
    "EVENT_PARAMS",
    "SCENARIO_DIR",
    "SUITE_DIR",
    "VEHICLE_TYPES",
    "DemandSpec",
    "EgoSpec",
    "EventSpec",
    "FlowSpec",
    "HIGHWAY_ENV_PREFIX",
    "HIGHWAY_ENV_SCENARIOS",
    "NetworkSpec",
    "Scenario",
    "ScenarioError",
    "list_scenarios",
    "highway_env_scenario",
    "list_suites",
    "load_scenario",
    "load_suite",
    "parse_scenario",
    "scenario_from_net",
    "suite_seeds",
    "validate_scenario",
]

_TOP_KEYS = (
    "name",
    "description",
    "network",
    "demand",
    "ego",
    "duration_s",
    "step_length_s",
    "seed",
    "events",
)
_NETWORK_KEYS = ("file", "plain", "netgenerate", "options", "additional")
_PLAIN_KEYS = ("nodes", "edges", "connections", "types")
_DEMAND_KEYS = (
    "period_s",
    "initial_vehicles",
    "initial_per_lane_km",
    "fringe_factor",
    "vehicle_mix",
    "flows",
    "sigma",
    "pedestrian_period_s",
)
_FLOW_KEYS = (
    "from",
    "to",
    "vehs_per_hour",
    "type",
    "begin_s",
    "end_s",
    "depart_lane",
    "depart_speed",
)
_EGO_KEYS = (
    "route",
    "random_route_m",
    "random_route_dirs",
    "depart_pos_m",
    "depart_speed_mps",
    "depart_lane",
    "route_length_m",
)
#: SUMO connection directions: straight, right, left, partial right / left, turnaround.
_ROUTE_DIRS = ("s", "r", "l", "R", "L", "t")
_SUITE_KEYS = ("name", "description", "scenarios", "seeds", "cells", "duration_s", "iou_every")  # the last three: bevcar.suite sweeps
#: Suite entries ``highway-env:<name>`` run on the highway-env backend (sim.world.highway).
HIGHWAY_ENV_PREFIX = "highway-env:"
#: The highway-env scenarios the backend knows (sim.world.highway.ENV_IDS; a test keeps them equal).
HIGHWAY_ENV_SCENARIOS: tuple[str, ...] = ("highway", "highway-fast", "intersection", "merge", "roundabout")

# --- limits (checked when a scenario is parsed or built, before any work starts) -------------------
#: The longest episode (s): a day of simulated time.
MAX_DURATION_S: float = 86_400.0
#: The longest SUMO step (s); SUMO's own minimum is 0.001 s. The closed loop runs at 0.1 s.
MIN_STEP_LENGTH_S: float = 1e-3
MAX_STEP_LENGTH_S: float = 1.0
#: Seeds are handed to SUMO (``--seed``, a 32-bit signed integer) and to numpy.
MAX_SEED: int = 2**31 - 1
#: The most vehicles (or pedestrians) one episode's demand file may hold: t = 0 trips, random trips
#: over the duration (duration / period), each counted on its own.
MAX_VEHICLES: int = 100_000
#: Jam density is about 140 vehicles per km of lane (7 m per car and its gap); more cannot fit.
MAX_PER_LANE_KM: float = 200.0
#: A flow inserts at most one vehicle per 0.1 s step.
MAX_VEHS_PER_HOUR: float = 36_000.0
#: SUMO's departLane words (besides a lane index).
DEPART_LANES: tuple[str, ...] = ("best", "random", "free", "allowed", "first", "best_prob")


# --- the typed scenario -----------------------------------------------------------------------------


@dataclass(frozen=True)
class FlowSpec:
    """A SUMO flow between two edges (routed by SUMO at insertion)."""

    from_edge: str
    to_edge: str
    vehs_per_hour: float
    vtype: str = "car"
    begin_s: float = 0.0
    end_s: float | None = None
    depart_lane: str = "best"
    depart_speed: str = "max"


@dataclass(frozen=True)
class DemandSpec:
    """Background traffic.

    Attributes:
        period_s: mean time between random trips (exponential gaps); None = no random trips.
        initial_vehicles: random trips inserted at t = 0 anywhere on the network, so the scene is
            populated from the first frame instead of filling up from the fringe.
        initial_per_lane_km: more such trips, this many per km of lane open to cars (edges drawn
            by car-lane length), so the traffic around the ego does not thin out as the network grows.
        fringe_factor: weight multiplier of fringe edges (no incoming / outgoing) as trip ends.
        vehicle_mix: (type, probability) pairs over VEHICLE_TYPES.
        flows: explicit flows.
        sigma: driver imperfection of the background vTypes (Krauss sigma, 0..1).
        pedestrian_period_s: mean time between random pedestrian walks; None = no pedestrians.
    """

    period_s: float | None = 2.0
    initial_vehicles: int = 0
    initial_per_lane_km: float = 0.0
    fringe_factor: float = 5.0
    vehicle_mix: tuple[tuple[str, float], ...] = (("car", 1.0),)
    flows: tuple[FlowSpec, ...] = ()
    sigma: float = 0.5
    pedestrian_period_s: float | None = None


@dataclass(frozen=True)
class EgoSpec:
    """The ego's route and departure: ``route`` (edge ids) or ``random_route_m`` metres of random route.

    ``random_route_dirs``: the turn directions a random route may take (SUMO's connection ``dir``,
    e.g. ``("s", "r")`` keeps it off permissive left turns); empty = any.

    ``route_length_m``: the episode's route ends this far (m, along the reference path) past the
    departure position, so a long network can hold a short route that fits ``duration_s``;
    None = the route ends where its last edge does.
    """

    route: tuple[str, ...] = ()
    random_route_m: float | None = None
    random_route_dirs: tuple[str, ...] = ()
    depart_pos_m: float = 5.0
    depart_speed_mps: float = 0.0
    depart_lane: str = "best"
    route_length_m: float | None = None


@dataclass(frozen=True)
class Scenario:
    """One runnable scenario (immutable; use :meth:`with_` to derive variants)."""

    name: str
    network: NetworkSpec
    demand: DemandSpec = field(default_factory=DemandSpec)
    ego: EgoSpec = field(default_factory=lambda: EgoSpec(random_route_m=500.0))
    duration_s: float = 60.0
    step_length_s: float = 0.1
    seed: int = 0
    events: tuple[EventSpec, ...] = ()
    description: str = ""
    source: Path | None = None

    def __post_init__(self) -> None:
        # Scenarios made in code (``with_``, generated ones) are held to the file's limits too.
        src = f"scenario {self.name!r}"
        check_cache_name(self.name)
        check_duration(self.duration_s, src)
        check_step_length(self.step_length_s, self.duration_s, src)
        check_seed(self.seed, src)

    def with_(self, **changes: Any) -> Scenario:
        """A copy with fields replaced (e.g. ``scn.with_(seed=3, duration_s=10)``)."""
        return replace(self, **changes)

    def net_file(self) -> Path:
        """Path of the built (cached) .net.xml of this scenario's network."""
        return build_network(self.network)


# --- parsing helpers ----------------------------------------------------------------------------------


def _where(src: str, key: str) -> str:
    return f"{src}: key '{key}'"


def _check_keys(data: Any, allowed: tuple[str, ...], src: str, section: str) -> dict[str, Any]:
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ScenarioError(
            f"{src}: '{section}' must be a mapping with keys {list(allowed)}, got {type(data).__name__}"
        )
    for key in data:
        if key not in allowed:
            raise ScenarioError(
                f"{src}: unknown key '{section + '.' if section else ''}{key}'; allowed keys are {list(allowed)}"
            )
    return data


def _num(
    value: Any,
    src: str,
    key: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    allow_none: bool = False,
) -> float | None:
    """``value`` as a finite float within [lo, hi]; ScenarioError naming the key."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{_where(src, key)} must be a number, got {value!r}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ScenarioError(f"{_where(src, key)} must be a finite number, got {value!r}")
    if lo is not None and number < lo:
        raise ScenarioError(f"{_where(src, key)} must be >= {lo}, got {value!r}")
    if hi is not None and number > hi:
        raise ScenarioError(f"{_where(src, key)} must be <= {hi:g}, got {value!r}")
    return number


def _duration_problem(value: Any) -> str | None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return f"must be a number of seconds, got {value!r}"
    if not math.isfinite(value):
        return f"must be a finite number of seconds, got {value!r}"
    if value <= 0:
        return f"must be > 0 s, got {value!r}"
    if value > MAX_DURATION_S:
        return f"must be <= {MAX_DURATION_S:g} s (a day), got {value!r}"
    return None


def check_duration(value: Any, src: str, key: str = "duration_s") -> float:
    """An episode duration (s): finite, > 0 and at most MAX_DURATION_S; ScenarioError otherwise."""
    problem = _duration_problem(value)
    if problem is not None:
        raise ScenarioError(f"{_where(src, key)} {problem}")
    return float(value)


def check_step_length(value: Any, duration_s: float, src: str) -> float:
    """SUMO's step (s): finite, in [MIN_STEP_LENGTH_S, MAX_STEP_LENGTH_S], at most the duration."""
    number = _num(value, src, "step_length_s", lo=MIN_STEP_LENGTH_S, hi=MAX_STEP_LENGTH_S)
    if number > duration_s:
        raise ScenarioError(
            f"{_where(src, 'step_length_s')} {value!r} is longer than duration_s {duration_s!r}; "
            "an episode needs at least one step"
        )
    return number


def check_seed(value: Any, src: str, key: str = "seed") -> int:
    """A seed SUMO and numpy accept: an integer in [0, MAX_SEED]; ScenarioError otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ScenarioError(f"{_where(src, key)} must be an integer, got {value!r}")
    if not 0 <= value <= MAX_SEED:
        raise ScenarioError(
            f"{_where(src, key)} must be in [0, {MAX_SEED}] (SUMO takes a 32-bit seed), got {value!r}"
        )
    return int(value)


def check_demand_size(demand: DemandSpec, duration_s: float, src: str) -> None:
    """Refuse demand that would write more than MAX_VEHICLES trips (or walks) in one episode."""
    counts = [("demand.initial_vehicles", float(demand.initial_vehicles), "lower it")]
    if demand.period_s is not None:
        counts.append(("demand.period_s", (duration_s + 1.0) / demand.period_s, "raise period_s or shorten duration_s"))
    if demand.pedestrian_period_s is not None:
        counts.append(
            ("demand.pedestrian_period_s", duration_s / demand.pedestrian_period_s,
             "raise pedestrian_period_s or shorten duration_s")
        )
    for key, n, fix in counts:
        if n > MAX_VEHICLES:
            raise ScenarioError(
                f"{_where(src, key)} asks for about {n:.0f} vehicles in one episode (duration_s "
                f"{duration_s:g}); at most {MAX_VEHICLES} are allowed: {fix}"
            )


def _depart_lane(value: Any, src: str, key: str) -> str:
    text = str(value)
    if text not in DEPART_LANES and not (text.isascii() and text.isdigit()):
        raise ScenarioError(
            f"{_where(src, key)} must be a lane index (0, 1, ...) or one of {list(DEPART_LANES)}, got {value!r}"
        )
    return text


def _resolve_path(value: Any, base: Path, src: str, key: str) -> Path:
    """Resolve a file reference: relative to the scenario file, or ``sumo:REL`` inside the SUMO package."""
    if not isinstance(value, str) or not value:
        raise ScenarioError(f"{_where(src, key)} must be a file path string, got {value!r}")
    if value.startswith("sumo:"):
        path = Path(sumo.SUMO_HOME) / value[len("sumo:") :]
    else:
        path = Path(value).expanduser()
        if not path.is_absolute():
            path = base / path
    if not path.is_file():
        raise ScenarioError(f"{_where(src, key)}: network/source file not found: {path}")
    return path.resolve()


def _parse_options(data: Any, src: str, key: str) -> tuple[tuple[str, str], ...]:
    data = data or {}
    if not isinstance(data, dict):
        raise ScenarioError(f"{_where(src, key)} must be a mapping of option name -> value")
    out = []
    for name, value in data.items():
        if not isinstance(name, str) or name.startswith("-"):
            raise ScenarioError(
                f"{_where(src, key)}: option names are written without dashes, got {name!r}"
            )
        if isinstance(value, bool):
            value = "true" if value else "false"
        out.append((name, str(value)))
    return tuple(out)


def _parse_network(data: Any, base: Path, src: str) -> NetworkSpec:
    data = _check_keys(data, _NETWORK_KEYS, src, "network")
    kinds = [k for k in ("file", "plain", "netgenerate") if k in data]
    if len(kinds) != 1:
        raise ScenarioError(
            f"{src}: 'network' needs exactly one of 'file', 'plain' or 'netgenerate', got {kinds or 'none'}"
        )
    kind = kinds[0]
    options = _parse_options(data.get("options"), src, "network.options")
    additional = tuple(
        _resolve_path(p, base, src, "network.additional") for p in (data.get("additional") or [])
    )
    if kind == "file":
        return NetworkSpec(
            "file",
            (_resolve_path(data["file"], base, src, "network.file"),),
            (),
            options,
            additional,
        )
    if kind == "plain":
        plain = _check_keys(data["plain"], _PLAIN_KEYS, src, "network.plain")
        roles = {
            "nodes": "--node-files",
            "edges": "--edge-files",
            "connections": "--connection-files",
            "types": "--type-files",
        }
        for required in ("nodes", "edges"):
            if required not in plain:
                raise ScenarioError(
                    f"{src}: 'network.plain' needs '{required}' (allowed: {list(_PLAIN_KEYS)})"
                )
        files, file_roles = [], []
        for key in _PLAIN_KEYS:
            if key in plain:
                files.append(_resolve_path(plain[key], base, src, f"network.plain.{key}"))
                file_roles.append(roles[key])
        return NetworkSpec("plain", tuple(files), tuple(file_roles), options, additional)
    gen = _parse_options(data["netgenerate"], src, "network.netgenerate")
    return NetworkSpec("netgenerate", (), (), gen + options, additional)


def _parse_demand(data: Any, src: str) -> DemandSpec:
    data = _check_keys(data, _DEMAND_KEYS, src, "demand")
    mix_raw = data.get("vehicle_mix", {"car": 1.0})
    if not isinstance(mix_raw, dict) or not mix_raw:
        raise ScenarioError(
            f"{_where(src, 'demand.vehicle_mix')} must map vehicle types {list(VEHICLE_TYPES)} to weights"
        )
    mix = []
    for vtype, weight in mix_raw.items():
        if vtype not in VEHICLE_TYPES:
            raise ScenarioError(
                f"{src}: unknown vehicle type 'demand.vehicle_mix.{vtype}'; allowed: {list(VEHICLE_TYPES)}"
            )
        mix.append((vtype, _num(weight, src, f"demand.vehicle_mix.{vtype}", lo=0.0)))
    if sum(w for _, w in mix) <= 0:
        raise ScenarioError(f"{_where(src, 'demand.vehicle_mix')}: weights must not all be zero")
    flows = []
    for i, flow in enumerate(data.get("flows") or []):
        f = _check_keys(flow, _FLOW_KEYS, src, f"demand.flows[{i}]")
        for required in ("from", "to", "vehs_per_hour"):
            if required not in f:
                raise ScenarioError(
                    f"{src}: 'demand.flows[{i}]' needs '{required}' (allowed: {list(_FLOW_KEYS)})"
                )
        vtype = f.get("type", "car")
        if vtype not in VEHICLE_TYPES:
            raise ScenarioError(
                f"{src}: 'demand.flows[{i}].type' is {vtype!r}; allowed: {list(VEHICLE_TYPES)}"
            )
        flows.append(
            FlowSpec(
                str(f["from"]),
                str(f["to"]),
                _num(f["vehs_per_hour"], src, f"demand.flows[{i}].vehs_per_hour", lo=0.0, hi=MAX_VEHS_PER_HOUR),
                vtype,
                _num(f.get("begin_s", 0.0), src, f"demand.flows[{i}].begin_s", lo=0.0),
                _num(f.get("end_s"), src, f"demand.flows[{i}].end_s", lo=0.0, allow_none=True),
                _depart_lane(f.get("depart_lane", "best"), src, f"demand.flows[{i}].depart_lane"),
                str(f.get("depart_speed", "max")),
            )
        )
    initial = data.get("initial_vehicles", 0)
    if isinstance(initial, bool) or not isinstance(initial, int) or initial < 0:
        raise ScenarioError(
            f"{_where(src, 'demand.initial_vehicles')} must be an integer >= 0, got {initial!r}"
        )
    if initial > MAX_VEHICLES:
        raise ScenarioError(
            f"{_where(src, 'demand.initial_vehicles')} is {initial}; one episode holds at most "
            f"{MAX_VEHICLES} vehicles (use initial_per_lane_km for a density)"
        )
    sigma = _num(data.get("sigma", 0.5), src, "demand.sigma", lo=0.0)
    if sigma > 1.0:
        raise ScenarioError(f"{_where(src, 'demand.sigma')} must be in [0, 1], got {sigma}")
    period = _num(data.get("period_s", 2.0), src, "demand.period_s", lo=1e-3, allow_none=True)
    return DemandSpec(
        period_s=period,
        initial_vehicles=initial,
        initial_per_lane_km=_num(
            data.get("initial_per_lane_km", 0.0), src, "demand.initial_per_lane_km", lo=0.0, hi=MAX_PER_LANE_KM
        ),
        fringe_factor=_num(data.get("fringe_factor", 5.0), src, "demand.fringe_factor", lo=1.0),
        vehicle_mix=tuple(mix),
        flows=tuple(flows),
        sigma=sigma,
        pedestrian_period_s=_num(
            data.get("pedestrian_period_s"),
            src,
            "demand.pedestrian_period_s",
            lo=1e-3,
            allow_none=True,
        ),
    )


def _parse_ego(data: Any, src: str) -> EgoSpec:
    data = _check_keys(data, _EGO_KEYS, src, "ego")
    route = data.get("route")
    length = data.get("random_route_m")
    if (route is None) == (length is None):
        raise ScenarioError(
            f"{src}: 'ego' needs exactly one of 'route' (list of edge ids) or 'random_route_m'"
        )
    if route is not None and (
        not isinstance(route, list) or not route or not all(isinstance(e, str) for e in route)
    ):
        raise ScenarioError(
            f"{_where(src, 'ego.route')} must be a non-empty list of edge ids, got {route!r}"
        )
    dirs = data.get("random_route_dirs", [])
    if not isinstance(dirs, list) or any(d not in _ROUTE_DIRS for d in dirs):
        raise ScenarioError(
            f"{_where(src, 'ego.random_route_dirs')} must be a list of SUMO turn directions "
            f"{list(_ROUTE_DIRS)}, got {dirs!r}"
        )
    if dirs and length is None:
        raise ScenarioError(f"{_where(src, 'ego.random_route_dirs')} needs 'ego.random_route_m'")
    return EgoSpec(
        route=tuple(route or ()),
        random_route_m=_num(length, src, "ego.random_route_m", lo=1.0, allow_none=True),
        random_route_dirs=tuple(dirs),
        depart_pos_m=_num(data.get("depart_pos_m", 5.0), src, "ego.depart_pos_m", lo=0.0),
        depart_speed_mps=_num(
            data.get("depart_speed_mps", 0.0), src, "ego.depart_speed_mps", lo=0.0
        ),
        depart_lane=_depart_lane(data.get("depart_lane", "best"), src, "ego.depart_lane"),
        route_length_m=_num(
            data.get("route_length_m"), src, "ego.route_length_m", lo=10.0, allow_none=True
        ),
    )


def _parse_events(data: Any, src: str, duration_s: float) -> tuple[EventSpec, ...]:
    if data is None:
        return ()
    if not isinstance(data, list):
        raise ScenarioError(f"{_where(src, 'events')} must be a list of mappings")
    out = [parse_event(ev, src, f"events[{i}]") for i, ev in enumerate(data)]
    for i, ev in enumerate(out):
        last = ev.latest("at_s")
        if last >= duration_s:
            raise ScenarioError(
                f"{_where(src, f'events[{i}].at_s')} {last:g} is not before the end of the scenario "
                f"(duration_s {duration_s:g}), so the event would never fire; move it earlier or "
                "raise duration_s"
            )
    return tuple(sorted(out, key=lambda e: e.at_s))


def parse_scenario(data: Any, source: Path | None = None, base: Path | None = None) -> Scenario:
    """Turn a parsed YAML mapping into a :class:`Scenario` (raises ScenarioError naming the key)."""
    src = str(source) if source is not None else "<scenario>"
    base = base or (source.parent if source is not None else Path.cwd())
    data = _check_keys(data, _TOP_KEYS, src, "")
    if "network" not in data:
        raise ScenarioError(f"{src}: missing key 'network' (one of 'file', 'plain', 'netgenerate')")
    name = data.get("name") or (source.name.removesuffix(".yaml") if source else "scenario")
    try:
        check_cache_name(str(name))
    except ScenarioError as exc:
        raise ScenarioError(f"{_where(src, 'name')}: {exc}") from None
    # the plain numbers first: a bad duration or seed is named as such, never blamed on the network
    seed = check_seed(data.get("seed", 0), src)
    duration_s = check_duration(data.get("duration_s", 60.0), src)
    step_length_s = check_step_length(data.get("step_length_s", 0.1), duration_s, src)
    demand = _parse_demand(data.get("demand"), src)
    check_demand_size(demand, duration_s, src)
    ego = _parse_ego(data.get("ego", {"random_route_m": 500.0}), src)
    events = _parse_events(data.get("events"), src, duration_s)
    return Scenario(
        name=str(name),
        network=_parse_network(data["network"], base, src),
        demand=demand,
        ego=ego,
        duration_s=duration_s,
        step_length_s=step_length_s,
        seed=seed,
        events=events,
        description=str(data.get("description", "")),
        source=source,
    )


class _DuplicateKeyError(Exception):
    def __init__(self, key: Any, first: Any, again: Any) -> None:
        super().__init__(key)
        self.key, self.first, self.again = key, first, again


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but a key given twice in one mapping is an error.

    Plain PyYAML keeps the last of two equal keys without a word, so ``duration_s: 10`` followed
    by ``duration_s: 20`` would silently run 20 s. Keys merged in with ``<<`` may be overridden,
    as YAML intends.
    """

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # an unhashable key: the base class names it
                    continue
                if first is not None:
                    raise _DuplicateKeyError(key, first, key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _read_yaml(path: Path) -> Any:
    """The YAML document in ``path``: UTF-8 text, valid YAML, no key twice in a mapping."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ScenarioError(
            f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} on line {line}); save the file as UTF-8"
        ) from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except _DuplicateKeyError as exc:
        raise ScenarioError(
            f"{path}: key {exc.key!r} appears twice in one mapping (lines {exc.first.line + 1} and "
            f"{exc.again.line + 1}); keep one of them"
        ) from None
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{path}: not valid YAML: {exc}") from exc


# --- public API -----------------------------------------------------------------------------------


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in scenarios/ (usable with :func:`load_scenario`)."""
    return sorted(p.name.removesuffix(".yaml") for p in SCENARIO_DIR.glob("*.yaml"))


def list_suites() -> list[str]:
    """Names of the suites in scenarios/suites/."""
    return sorted(p.name.removesuffix(".yaml") for p in SUITE_DIR.glob("*.yaml"))


#: Name prefix -> loader of generated scenarios (``PREFIX:...`` names), filled by register_scenario_prefix.
SCENARIO_PREFIXES: dict[str, Callable[[str], Scenario]] = {}


def register_scenario_prefix(prefix: str, loader: Callable[[str], Scenario]) -> None:
    """Let :func:`load_scenario` resolve names ``PREFIX:...`` with ``loader`` (scenarios.procedural)."""
    SCENARIO_PREFIXES[prefix] = loader


def load_scenario(name_or_path: str | Path, *, validate: bool = True) -> Scenario:
    """Load a shipped scenario by name, a scenario YAML by path, or wrap a bare ``.net.xml``.

    With ``validate`` the network is built (cached) and the ego route checked for existence and
    connectivity, so bad files fail here rather than inside a running simulation.
    """
    text = str(name_or_path)
    prefix = text.split(":", 1)[0]
    if prefix in SCENARIO_PREFIXES:  # generated scenarios, e.g. procedural:grid:17
        return SCENARIO_PREFIXES[prefix](text)
    path = Path(text).expanduser()
    if text.endswith((".net.xml", ".net.xml.gz")):
        return scenario_from_net(path)
    if not path.is_file():
        if text in list_scenarios():
            path = SCENARIO_DIR / f"{text}.yaml"
        else:
            raise ScenarioError(
                f"scenario {text!r} not found: not a file and not one of the shipped scenarios {list_scenarios()}"
            )
    scn = parse_scenario(_read_yaml(path), source=path.resolve())
    if validate:
        validate_scenario(scn)
    return scn


def validate_scenario(scn: Scenario) -> None:
    """Build the network and check that ego route, flows and events refer to what exists on it:
    connected edges, lane indices the edges have, positions within the edges' length."""
    net = read_net(scn.net_file())
    src = str(scn.source or scn.name)
    if scn.ego.route:
        check_route(net, scn.ego.route, f"{src}: ego.route")
        first = net.getEdge(scn.ego.route[0])
        _check_lane(first, scn.ego.depart_lane, src, "ego.depart_lane")
        _check_pos(first, None, scn.ego.depart_pos_m, src, "ego.depart_pos_m")
    for i, flow in enumerate(scn.demand.flows):
        for key, edge in (("from", flow.from_edge), ("to", flow.to_edge)):
            if not net.hasEdge(edge):
                raise ScenarioError(f"{src}: demand.flows[{i}].{key} names unknown edge {edge!r}")
        _check_lane(net.getEdge(flow.from_edge), flow.depart_lane, src, f"demand.flows[{i}].depart_lane")
    for i, ev in enumerate(scn.events):
        for key in ("edge", "to_edge"):
            edge = getattr(ev, key, None)
            if edge is not None and not net.hasEdge(edge):
                raise ScenarioError(f"{src}: events[{i}].{key} names unknown edge {edge!r}")
        edge_id = getattr(ev, "edge", None)
        if edge_id is not None and hasattr(ev, "lane") and hasattr(ev, "pos_m"):
            edge = net.getEdge(edge_id)
            lane = int(ev.latest("lane"))
            _check_lane(edge, str(lane), src, f"events[{i}].lane ({ev.kind} at {ev.at_s:g} s)")
            _check_pos(edge, lane, ev.latest("pos_m"), src, f"events[{i}].pos_m ({ev.kind} at {ev.at_s:g} s)")


def _check_lane(edge: Any, lane: str, src: str, key: str) -> None:
    """A lane index (as a string; SUMO's words pass) must exist on ``edge``."""
    if not (str(lane).isascii() and str(lane).isdigit()):
        return
    n = len(edge.getLanes())
    if int(lane) >= n:
        raise ScenarioError(
            f"{src}: {key} is lane {lane}, but edge {edge.getID()!r} has {n} lane(s) (indices 0..{n - 1}, "
            "0 = rightmost, sidewalks included)"
        )


def _check_pos(edge: Any, lane: int | None, pos_m: float, src: str, key: str) -> None:
    """A position along ``edge`` (m from its start) must lie on it."""
    length = float(edge.getLanes()[lane].getLength() if lane is not None else edge.getLength())
    if pos_m > length:
        raise ScenarioError(
            f"{src}: {key} {pos_m:g} m is past the end of edge {edge.getID()!r}, which is {length:.1f} m "
            f"long; use a position in [0, {length:.1f}]"
        )


#: Vehicles per km of car lane at t = 0 on a bare ``--net`` network (moderate urban traffic, one
#: vehicle per 50 m of lane). Measured over 5 evaluation seeds, keyframes 2-4.5 s: 1-11 vehicles
#: (median 5) inside the ego's 100 m grid on the DRT city (48 lane-km) and 5-12 (median 9) on
#: the Ingolstadt centre (2.6 lane-km), where the generated training networks show about 7.
#: The fixed count of 20 it replaces left the DRT ego alone: 5 vehicle cells per frame.
RANDOM_TRAFFIC_PER_LANE_KM: float = 20.0

#: The held-out evaluation cities: SUMO-shipped networks (paths inside the SUMO package) used by
#: no scenario, an OSM city with sidewalks and crossings (DRT) and a small OSM town centre
#: (Ingolstadt). ``bevcar.train`` refuses every network under SUMO_HOME, these included.
HELD_OUT_SUMO_NETS: tuple[str, ...] = ("tools/game/DRT/osm.net.xml", "tools/game/fkk_in/ingolstadt.net.xml.gz")


def scenario_from_net(
    path: str | Path,
    *,
    period_s: float = 2.0,
    initial_per_lane_km: float = RANDOM_TRAFFIC_PER_LANE_KM,
    random_route_m: float = 500.0,
    duration_s: float = 60.0,
    step_length_s: float = 0.1,
    seed: int = 0,
    name: str | None = None,
) -> Scenario:
    """A scenario for any SUMO network: random background trips and a random ego route.

    The traffic present at t = 0 is a density (``initial_per_lane_km``), not a count: a fixed
    count spread over a city-sized network leaves the ego alone in its 100 m view.
    """
    p = Path(path).expanduser()
    if not p.is_file():
        raise ScenarioError(
            f"network file not found: {p} (expected a SUMO .net.xml or .net.xml.gz)"
        )
    if not str(p).endswith((".net.xml", ".net.xml.gz", ".xml", ".xml.gz")):
        raise ScenarioError(f"{p}: expected a SUMO network file ending in .net.xml or .net.xml.gz")
    return Scenario(
        name=name or p.name.split(".")[0],
        network=NetworkSpec("file", (p.resolve(),)),
        demand=DemandSpec(
            period_s=period_s,
            initial_per_lane_km=initial_per_lane_km,
            vehicle_mix=(
                ("car", 0.85),
                ("van", 0.05),
                ("truck", 0.05),
                ("bus", 0.02),
                ("motorcycle", 0.03),
            ),
        ),
        ego=EgoSpec(random_route_m=random_route_m),
        duration_s=duration_s,
        step_length_s=step_length_s,
        seed=seed,
        description=f"random traffic and a random {random_route_m:.0f} m ego route on {p.name}",
        source=None,
    )


def _suite_path(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    path = Path(text).expanduser()
    if not path.is_file():
        path = SUITE_DIR / f"{text}.yaml"
        if not path.is_file():
            raise ScenarioError(
                f"suite {text!r} not found: not a file and not one of {list_suites()}"
            )
    return path


def suite_seeds(name_or_path: str | Path = "default") -> list[int]:
    """The episode seeds a suite asks for (key ``seeds``; default [0])."""
    path = _suite_path(name_or_path)
    data = _check_keys(_read_yaml(path), _SUITE_KEYS, str(path), "")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not all(
        isinstance(x, int) and not isinstance(x, bool) for x in seeds
    ):
        raise ScenarioError(f"{path}: key 'seeds' must be a list of integers, got {seeds!r}")
    for i, seed in enumerate(seeds):
        check_seed(seed, str(path), f"seeds[{i}]")
    return list(seeds)


def highway_env_scenario(name: str, src: str = "<suite>") -> Scenario:
    """The suite entry ``highway-env:<name>``: a Scenario that names a highway-env scenario.

    It carries the name (the closed loop picks the backend from it) and network kind
    "highway-env"; it has no SUMO network (``net_file()`` raises ScenarioError).
    """
    short = name[len(HIGHWAY_ENV_PREFIX) :]
    if short not in HIGHWAY_ENV_SCENARIOS:
        raise ScenarioError(
            f"{src}: unknown highway-env scenario {name!r}; use one of "
            f"{[HIGHWAY_ENV_PREFIX + n for n in HIGHWAY_ENV_SCENARIOS]}"
        )
    return Scenario(
        name=name,
        network=NetworkSpec("highway-env"),
        ego=EgoSpec(),
        description=f"highway-env {short} (the highway-env backend)",
    )


def load_suite(name_or_path: str | Path = "default") -> list[Scenario]:
    """Load a suite (a YAML list of scenario names/paths) from scenarios/suites/ or a path.

    Entries ``highway-env:<name>`` become :func:`highway_env_scenario` placeholders.
    """
    path = _suite_path(name_or_path)
    data = _check_keys(_read_yaml(path), _SUITE_KEYS, str(path), "")
    names = data.get("scenarios")
    if not isinstance(names, list) or not names:
        raise ScenarioError(
            f"{path}: key 'scenarios' must be a non-empty list of scenario names or paths"
        )
    out = []
    for entry in names:
        if str(entry).startswith(HIGHWAY_ENV_PREFIX):
            out.append(highway_env_scenario(str(entry), str(path)))
            continue
        ref = Path(str(entry))
        if not ref.is_absolute() and (path.parent / ref).is_file():
            ref = path.parent / ref
        out.append(load_scenario(ref if ref.is_file() else str(entry), validate=False))
    return out
