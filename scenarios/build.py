"""Building what SUMO needs from a Scenario: the network (cached), the demand file and the ego route.

Built networks live under the user cache dir (``$BEVCAR_CACHE_DIR``, else
``$XDG_CACHE_HOME/bevcar-testbed``, else ``~/.cache/bevcar-testbed``) in a folder named by a hash of
the sources, the options and the SUMO version, so nothing generated lands in the repository and
a changed source rebuilds automatically.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import subprocess
import tempfile
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from scenarios.spec import NetworkSpec, Scenario, ScenarioError

#: Background vehicle types: (vClass, length_m, width_m, height_m, max_speed_mps, accel_mps2,
#: decel_mps2). Extents follow typical European vehicles (nuScenes car ~4.6 x 1.9 m).
VTYPES: dict[str, tuple[str, float, float, float, float, float, float]] = {
    "car": ("passenger", 4.6, 1.85, 1.5, 50.0, 2.6, 4.5),
    "van": ("delivery", 5.6, 2.05, 2.3, 38.0, 2.0, 4.0),
    "truck": ("truck", 9.5, 2.5, 3.4, 25.0, 1.3, 4.0),
    "bus": ("bus", 12.0, 2.55, 3.2, 25.0, 1.2, 4.0),
    "motorcycle": ("motorcycle", 2.2, 0.9, 1.5, 45.0, 4.0, 7.0),
    "bicycle": ("bicycle", 1.75, 0.65, 1.7, 6.0, 1.2, 3.0),
}
#: The ego: a Renault Zoe (nuScenes' data-collection car).
EGO_VTYPE: tuple[str, float, float, float, float, float, float] = (
    "passenger",
    4.084,
    1.73,
    1.56,
    50.0,
    3.0,
    6.0,
)
EGO_ID = "ego"


def cache_dir() -> Path:
    """Root of the build cache (created on demand)."""
    root = os.environ.get("BEVCAR_CACHE_DIR")
    if root:
        path = Path(root)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        path = (Path(xdg) if xdg else Path.home() / ".cache") / "bevcar-testbed"
    path.mkdir(parents=True, exist_ok=True)
    return path


def sumo_home() -> Path:
    """The SUMO installation of the eclipse-sumo wheel (also exported as SUMO_HOME if unset)."""
    import sumo

    os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    """Path of a SUMO executable (netconvert, netgenerate, sumo) shipped in the wheel."""
    path = sumo_home() / "bin" / name
    if not path.exists() and (path.with_suffix(".exe")).exists():
        path = path.with_suffix(".exe")
    if not path.exists():
        raise FileNotFoundError(
            f"SUMO binary {name!r} not found under {path.parent}; is eclipse-sumo installed?"
        )
    return path


def sumo_version() -> str:
    """Version of the eclipse-sumo wheel (part of every cache key)."""
    try:
        return metadata.version("eclipse-sumo")
    except metadata.PackageNotFoundError:
        return "unknown"


def _hash_files(h: Any, files: tuple[Path, ...]) -> None:
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())


def network_key(spec: NetworkSpec) -> str:
    """Content hash of a network's sources, options and the SUMO version."""
    h = hashlib.sha256()
    h.update(f"{spec.kind}|{spec.file_roles}|{spec.options}|{sumo_version()}".encode())
    _hash_files(h, spec.files)
    return h.hexdigest()[:20]


def build_network(spec: NetworkSpec) -> Path:
    """Return the .net.xml for ``spec``, running netconvert / netgenerate once per content hash."""
    if spec.kind == "file":
        return spec.files[0]
    out_dir = cache_dir() / "nets" / network_key(spec)
    net = out_dir / "net.net.xml"
    if net.is_file():
        return net
    out_dir.mkdir(parents=True, exist_ok=True)
    opts = [a for name, value in spec.options for a in (f"--{name}", value)]
    if spec.kind == "plain":
        cmd = [str(sumo_binary("netconvert"))]
        for role, f in zip(spec.file_roles, spec.files):
            cmd += [role, str(f)]
    elif spec.kind == "netgenerate":
        cmd = [str(sumo_binary("netgenerate"))]
    else:
        raise ScenarioError(
            f"unknown network kind {spec.kind!r}; allowed: file, plain, netgenerate"
        )
    # Build into a temporary name and rename, so that a killed build never leaves a half file.
    tmp = out_dir / f"tmp-{os.getpid()}.net.xml"
    cmd += opts + ["--no-warnings", "true", "-o", str(tmp)]
    proc = subprocess.run(
        cmd,
        check=False,
        capture_output=True,
        text=True,
        env={**os.environ, "SUMO_HOME": str(sumo_home())},
    )
    if proc.returncode != 0 or not tmp.is_file():
        raise ScenarioError(
            f"building the network failed ({Path(cmd[0]).name} exit {proc.returncode}): "
            f"{(proc.stderr or proc.stdout).strip()[-2000:]}\ncommand: {' '.join(cmd)}"
        )
    tmp.replace(net)
    return net


@lru_cache(maxsize=8)
def _read_net_cached(path: str, mtime_ns: int) -> Any:
    import sumolib

    return sumolib.net.readNet(path, withInternal=True, withPedestrianConnections=True)


