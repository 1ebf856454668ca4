"""The demand file of one episode: vehicle types, the ego on its route, random trips and flows.

Random trips use a numpy Generator seeded with the episode seed, so the same seed writes the same
file; files are cached under the build cache (see :mod:`scenarios.build`) by a hash of their text.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from bevcontract.errors import ScenarioError
from scenarios.build import cache_path, is_drivable, read_net
from scenarios.spec import MAX_VEHICLES, Scenario, check_demand_size, check_seed
from scenarios.vehicles import EGO_ID, EGO_VTYPE, VTYPES, VType


def _vtype_xml(vid: str, params: VType, sigma: float) -> str:
    vclass, length, width, height, vmax, accel, decel = params
    return (
        f'    <vType id="{vid}" vClass="{vclass}" length="{length}" width="{width}" height="{height}" '
        f'maxSpeed="{vmax}" accel="{accel}" decel="{decel}" sigma="{sigma}" minGap="2.5" '
        f'lcStrategic="1" lcCooperative="1"/>\n'
    )


def _trip_edges(
    net: Any, vclass: str, fringe_factor: float
) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """Candidate edges for ``vclass`` and their origin / destination weights (length x fringe)."""
    edges = sorted(
        (e for e in net.getEdges(withInternal=False) if is_drivable(e, vclass)),
        key=lambda e: e.getID(),
    )
    if not edges:
        return [], np.zeros(0), np.zeros(0)
    length = np.array([max(e.getLength(), 1.0) for e in edges])
    is_src = np.array([not any(is_drivable(i, vclass) for i in e.getIncoming()) for e in edges])
    is_dst = np.array([not any(is_drivable(o, vclass) for o in e.getOutgoing()) for e in edges])
    w_from = length * np.where(is_src, fringe_factor, 1.0)
    w_to = length * np.where(is_dst, fringe_factor, 1.0)
    return edges, w_from / w_from.sum(), w_to / w_to.sum()


def _car_lanes(edge: Any) -> int:
    return sum(1 for lane in edge.getLanes() if lane.allows("passenger"))


def _lane_length_weights(edges: list[Any]) -> np.ndarray:
    """Each edge's share of the edges' total car-lane length (empty for no edges)."""
    lane_m = np.array([max(e.getLength(), 1.0) * max(_car_lanes(e), 1) for e in edges])
    return lane_m / lane_m.sum() if len(edges) else lane_m


def car_lane_km(net: Any) -> float:
    """Total length of the lanes open to passenger cars, in km (internal junction lanes excluded)."""
    return sum(e.getLength() * _car_lanes(e) for e in net.getEdges(withInternal=False)) / 1000.0


def initial_by_density(net: Any, per_lane_km: float) -> int:
    """The number of t = 0 trips that ``per_lane_km`` vehicles per km of car lane put on ``net``."""
    return int(round(per_lane_km * car_lane_km(net))) if per_lane_km > 0 else 0


def write_demand(scn: Scenario, net_file: Path, seed: int, ego_route: tuple[str, ...]) -> Path:
    """Write the routes file (vTypes, ego, random trips, flows) for one episode; returns its path.

    Random trips use a numpy Generator seeded with ``seed`` (exponential gaps of mean
    ``period_s``, edge pairs weighted by length with fringe edges preferred); SUMO routes them at
    insertion and drops unreachable pairs (``--ignore-route-errors``).
    """
    where = f"scenario {scn.name!r}"
    seed = check_seed(seed, where, "episode seed")
    d = scn.demand
    check_demand_size(d, scn.duration_s, where)  # a Scenario made in code is held to the file's limits
    net = read_net(net_file)
    n_density = initial_by_density(net, d.initial_per_lane_km)
    if d.initial_vehicles + n_density > MAX_VEHICLES:
        raise ScenarioError(
            f"{where}: demand.initial_per_lane_km {d.initial_per_lane_km:g} puts {n_density} vehicles on "
            f"{net_file.name} ({car_lane_km(net):.0f} km of car lanes), more than the {MAX_VEHICLES} one "
            "episode may hold; lower it"
        )
    rng = np.random.default_rng([seed, 0x5EED])
    lines = ['<?xml version="1.0" encoding="UTF-8"?>\n<routes>\n']
    lines.append(
        _vtype_xml("egoType", EGO_VTYPE, 0.0).replace(
            " sigma=", ' color="1,0,0" speedFactor="1" sigma='
        )
    )
    for vid, params in VTYPES.items():
        lines.append(_vtype_xml(vid, params, d.sigma))
    lines.append(f'    <route id="egoRoute" edges="{" ".join(ego_route)}"/>\n')
    lines.append(
        f'    <vehicle id="{EGO_ID}" type="egoType" route="egoRoute" depart="0" '
        f'departLane={quoteattr(scn.ego.depart_lane)} departPos="{scn.ego.depart_pos_m}" '
        f'departSpeed="{scn.ego.depart_speed_mps}"/>\n'
    )
    types = [t for t, _ in d.vehicle_mix]
    probs = np.array([w for _, w in d.vehicle_mix])
    probs = probs / probs.sum()
    cands = {t: _trip_edges(net, VTYPES[t][0], d.fringe_factor) for t in types}
    # density trips start on an edge drawn by its car-lane length (vehicles per lane-km)
    lane_w = {t: _lane_length_weights(e) for t, (e, _, _) in cands.items()} if d.initial_per_lane_km > 0 else {}
    trips: list[tuple[float, str]] = []

    def add_trip(k: int, depart: float, initial: bool, by_length: bool = False) -> None:
        vt = types[int(rng.choice(len(types), p=probs))]
        edges, w_from, w_to = cands[vt]
        if len(edges) < 2:
            return
        if by_length:
            a = int(rng.choice(len(edges), p=lane_w[vt]))
        else:
            a = int(rng.choice(len(edges), p=w_from if not initial else None))
        b = int(rng.choice(len(edges), p=w_to))
        if a == b:
            b = (b + 1) % len(edges)
        pos = 'departPos="random_free" ' if initial else ""
        trips.append(
            (
                depart,
                (
                    f'    <trip id="bg{k}" type="{vt}" depart="{depart:.2f}" from="{edges[a].getID()}" '
                    f'to="{edges[b].getID()}" departLane="best" {pos}departSpeed="max"/>\n'
                ),
            )
        )

    k = 0
    for _ in range(d.initial_vehicles):
        add_trip(k, 0.0, True)
        k += 1
    for _ in range(n_density):
        add_trip(k, 0.0, True, by_length=True)
        k += 1
    if d.period_s is not None:
        # Bounded: the gaps are drawn until the end of the episode, never past _LOOP_GUARD trips
        # (an endless duration used to loop here forever).
        end_s, n_random = scn.duration_s + 1.0, 0
        t = float(rng.exponential(d.period_s))
        while t < end_s:
            _check_count(n_random, "random trips", where)
            add_trip(k, t, False)
            k += 1
            n_random += 1
            t += float(rng.exponential(d.period_s))
    if d.pedestrian_period_s is not None:
        trips += _pedestrian_walks(net, scn.duration_s, d.pedestrian_period_s, rng, where)
    # SUMO wants the file sorted by departure; the stable sort keeps generation order for ties.
    lines += [text for _, text in sorted(trips, key=lambda x: x[0])]
    for i, f in enumerate(d.flows):
        end = f.end_s if f.end_s is not None else scn.duration_s + 1.0
        lines.append(
            f'    <flow id="flow{i}" type="{f.vtype}" begin="{f.begin_s}" end="{end}" from="{f.from_edge}" '
            f'to="{f.to_edge}" vehsPerHour="{f.vehs_per_hour}" departLane={quoteattr(f.depart_lane)} '
            f"departSpeed={quoteattr(f.depart_speed)}/>\n"
        )
    lines.append("</routes>\n")
    text = "".join(lines)
    key = hashlib.sha256(text.encode()).hexdigest()[:16]
    out = cache_path("demand", f"{scn.name}-{seed}-{key}.rou.xml")
    if not out.is_file():
        with tempfile.NamedTemporaryFile("w", dir=out.parent, delete=False, suffix=".tmp") as fh:
            fh.write(text)
        Path(fh.name).replace(out)
    return out


#: The loops that draw random trips and walks stop here at the latest (check_demand_size keeps
#: the expected count at MAX_VEHICLES, so only a Scenario that slipped past it gets this far).
_LOOP_GUARD = 2 * MAX_VEHICLES


def _check_count(n: int, what: str, where: str) -> None:
    if n >= _LOOP_GUARD:
        raise ScenarioError(
            f"{where}: more than {_LOOP_GUARD} {what} in one episode; raise the period or shorten duration_s"
        )


def _pedestrian_walks(
    net: Any, duration_s: float, period_s: float, rng: np.random.Generator, where: str = "scenario"
) -> list[tuple[float, str]]:
    """Random person trips between sidewalk edges (SUMO routes the walk)."""
    walk = sorted(
        (
            e
            for e in net.getEdges(withInternal=False)
            if e.getFunction() == "" and e.allows("pedestrian")
        ),
        key=lambda e: e.getID(),
    )
    if len(walk) < 2:
        return []
    out, t, k = [], float(rng.exponential(period_s)), 0
    while t < duration_s:
        _check_count(k, "pedestrian walks", where)
        a, b = rng.choice(len(walk), size=2, replace=False)
        out.append(
            (
                t,
                (
                    f'    <person id="ped{k}" depart="{t:.2f}"><personTrip from="{walk[int(a)].getID()}" '
                    f'to="{walk[int(b)].getID()}"/></person>\n'
                ),
            )
        )
        k += 1
        t += float(rng.exponential(period_s))
    return out
