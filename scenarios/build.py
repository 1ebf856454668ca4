"""Building the road network SUMO needs (cached) and routes on it.

Built networks live under the user cache dir (``$BEVCAR_CACHE_DIR``, else
``$XDG_CACHE_HOME/bevcar-testbed``, else ``~/.cache/bevcar-testbed``) in a folder named by a hash of
the sources, the options and the SUMO version, so nothing generated lands in the repository and
a changed source rebuilds automatically. The demand file of an episode is written by
:mod:`scenarios.demand`.
"""

from __future__ import annotations

import errno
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

from bevcontract.errors import ScenarioError, UsageError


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


#: The longest file name (one path component, in bytes) the cache writes; most file systems
#: allow 255.
MAX_NAME_BYTES = 255
#: Linux's limit on a whole path (PATH_MAX, the terminating NUL included).
MAX_PATH_BYTES = 4096


def cache_dir() -> Path:
    """Root of the build cache (created on demand).

    A path that cannot be the cache (a file, a dangling or looping symbolic link, a folder that is
    not writable, a name too long for the file system) raises UsageError naming the problem and
    the variable to change, before anything is built.
    """
    root = os.environ.get("BEVCAR_CACHE_DIR")
    if root:
        path, origin = Path(root).expanduser(), "BEVCAR_CACHE_DIR"
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        path = (Path(xdg) if xdg else Path.home() / ".cache") / "bevcar-testbed"
        origin = "XDG_CACHE_HOME" if xdg else "the default"
    return _ensure_folder(path, f"the build cache folder {str(path)!r} ({origin})")


_FIX = "set BEVCAR_CACHE_DIR to a writable folder (new or existing)"


def _folder_problem(path: Path) -> str | None:
    """Why ``path`` cannot be (or become) a writable folder (``"is a file"``, ...), or None."""
    if len(os.fsencode(str(path))) >= MAX_PATH_BYTES:
        return f"is {len(os.fsencode(str(path)))} bytes long, longer than the {MAX_PATH_BYTES - 1} a path may be"
    for part in path.parts:
        size = len(os.fsencode(part))
        if size > MAX_NAME_BYTES:
            return f"has a name of {size} bytes, longer than the {MAX_NAME_BYTES} a file system allows"
    # the nearest part of the path that exists (as a folder, a file or a link) decides
    for p in (path, *path.parents):
        if not os.path.lexists(p):
            continue
        lead = "is" if p == path else f"lies under {str(p)!r}, which is"
        if os.path.islink(p):
            try:
                os.stat(p)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    return f"{lead} a symbolic link loop (following it leads back to itself)"
                return f"{lead} a dangling symbolic link (to {os.readlink(p)!r}, which does not exist)"
        if not p.is_dir():
            return f"{lead} a file, not a folder"
        if not os.access(p, os.W_OK | os.X_OK):
            return f"{lead} not writable"
        return None
    return None


def _ensure_folder(path: Path, what: str) -> Path:
    """Create ``path`` as a folder; any reason it cannot be one is a one-line UsageError."""
    problem = _folder_problem(path)
    if problem is None:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a race, a read-only file system, a quota, ...
            problem = _folder_problem(path) or f"cannot be created ({exc.strerror or exc})"
    if problem is not None:
        raise UsageError(f"{what} {problem}; {_FIX}")
    return path


#: The longest scenario name (UTF-8 bytes): cache file names add the seed and a hash to it.
MAX_SCENARIO_NAME_BYTES = 128


def _unsafe_parts(text: str) -> str | None:
    """What makes ``text`` unfit as one file name inside the cache, or None."""
    bad = [c for c in ("/", "\\", "..", "\0") if c in text]
    if bad:
        return "holds " + ", ".join(repr(c) for c in bad)
    if not text.strip():
        return "is empty"
    return None


def check_cache_name(name: str, what: str = "scenario name") -> str:
    """``name`` if it can go into file names inside the cache; ScenarioError otherwise.

    A scenario's ``name`` (chosen by its file) ends up in cache file names, so a name with a path
    separator or ``..`` could write outside the cache folder.
    """
    text = str(name)
    problem = _unsafe_parts(text)
    if problem is not None:
        raise ScenarioError(
            f"{what} {text!r} {problem}; it is used in file names inside the build cache, so "
            "write a plain name without '/', '\\' or '..'"
        )
    size = len(text.encode())
    if size > MAX_SCENARIO_NAME_BYTES:
        raise ScenarioError(
            f"{what} {text[:40] + '...'!r} is {size} bytes long; it is used in file names inside "
            f"the build cache, so keep it to {MAX_SCENARIO_NAME_BYTES} bytes"
        )
    return text


def cache_path(*parts: str) -> Path:
    """The cache file ``cache_dir()/parts[0]/.../parts[-1]``, its folder created and checked.

    Every part must be one plain file name, and the resolved path must lie inside the resolved
    cache folder (a symbolic link inside the cache that points out of it is refused), so no name
    can make the cache write elsewhere.
    """
    root = cache_dir()
    for part in parts:
        problem = _unsafe_parts(part)
        if problem is not None:
            raise ScenarioError(
                f"cache file name {part!r} {problem}; the names that go into it (the scenario name) "
                "must be plain names without '/', '\\' or '..'"
            )
        size = len(os.fsencode(part))
        if size > MAX_NAME_BYTES:
            raise ScenarioError(
                f"cache file name {part[:40] + '...'!r} is {size} bytes, longer than the "
                f"{MAX_NAME_BYTES} a file system allows; use a shorter scenario name"
            )
    path = root.joinpath(*parts)
    _ensure_folder(path.parent, f"the build cache folder {str(path.parent)!r}")
    real_root = Path(os.path.realpath(root))
    real = Path(os.path.realpath(path))
    if real_root not in real.parents:
        raise UsageError(
            f"cache file {str(path)!r} resolves to {str(real)!r}, outside the build cache folder "
            f"{str(real_root)!r} (a symbolic link inside the cache points out of it); remove the "
            "link or " + _FIX
        )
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
    net = cache_path("nets", network_key(spec), "net.net.xml")
    out_dir = net.parent
    if net.is_file():
        return net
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
