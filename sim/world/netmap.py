"""SUMO network geometry -> :class:`sim.world.state.StaticMap` with BEVCar's seven map classes.

The mapping (docs/sim-conventions.md, "SUMO geometry to the seven map classes"):

* drivable_area: vehicle lanes of each normal edge (centre line buffered by width/2, flat caps,
  unioned per edge) plus junction polygons (with their internal lanes) minus walking areas;
* walkway: sidewalk lanes (pedestrians but no cars) plus walking-area polygons;
* ped_crossing: crossing lanes buffered by width/2 (they overlap the drivable area, as in nuScenes);
* stop_line: a 0.6 m deep bar across each vehicle lane end (minus its stopOffset) that enters a
  signalised / stop-controlled junction or one with pedestrian crossings;
* lane_divider: left boundary of every vehicle lane of an edge except the leftmost;
* road_divider: left boundary of the leftmost vehicle lane of an edge that has an
  opposite-direction edge (once per pair);
* carpark_area: additional-file ``<poly type="parking...">`` shapes and ``<parkingArea>`` stalls.

Polygons are emitted hole-free (holes are cut open) because StaticMap holds plain rings. The
result is cached in memory and on disk per content hash of the network and additional files.
"""

from __future__ import annotations

import gzip
import hashlib
import os
import pickle
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon
from shapely.ops import split, substring, unary_union

from bevcontract.errors import ScenarioError
from scenarios.build import cache_dir, read_net
from sim.world.state import StaticMap

#: Vehicle classes whose lanes count as drivable road surface.
ROAD_VCLASSES: tuple[str, ...] = ("passenger", "bus", "truck", "delivery", "taxi", "emergency")
#: Junction types whose incoming lanes get stop lines (plus any junction with crossings).
STOP_LINE_JUNCTIONS: tuple[str, ...] = (
    "traffic_light",
    "traffic_light_right_on_red",
    "traffic_light_unregulated",
    "priority_stop",
    "allway_stop",
)
STOP_LINE_DEPTH_M = 0.6
_CACHE_VERSION = 5  # bump whenever the mapping below changes (invalidates disk caches)


def _is_road_lane(lane: Any) -> bool:
    return any(lane.allows(v) for v in ROAD_VCLASSES)


def _line(shape: Any) -> Any:
    pts = np.asarray(shape, dtype=np.float64)[:, :2]
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(pts, axis=0)) > 1e-6, axis=1)
    pts = pts[keep]
    if len(pts) < 2:
        return None
    return LineString(pts)


def _buffer_lane(shape: Any, width_m: float) -> Any:
    line = _line(shape)
    if line is None or line.length < 1e-3:
        return None
    return line.buffer(width_m / 2.0, cap_style="flat", join_style="mitre", mitre_limit=3.0)


def _split_holes(poly: Any, depth: int = 0) -> list[Any]:
    """Cut a polygon with holes into hole-free pieces (vertical cuts through each hole)."""
    if not poly.interiors:
        return [poly]
    if depth > 64:  # pathological geometry: keep the outline rather than recurse forever
        return [Polygon(poly.exterior)]
    hole = Polygon(poly.interiors[0])
    x = hole.representative_point().x
    ymin, ymax = poly.bounds[1] - 1.0, poly.bounds[3] + 1.0
    pieces = split(poly, LineString([(x, ymin), (x, ymax)]))
    out: list[Any] = []
    for piece in getattr(pieces, "geoms", [pieces]):
        if piece.geom_type == "Polygon" and piece.area > 1e-6:
            out.extend(_split_holes(piece, depth + 1))
    return out


def _polygons(geom: Any) -> list[NDArray[np.float64]]:
    """Hole-free exterior rings (K, 2) of any polygonal geometry (closing vertex dropped)."""
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        parts = [geom]
    elif hasattr(geom, "geoms"):
        parts = [g for g in geom.geoms if g.geom_type == "Polygon"]
    else:
        return []
    out = []
    for part in parts:
        for piece in _split_holes(part):
            ring = np.asarray(piece.exterior.coords, dtype=np.float64)[:-1, :2]
            if len(ring) >= 3 and piece.area > 1e-4:
                out.append(ring)
    return out


def _lines(geom: Any) -> list[NDArray[np.float64]]:
    if geom is None or geom.is_empty:
        return []
    parts = [geom] if geom.geom_type == "LineString" else [g for g in getattr(geom, "geoms", [])]
    return [
        np.asarray(p.coords, dtype=np.float64)[:, :2]
        for p in parts
        if p.geom_type == "LineString" and len(p.coords) >= 2
    ]


