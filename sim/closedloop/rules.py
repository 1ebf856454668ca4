"""Traffic rules of a closed-loop episode: collision, off-road, red light, stop signs, blocked, waits.

Why a module of its own: the environment (:mod:`sim.closedloop.env`) turns these verdicts into
rewards and episode ends, and the thresholds are part of the benchmark's definition, so they are
named once here. Distances are along the ego's reference path (``s``, metres); the ego position is
its front bumper (``front_s_m``) where a stop line matters and its rear axle otherwise.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

#: Signal characters (SUMO's ``getRedYellowGreenState``) that forbid entering the junction.
RED_SIGNALS: frozenset[str] = frozenset("rR")
#: Signal characters at which the ego must stop before the junction (red, yellow, off-blinking).
STOP_SIGNALS: frozenset[str] = frozenset("rRyYu")
#: Lateral distance beyond the lane edge (m) that counts as leaving the road.
OFFROAD_MARGIN_M = 1.0
#: Off-road is not judged this close (m, along the path) to a junction entry (turn geometry).
OFFROAD_JUNCTION_EXEMPT_M = 15.0
#: The route counts as completed this close (m) to its end.
ROUTE_END_MARGIN_M = 1.0
#: A stop at a stop sign counts within this distance of the line (m) below this speed (m/s).
STOP_SIGN_RADIUS_M = 5.0
STOP_SPEED_MPS = 0.1
#: Blocked: less than BLOCKED_MIN_PROGRESS_M of progress within BLOCKED_WINDOW_S, not counting
#: waits that a red signal or a stop sign requires.
BLOCKED_WINDOW_S = 30.0
BLOCKED_MIN_PROGRESS_M = 1.0
#: Below this speed (m/s) the ego counts as waiting when real traffic holds it (queue, give way).
WAIT_SPEED_MPS = 0.5
#: A real vehicle on the path within this distance (m) of the ego's front bumper queues it.
QUEUE_GAP_M = 12.0
#: At a give-way line: within this distance (m) of it, while a real vehicle moves faster than
#: WAIT_SPEED_MPS within YIELD_ZONE_RADIUS_M (m) of the conflict point.
GIVE_WAY_RADIUS_M = 6.0
YIELD_ZONE_RADIUS_M = 30.0


class Junction(Protocol):
    """What the rules read of a route junction (``sim.world.route.RouteJunction``)."""

    s_m: float
    tls_id: str
    link_index: int
    stop_sign: bool


def signal_char(junction: Junction, signals: Mapping[str, str]) -> str:
    """The junction's signal character for the ego's link ('' when unsignalled or unknown)."""
    if not junction.tls_id:
        return ""
    state = signals.get(junction.tls_id, "")
    return state[junction.link_index] if 0 <= junction.link_index < len(state) else ""


def red_light_crossings(
    junctions: Sequence[Junction], prev_front_s_m: float, front_s_m: float, signals_before: Mapping[str, str]
) -> int:
    """Signalled junction entries the front bumper passed this step while their signal was red."""
    return sum(
        1
        for j in junctions
        if prev_front_s_m < j.s_m <= front_s_m and signal_char(j, signals_before) in RED_SIGNALS
    )


def stop_sign_halts(junctions: Sequence[Junction], front_s_m: float, speed_mps: float) -> list[float]:
    """Path positions of stop signs at which the ego is standing (their stop is then done)."""
    if speed_mps >= STOP_SPEED_MPS:
        return []
    return [j.s_m for j in junctions if j.stop_sign and abs(j.s_m - front_s_m) < STOP_SIGN_RADIUS_M]


def is_offroad(
    lateral_offset_m: float, ego_width_m: float, lane_width_m: float, s_m: float, junctions: Sequence[Junction]
) -> bool:
    """The ego's side is more than OFFROAD_MARGIN_M beyond its lane edge, away from junctions."""
    beyond_m = abs(lateral_offset_m) - ego_width_m / 2.0 - lane_width_m / 2.0
    near_junction = any(abs(j.s_m - s_m) < OFFROAD_JUNCTION_EXEMPT_M for j in junctions)
    return beyond_m > OFFROAD_MARGIN_M and not near_junction


def route_completed(front_s_m: float, route_length_m: float, ego_active: bool) -> bool:
    """The ego's front bumper reached the route end (or the ego left the simulation at it).

    The front bumper, not the rear axle: a route often ends where the network does, and a body
    that has to cross the end before the episode counts as done leaves the drivable area.
    """
    return not ego_active or front_s_m >= route_length_m - ROUTE_END_MARGIN_M


class BlockedMonitor:
    """Progress over a sliding window; a required wait restarts the window."""

    def __init__(self, t_s: float, s_m: float) -> None:
        self._hist: deque[tuple[float, float]] = deque([(float(t_s), float(s_m))])

    def update(self, t_s: float, s_m: float, waiting: bool) -> bool:
        """Log the ego at (t, s); True when it has been blocked for a whole window."""
        if waiting:
            self._hist.clear()
        self._hist.append((float(t_s), float(s_m)))
        while len(self._hist) > 1 and self._hist[1][0] <= t_s - BLOCKED_WINDOW_S:
            self._hist.popleft()
        t_first, s_first = self._hist[0]
        return t_s - t_first >= BLOCKED_WINDOW_S - 1e-6 and s_m - s_first < BLOCKED_MIN_PROGRESS_M


def queued(
    path_ahead_xy_m: NDArray[np.floating], centres_xy_m: NDArray[np.floating], half_lane_m: float
) -> bool:
    """Whether a real vehicle stands on the ego's path ahead (a queue the ego must wait in).

    ``path_ahead_xy_m`` (K, 2): the reference path from the ego's front bumper to QUEUE_GAP_M
    ahead; ``centres_xy_m`` (N, 2): the other vehicles' box centres (world metres).
    """
    if len(path_ahead_xy_m) == 0 or len(centres_xy_m) == 0:
        return False
    d2 = np.sum((centres_xy_m[:, None, :] - path_ahead_xy_m[None, :, :]) ** 2, axis=2)  # (N, K)
    return bool(np.any(d2.min(axis=1) < half_lane_m**2))


def give_way_busy(
    conflict_xy_m: NDArray[np.floating], centres_xy_m: NDArray[np.floating], speeds_mps: NDArray[np.floating]
) -> bool:
    """Whether real traffic moves through the conflict zone of a give-way junction."""
    if len(centres_xy_m) == 0:
        return False
    near = np.sum((centres_xy_m - conflict_xy_m) ** 2, axis=1) < YIELD_ZONE_RADIUS_M**2
    return bool(np.any(near & (speeds_mps > WAIT_SPEED_MPS)))
