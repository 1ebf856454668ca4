"""The ego's route as geometry: the reference path in the world and the view of it ahead of the ego.

Why: the route and its reference path are privileged simulator data that both backends (SUMO,
highway-env) provide and the closed loop consumes: progress, route completion and off-route
distance are measured along :class:`RoutePath`, and the planner reads :class:`RouteView` (the
path ahead in the ego frame, sampled every :data:`SLICE_M`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcontract.errors import ScenarioError
from bevcontract.values import ArrayFieldsEq

#: Slice length along the path (m): the sampling of RoutePath and RouteView.
SLICE_M = 0.5
#: How far past the route end the path is extended, and how much of it a RouteView shows (m).
_AHEAD_M = 80.0


@dataclass(frozen=True, eq=False)
class RouteView(ArrayFieldsEq):
    """Privileged route input, in the ego frame (x forward, y left, metres, rear-axle origin).

    Attributes:
        path_ego_xy_m: (K, 2) reference path points from the ego's projection onto the route,
            spaced SLICE_M apart along the path.
        speed_limit_mps: the lane speed limit (IDM v0).
        stop_at_m: path distance (from the rear axle) of the junction entry where the ego must
            stop (red / yellow signal or stop sign), None when no stop is required.
        remaining_m: remaining route length.
        pedestrian_at_m: path distance (from the rear axle) of the nearest pedestrian on a
            crossing in the ego's path ahead, None when there is none. Privileged: BEVCar does
            not segment pedestrians, so they reach the planner only this way.
    """

    path_ego_xy_m: NDArray[np.float64]
    speed_limit_mps: float
    stop_at_m: float | None = None
    remaining_m: float = math.inf
    yield_at_m: float | None = None
    conflict_ego_xy_m: tuple[float, float] | None = None
    junction_zones_m: tuple[tuple[float, float], ...] = ()
    pedestrian_at_m: float | None = None


@dataclass
class RouteJunction:
    """A junction entry on the route: where a stop may be required."""

    s_m: float
    tls_id: str
    link_index: int
    stop_sign: bool
    minor: bool = False
    length_m: float = 0.0


class RoutePath:
    """The ego's reference path: a world-frame polyline with arc length, speed limits and junctions.

    Why: route and reference path are privileged simulator data; progress, route completion and
    off-route distance are measured against it.
    """

    def __init__(
        self,
        xy_m: NDArray[np.float64],
        speed_mps: NDArray[np.float64],
        lane_width_m: float,
        junctions: list[RouteJunction] | None = None,
        end_s_m: float | None = None,
    ) -> None:
        xy = np.asarray(xy_m, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
        xy, sp = xy[keep], np.asarray(speed_mps, dtype=np.float64)[keep]
        seglen = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seglen)])
        self.length_m = float(end_s_m if end_s_m is not None else s[-1])
        # resample at SLICE_M and extend straight past the end so lookahead always works
        ext = xy[-1] + (xy[-1] - xy[-2]) / max(seglen[-1], 1e-9) * _AHEAD_M
        xy = np.vstack([xy, ext])
        sp = np.append(sp, sp[-1])
        s = np.append(s, s[-1] + _AHEAD_M)
        self.s_m = np.arange(0.0, s[-1], SLICE_M)
        self.xy_m = np.stack(
            [np.interp(self.s_m, s, xy[:, 0]), np.interp(self.s_m, s, xy[:, 1])], 1
        )
        self.speed_mps = np.interp(self.s_m, s, sp)
        self.lane_width_m = float(lane_width_m)
        self.junctions = sorted(junctions or [], key=lambda j: j.s_m)
        self._hint = 0

    def project(self, xy: NDArray[np.floating]) -> tuple[float, float]:
        """(s, signed lateral offset, left positive) of a world point, searching near the last hit."""
        p = np.asarray(xy, dtype=np.float64)
        lo = max(0, self._hint - 40)
        hi = min(len(self.s_m), self._hint + 200)
        d2 = np.sum((self.xy_m[lo:hi] - p) ** 2, axis=1)
        j = lo + int(np.argmin(d2))
        if d2[j - lo] > 25.0:  # lost: global search
            d2 = np.sum((self.xy_m - p) ** 2, axis=1)
            j = int(np.argmin(d2))
        self._hint = j
        j1 = min(j, len(self.s_m) - 2)
        a, b = self.xy_m[j1], self.xy_m[j1 + 1]
        t = b - a
        seg = float(np.hypot(*t))
        t = t / max(seg, 1e-9)
        rel = p - a
        u = float(min(max(rel @ t, -SLICE_M), SLICE_M * 2))  # scalar: no np.clip
        lat = float(t[0] * rel[1] - t[1] * rel[0])
        return float(self.s_m[j1] + u), lat

    def cut_at(self, end_s_m: float) -> RoutePath:
        """This path with the route ending at arc length ``end_s_m`` (never past its own end).

        Why: a scenario's route (``ego.route_length_m``) may stop short of where its edges do, so
        that one long network holds a route a driver can finish within the episode. The geometry
        past the end stays, so lookahead and perception work up to the last metre.
        """
        out = copy.copy(self)
        out.length_m = float(min(self.length_m, max(0.0, end_s_m)))
        out._hint = 0
        return out

    def reset_hint(self) -> None:
        """Forget the last projection (a new episode starts anywhere on the path)."""
        self._hint = 0

    def view(
        self, world_T_ego: NDArray[np.floating], s_ego_m: float, stop_at_m: float | None
    ) -> RouteView:
        """The route ahead of the ego in its frame (RouteView for the planner)."""
        j0 = int(min(max(np.searchsorted(self.s_m, s_ego_m), 0), len(self.s_m) - 1))
        j1 = min(len(self.s_m), j0 + int(_AHEAD_M / SLICE_M))
        pts = self.xy_m[j0:j1]
        m = np.asarray(world_T_ego, dtype=np.float64)
        rel = pts - m[:2, 3]
        ego_xy = rel @ m[:2, :2]  # R^T (p - t)
        # start at the ego's own projection so that slice k lies k * SLICE_M ahead
        ego_xy = (
            np.vstack([[0.0, 0.0], ego_xy[ego_xy[:, 0] > 0.0]]) if len(ego_xy) else np.zeros((1, 2))
        )
        d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ego_xy, axis=0), axis=1))])
        if d[-1] < SLICE_M:
            ego_xy = np.array([[0.0, 0.0], [SLICE_M, 0.0]])
            d = np.array([0.0, SLICE_M])
        ss = np.arange(0.0, d[-1], SLICE_M)
        path = np.stack([np.interp(ss, d, ego_xy[:, 0]), np.interp(ss, d, ego_xy[:, 1])], 1)
        return RouteView(
            path, float(self.speed_mps[j0]), stop_at_m, max(0.0, self.length_m - s_ego_m)
        )


def _lanes_keeping_lane(
    net: Any, route_edges: tuple[str, ...], start_lane_index: int, car_lanes: Any
) -> tuple[list[Any], list[Any]] | None:
    """Lanes (and connections) that stay in the ego's start lane wherever a connection allows.

    Why: the planner makes no lane changes, so a path that starts in another lane than the ego
    (on a motorway: the right lane under an ego departing in the middle one) puts it off route
    from its first metre. None when some lane on the way has no connection to the next edge
    (a turn lane is needed); the caller then plans the lanes backwards from the route end.
    """
    lanes = car_lanes(route_edges[0])
    if not lanes:
        return None
    cur = min(lanes, key=lambda ln: abs(ln.getIndex() - start_lane_index))
    chosen, conns = [cur], []
    for nxt in route_edges[1:]:
        cands = [c for c in cur.getOutgoing() if c.getTo().getID() == nxt and c.getToLane().allows("passenger")]
        if not cands:
            return None
        c = min(cands, key=lambda c: abs(c.getToLane().getIndex() - cur.getIndex()))
        conns.append(c)
        cur = c.getToLane()
        chosen.append(cur)
    return chosen, [*conns, None]


def sumo_route_path(net: Any, route_edges: tuple[str, ...], start_lane_index: int) -> RoutePath:
    """RoutePath along SUMO lanes of ``route_edges`` (internal junction lanes included).

    Lanes are chosen backwards so each connects to the next edge's chosen lane; on the first
    edge the allowed lane nearest the ego's start lane is taken (a lateral shift, not a lane
    change manoeuvre).
    """

    def car_lanes(eid: str) -> list[Any]:
        return [ln for ln in net.getEdge(eid).getLanes() if ln.allows("passenger")]

    n = len(route_edges)
    straight = _lanes_keeping_lane(net, route_edges, start_lane_index, car_lanes)
    chosen: list[Any] = [None] * n
    lanes_last = car_lanes(route_edges[-1])
    chosen[-1] = (
        lanes_last[min(len(lanes_last) - 1, max(0, start_lane_index - 1))]
        if n == 1
        else lanes_last[0]
    )
    conn_to_next: list[Any] = [None] * n
    for k in range(n - 2, -1, -1):
        cands = []
        for ln in car_lanes(route_edges[k]):
            for c in ln.getOutgoing():
                if c.getTo().getID() == route_edges[k + 1]:
                    cands.append((ln, c))
        if not cands:
            raise ScenarioError(
                f"route edge {route_edges[k]!r} has no car lane leading to {route_edges[k + 1]!r}; "
                "check the route against the network's connections"
            )
        target_ids = {ln.getID() for ln in car_lanes(route_edges[k + 1])}
        pref = [(ln, c) for ln, c in cands if c.getToLane().getID() == chosen[k + 1].getID()]
        pool = pref or [(ln, c) for ln, c in cands if c.getToLane().getID() in target_ids] or cands
        if k == 0:
            ln, c = min(pool, key=lambda lc: abs(lc[0].getIndex() - start_lane_index))
        else:
            ln, c = pool[0]
        chosen[k], conn_to_next[k] = ln, c
        if not pref:
            chosen[k + 1] = c.getToLane()
    if straight is not None:
        chosen, conn_to_next = straight
    xy: list[tuple[float, float]] = []
    speed: list[float] = []
    junctions: list[RouteJunction] = []
    s_acc = 0.0

    def add(shape: list[tuple[float, ...]], v: float) -> None:
        nonlocal s_acc
        for p in shape:
            if xy:
                s_acc += math.hypot(p[0] - xy[-1][0], p[1] - xy[-1][1])
            xy.append((float(p[0]), float(p[1])))
            speed.append(v)

    widths = []
    for k in range(n):
        ln = chosen[k]
        widths.append(ln.getWidth())
        add(ln.getShape(), ln.getSpeed())
        c = conn_to_next[k]
        if c is not None:
            node_type = net.getEdge(route_edges[k]).getToNode().getType()
            state = c.getState() if hasattr(c, "getState") else ""
            junctions.append(
                RouteJunction(
                    s_acc,
                    c.getTLSID() or "",
                    int(c.getTLLinkIndex()),
                    node_type in ("priority_stop", "allway_stop"),
                    state in ("m", "=", "s", "w"),
                )
            )
            via = c.getViaLaneID()
            s_before = s_acc
            if via:
                try:
                    add(net.getLane(via).getShape(), ln.getSpeed())
                except (KeyError, AttributeError):
                    pass
            junctions[-1].length_m = s_acc - s_before
    return RoutePath(np.array(xy), np.array(speed), float(np.mean(widths)), junctions)
