"""Building the road network SUMO needs (cached) and routes on it.

Built networks live under the user cache dir (``$BEVCAR_CACHE_DIR``, else
``$XDG_CACHE_HOME/bevcar-testbed``, else ``~/.cache/bevcar-testbed``) in a folder named by a hash of
the sources, the options and the SUMO version, so nothing generated lands in the repository and
a changed source rebuilds automatically. The demand file of an episode is written by
:mod:`scenarios.demand`.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import subprocess
import xml.sax
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import sumo
import sumolib

from bevcar.contract.errors import ScenarioError


@dataclass(frozen=True)
class NetworkSpec:
    """Where the road network comes from.

    Attributes:
        kind: "file" (a ready .net.xml / .net.xml.gz), "plain" (nod/edg/con XML built with
            netconvert), "netgenerate" (options passed to netgenerate), or "highway-env" (a
            suite entry of the highway-env backend, which has no SUMO network).
        files: the source files ("file": the net; "plain": nodes, edges[, connections[, types]]).
        file_roles: netconvert option per file for "plain" (e.g. "--node-files").
        options: extra netconvert / netgenerate options as (name without dashes, value) pairs.
        additional: SUMO additional files (e.g. parking polygons / parkingAreas) loaded with the net.
    """

    kind: str
    files: tuple[Path, ...] = ()
    file_roles: tuple[str, ...] = ()
    options: tuple[tuple[str, str], ...] = ()
    additional: tuple[Path, ...] = ()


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
    if spec.kind == "highway-env":
        raise ScenarioError(
            "a highway-env scenario has no SUMO network; run it through the closed loop "
            "(sim.closedloop.env.SumoDriveEnv('highway-env:<name>'))"
        )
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
    try:
        net = sumolib.net.readNet(path, withInternal=True, withPedestrianConnections=True)
    except (xml.sax.SAXException, KeyError, ValueError, IndexError) as exc:
        # sumolib's SAX handler fails deep inside on a non-network file; name the file instead.
        raise ScenarioError(
            f"{path}: not a readable SUMO network ({type(exc).__name__}: {exc}); pass a .net.xml "
            "written by netconvert / netgenerate"
        ) from None
    if not net.getEdges(withInternal=False):
        raise ScenarioError(
            f"{path}: the file has no road edges; is it a SUMO network (.net.xml, root <net>)?"
        )
    return net


def read_net(path: Path) -> Any:
    """The sumolib Net of ``path`` (with internal and pedestrian elements), memoised per file version.

    Raises ScenarioError when the file is missing or not a SUMO network.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"network file not found: {path}")
    return _read_net_cached(str(path), path.stat().st_mtime_ns)


# --- routes ---------------------------------------------------------------------------------------


def is_drivable(edge: Any, vclass: str = "passenger") -> bool:
    """Whether ``edge`` is a normal (not internal / crossing) edge that ``vclass`` may use."""
    return edge.getFunction() == "" and edge.allows(vclass)


def check_route(net: Any, route: tuple[str, ...], where: str) -> None:
    """Raise ScenarioError unless ``route`` is a chain of existing, connected, car-drivable edges."""
    for i, eid in enumerate(route):
        if not net.hasEdge(eid):
            raise ScenarioError(f"{where}: unknown edge {eid!r} (position {i})")
        if not is_drivable(net.getEdge(eid)):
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
    dirs: tuple[str, ...] = (),
) -> tuple[str, ...]:
    """A random connected route of at least ``length_m`` (avoiding U-turns), or the longest found.

    The first edge is at least ``min_start_edge_m`` long (where the net has such edges) so that the
    ego can be inserted at its departure position. ``dirs`` (SUMO connection directions, e.g.
    ``("s", "r")``): only turns with one of these directions are taken; empty = any.
    """
    drivable = sorted(
        (e for e in net.getEdges(withInternal=False) if is_drivable(e)), key=lambda e: e.getID()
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
                (
                    e
                    for e, conns in edge.getOutgoing().items()
                    if is_drivable(e)
                    and e.getID() not in seen
                    and (not dirs or any(c.getDirection() in dirs for c in conns))
                ),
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
