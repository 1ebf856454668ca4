"""benchmarks/sidewalk_reliance: the 'sidewalks removed' networks keep the layout and lose only the sidewalks."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from scenarios import load_scenario
from scenarios.build import is_drivable, read_net

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "sidewalk_reliance.py"
_spec = importlib.util.spec_from_file_location("sidewalk_reliance", _PATH)
assert _spec is not None and _spec.loader is not None
swr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(swr)


def _sidewalk_edges(net) -> int:  # noqa: ANN001
    return sum(
        any(ln.allows("pedestrian") and not ln.allows("passenger") for ln in e.getLanes())
        for e in net.getEdges(withInternal=False)
        if is_drivable(e)
    )


def test_removing_sidewalks_keeps_the_roads() -> None:
    with_sw = load_scenario("procedural:grid:50001")
    without = load_scenario(f"{swr.PREFIX}:grid:50001")  # resolved through the registered prefix
    a, b = read_net(with_sw.net_file()), read_net(without.net_file())
    assert _sidewalk_edges(a) > 10 and _sidewalk_edges(b) == 0
    roads = lambda net: sorted(e.getID() for e in net.getEdges(withInternal=False) if is_drivable(e))  # noqa: E731
    assert roads(a) == roads(b)  # same layout, same edges
    assert without.demand == with_sw.demand and without.name == f"{swr.PREFIX}:grid:50001"