def _stop_offsets(net_file: Path) -> dict[str, float]:
    """Stop offsets (m) per edge id and per lane id, read from the net XML (sumolib skips them)."""
    opener = gzip.open if str(net_file).endswith(".gz") else open
    out: dict[str, float] = {}
    stack: list[str] = []
    with opener(net_file, "rb") as fh:
        for event, elem in ET.iterparse(fh, events=("start", "end")):
            if event == "start":
                if elem.tag in ("edge", "lane"):
                    stack.append(elem.get("id", ""))
                elif elem.tag == "stopOffset" and stack:
                    out[stack[-1]] = float(elem.get("value", 0.0))
            else:
                if elem.tag in ("edge", "lane"):
                    stack.pop()
                    if elem.tag == "edge":
                        elem.clear()
    return out


def _stop_line(shape: Any, width_m: float, offset_m: float) -> NDArray[np.float64] | None:
    line = _line(shape)
    if line is None or line.length < STOP_LINE_DEPTH_M + offset_m + 0.1:
        return None
    s_front = line.length - offset_m
    a = np.asarray(line.interpolate(s_front - STOP_LINE_DEPTH_M).coords[0])
    b = np.asarray(line.interpolate(s_front).coords[0])
    d = b - a
    n = np.linalg.norm(d)
    if n < 1e-6:
        return None
    d /= n
    left = np.array([-d[1], d[0]]) * width_m / 2.0
    return np.stack([a + left, b + left, b - left, a - left])


def _carparks_from_additional(files: tuple[Path, ...], net: Any) -> list[Any]:
    out: list[Any] = []
    for f in files:
        try:
            root = ET.parse(f).getroot()
        except (ET.ParseError, OSError) as exc:
            raise ScenarioError(
                f"{f}: not a readable SUMO additional file ({exc}); fix or remove it from "
                "the scenario's network.additional"
            ) from None
        for poly in root.iter("poly"):
            if "parking" not in poly.get("type", "").lower():
                continue
            pts = [tuple(float(v) for v in p.split(",")[:2]) for p in poly.get("shape", "").split()]
            if len(pts) >= 3:
                out.append(Polygon(pts).buffer(0))
        for pa in root.iter("parkingArea"):
            lane_id = pa.get("lane", "")
            try:
                lane = net.getLane(lane_id)
            except (KeyError, AttributeError):
                continue
            line = _line(lane.getShape())
            if line is None:
                continue
            start = float(pa.get("startPos", 0.0))
            end = float(pa.get("endPos", line.length))
            start, end = (
                (start + line.length if start < 0 else start),
                (end + line.length if end < 0 else end),
            )
            piece = substring(line, max(0.0, start), min(line.length, end))
            width = float(pa.get("width", 3.2))
            if piece.length < 0.5:
                continue
            # Stalls sit on the right of the lane (SUMO's road-side parking), beside its edge.
            side = piece.offset_curve(-(lane.getWidth() / 2.0 + width / 2.0))
            out.append(side.buffer(width / 2.0, cap_style="flat"))
    return out