def read_net(path: Path) -> Any:
    """The sumolib Net of ``path`` (with internal and pedestrian elements), memoised per file version."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"network file not found: {path}")
    return _read_net_cached(str(path), path.stat().st_mtime_ns)


# --- routes ---------------------------------------------------------------------------------------


def _drivable(edge: Any, vclass: str = "passenger") -> bool:
    return edge.getFunction() == "" and edge.allows(vclass)


def check_route(net: Any, route: tuple[str, ...], where: str) -> None:
    """Raise ScenarioError unless ``route`` is a chain of existing, connected, car-drivable edges."""
    for i, eid in enumerate(route):
        if not net.hasEdge(eid):
            raise ScenarioError(f"{where}: unknown edge {eid!r} (position {i})")
        if not _drivable(net.getEdge(eid)):
            raise ScenarioError(f"{where}: edge {eid!r} is not drivable by passenger cars")
    for a, b in itertools.pairwise(route):
        outgoing = [e.getID() for e in net.getEdge(a).getOutgoing() if e.getFunction() == ""]
        if b not in outgoing:
            raise ScenarioError(
                f"{where}: disconnected route: no connection from edge {a!r} to {b!r}; {a!r} leads to {sorted(outgoing)}"
            )


def random_route(
    net: Any,
    length_m: float,
    rng: np.random.Generator,
    max_tries: int = 50,
    min_start_edge_m: float = 20.0,
) -> tuple[str, ...]:
    """A random connected route of at least ``length_m`` (avoiding U-turns), or the longest found.

    The first edge is at least ``min_start_edge_m`` long (where the net has such edges) so that the
    ego can be inserted at its departure position.
    """
    drivable = sorted(
        (e for e in net.getEdges(withInternal=False) if _drivable(e)), key=lambda e: e.getID()
    )
    starts = [e for e in drivable if e.getLength() >= min_start_edge_m] or drivable
    if not starts:
        raise ScenarioError("the network has no edge that passenger cars may use")
    best: list[Any] = []
    best_len = -1.0
    for _ in range(max_tries):
        edge = starts[int(rng.integers(len(starts)))]
        route, total, seen = [edge], edge.getLength(), {edge.getID()}
        while total < length_m:
            nxt = sorted(
                (e for e in edge.getOutgoing() if _drivable(e) and e.getID() not in seen),
                key=lambda e: e.getID(),
            )
            no_uturn = [e for e in nxt if e.getToNode() != edge.getFromNode()]
            nxt = no_uturn or nxt
            if not nxt:
                break
            edge = nxt[int(rng.integers(len(nxt)))]
            route.append(edge)
            seen.add(edge.getID())
            total += edge.getLength()
        if total >= length_m:
            return tuple(e.getID() for e in route)
        if total > best_len:
            best, best_len = route, total
    return tuple(e.getID() for e in best)


# --- demand ---------------------------------------------------------------------------------------


def _vtype_xml(
    vid: str, params: tuple[str, float, float, float, float, float, float], sigma: float
) -> str:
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
        (e for e in net.getEdges(withInternal=False) if _drivable(e, vclass)),
        key=lambda e: e.getID(),
    )
    if not edges:
        return [], np.zeros(0), np.zeros(0)
    length = np.array([max(e.getLength(), 1.0) for e in edges])
    is_src = np.array([not any(_drivable(i, vclass) for i in e.getIncoming()) for e in edges])
    is_dst = np.array([not any(_drivable(o, vclass) for o in e.getOutgoing()) for e in edges])
    w_from = length * np.where(is_src, fringe_factor, 1.0)
    w_to = length * np.where(is_dst, fringe_factor, 1.0)
    return edges, w_from / w_from.sum(), w_to / w_to.sum()


def write_demand(scn: Scenario, net_file: Path, seed: int, ego_route: tuple[str, ...]) -> Path:
    """Write the routes file (vTypes, ego, random trips, flows) for one episode; returns its path.

    Random trips use a numpy Generator seeded with ``seed`` (exponential gaps of mean
    ``period_s``, edge pairs weighted by length with fringe edges preferred); SUMO routes them at
    insertion and drops unreachable pairs (``--ignore-route-errors``).
    """
    net = read_net(net_file)
    rng = np.random.default_rng([seed, 0x5EED])
    d = scn.demand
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
    trips: list[tuple[float, str]] = []

    def add_trip(k: int, depart: float, initial: bool) -> None:
        vt = types[int(rng.choice(len(types), p=probs))]
        edges, w_from, w_to = cands[vt]
        if len(edges) < 2:
            return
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
    if d.period_s is not None:
        t = float(rng.exponential(d.period_s))
        while t < scn.duration_s + 1.0:
            add_trip(k, t, False)
            k += 1
            t += float(rng.exponential(d.period_s))
    if d.pedestrian_period_s is not None:
        trips += _pedestrian_walks(net, scn.duration_s, d.pedestrian_period_s, rng)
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
    out = cache_dir() / "demand" / f"{scn.name}-{seed}-{key}.rou.xml"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=out.parent, delete=False, suffix=".tmp") as fh:
            fh.write(text)
        Path(fh.name).replace(out)
    return out


def _pedestrian_walks(
    net: Any, duration_s: float, period_s: float, rng: np.random.Generator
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