def build_static_map(net_file: Path, additional: tuple[Path, ...] = ()) -> StaticMap:
    """Compute the StaticMap of a network (uncached; prefer :func:`static_map`).

    Raises ScenarioError when the network or an additional file cannot be read.
    """
    net = read_net(Path(net_file))
    offsets = _stop_offsets(net_file)
    drivable: list[NDArray[np.float64]] = []
    walkway: list[NDArray[np.float64]] = []
    crossing: list[NDArray[np.float64]] = []
    stop: list[NDArray[np.float64]] = []
    lane_div: list[NDArray[np.float64]] = []
    road_div: list[NDArray[np.float64]] = []

    walk_polys: dict[str, list[Any]] = {}
    internal_by_node: dict[str, list[Any]] = {}
    crossing_nodes = {
        e.getFromNode().getID()
        for e in net.getEdges(withInternal=True)
        if e.getFunction() == "crossing"
    }
    pair_done: set[tuple[str, str]] = set()
    for edge in sorted(net.getEdges(withInternal=True), key=lambda e: e.getID()):
        fn = edge.getFunction()
        if fn == "walkingarea":
            for lane in edge.getLanes():
                pts = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
                if len(pts) >= 3:
                    poly = Polygon(pts).buffer(0)
                    walk_polys.setdefault(edge.getFromNode().getID(), []).append(poly)
                    walkway += _polygons(poly)
        elif fn == "crossing":
            for lane in edge.getLanes():
                crossing += _polygons(_buffer_lane(lane.getShape(), lane.getWidth()))
        elif fn == "internal":
            node_id = edge.getFromNode().getID() if edge.getFromNode() is not None else ""
            for lane in edge.getLanes():
                if _is_road_lane(lane):
                    poly = _buffer_lane(lane.getShape(), lane.getWidth())
                    if poly is not None:
                        internal_by_node.setdefault(node_id, []).append(poly)
        elif fn == "":
            lanes = sorted(edge.getLanes(), key=lambda lane: lane.getIndex())
            road = [lane for lane in lanes if _is_road_lane(lane)]
            for lane in lanes:
                if (
                    not _is_road_lane(lane)
                    and lane.allows("pedestrian")
                    and not lane.allows("passenger")
                ):
                    walkway += _polygons(_buffer_lane(lane.getShape(), lane.getWidth()))
            if not road:
                continue
            # On-road bike lanes are road surface (nuScenes draws them as drivable area).
            bike = [
                lane
                for lane in lanes
                if not _is_road_lane(lane)
                and lane.allows("bicycle")
                and not lane.allows("pedestrian")
            ]
            pieces = [
                p
                for p in (_buffer_lane(lane.getShape(), lane.getWidth()) for lane in road + bike)
                if p is not None
            ]
            if pieces:
                drivable += _polygons(unary_union(pieces))
            for lane in road[:-1]:
                line = _line(lane.getShape())
                if line is not None:
                    lane_div += _lines(line.offset_curve(lane.getWidth() / 2.0))
            to_node = edge.getToNode()
            opposite = [
                e
                for e in edge.getFromNode().getIncoming()
                if e.getFromNode() == to_node
                and e.getFunction() == ""
                and any(_is_road_lane(x) for x in e.getLanes())
            ]
            key = tuple(sorted((edge.getFromNode().getID(), to_node.getID())))
            if opposite and key not in pair_done:
                pair_done.add(key)  # type: ignore[arg-type]
                line = _line(road[-1].getShape())
                if line is not None:
                    road_div += _lines(line.offset_curve(road[-1].getWidth() / 2.0))
            if to_node.getType() in STOP_LINE_JUNCTIONS or to_node.getID() in crossing_nodes:
                for lane in road:
                    off = offsets.get(lane.getID(), offsets.get(edge.getID(), 0.0))
                    bar = _stop_line(lane.getShape(), lane.getWidth(), off)
                    if bar is not None:
                        stop.append(bar)

    for node in sorted(net.getNodes(), key=lambda n: n.getID()):
        if node.getType() in ("dead_end", "internal"):
            continue
        if not any(
            e.getFunction() == "" and any(_is_road_lane(x) for x in e.getLanes())
            for e in node.getIncoming()
        ):
            continue  # rail-only or footpath-only junctions are no road surface
        parts = list(internal_by_node.get(node.getID(), []))
        shape = node.getShape()
        if shape is not None and len(shape) >= 3:
            parts.append(Polygon(np.asarray(shape, dtype=np.float64)[:, :2]).buffer(0))
        if not parts:
            continue
        geom = unary_union(parts)
        walks = walk_polys.get(node.getID())
        if walks:
            geom = geom.difference(unary_union(walks))
        drivable += _polygons(geom)

    carpark = [r for g in _carparks_from_additional(tuple(additional), net) for r in _polygons(g)]
    xmin, ymin, xmax, ymax = net.getBoundary()
    return StaticMap(
        drivable_area=tuple(drivable),
        carpark_area=tuple(carpark),
        ped_crossing=tuple(crossing),
        walkway=tuple(walkway),
        stop_line=tuple(stop),
        road_divider=tuple(road_div),
        lane_divider=tuple(lane_div),
        bounds_xy_m=(float(xmin), float(ymin), float(xmax), float(ymax)),
    )


def map_key(net_file: Path, additional: tuple[Path, ...] = ()) -> str:
    """Content hash of a network and its additional files (the StaticMap cache key)."""
    h = hashlib.sha256(f"netmap-v{_CACHE_VERSION}".encode())
    for f in (net_file, *additional):
        h.update(Path(f).read_bytes())
    return h.hexdigest()[:20]


@lru_cache(maxsize=8)
def _static_map_memo(key: str, net_file: str, additional: tuple[str, ...]) -> StaticMap:
    path = cache_dir() / "maps" / f"{key}.pkl"
    if path.is_file():
        try:
            with open(path, "rb") as fh:
                cached = pickle.load(fh)
            if isinstance(cached, StaticMap):
                return cached
        except (pickle.UnpicklingError, EOFError, AttributeError, TypeError, ImportError):
            pass  # a stale (written by another version's classes) or truncated cache entry: rebuild below
    smap = build_static_map(Path(net_file), tuple(Path(a) for a in additional))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        pickle.dump(smap, fh, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(path)
    return smap


def static_map(net_file: str | Path, additional: tuple[str | Path, ...] = ()) -> StaticMap:
    """The StaticMap of a network, cached per content hash (in memory and under the cache dir)."""
    net_file = Path(net_file)
    if not net_file.is_file():
        raise ScenarioError(f"network file not found: {net_file}")
    extra = tuple(Path(a) for a in additional)
    for a in extra:
        if not a.is_file():
            raise ScenarioError(f"additional file not found: {a}")
    return _static_map_memo(map_key(net_file, extra), str(net_file), tuple(str(a) for a in extra))
