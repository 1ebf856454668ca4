"""Scenario files: every shipped scenario loads, bad files fail with ScenarioError naming the problem."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import math

import numpy as np
import pytest
import sumo
import yaml

import scenarios
from bevcontract.errors import BoundaryError
from scenarios import (
    CutIn,
    LeadBrake,
    ScenarioError,
    SpawnLead,
    StoppedVehicle,
    list_scenarios,
    load_scenario,
    load_suite,
    scenario_from_net,
    suite_seeds,
)
from scenarios.build import build_network, network_key, read_net
from scenarios.events import EVENT_PARAMS
from scenarios.spec import HIGHWAY_ENV_SCENARIOS
from sim.closedloop.env import TIMEOUT_SLACK_S, TIMEOUT_SPEED_FRACTION
from sim.closedloop.planner import SLICE_M, PlannerConfig
from sim.world.highway import ENV_IDS
from sim.world.sumo import SumoWorld

REQUIRED = {
    "urban_grid",
    "highway",
    "cut_in",
    "onramp_merge",
    "unprotected_turn",
    "stopped_vehicle",
    "curve_stopped",
    "stop_and_go",
    "braunschweig_fokr",
    "a10_motorway",
}
#: The real networks shipped with SUMO in the default suite (evaluation only for the models).
REAL_NETWORKS = {"braunschweig_fokr", "a10_motorway"}
HIGHWAY_ENV = {"highway-env:highway", "highway-env:merge", "highway-env:roundabout", "highway-env:intersection"}
NETS = Path(scenarios.SCENARIO_DIR) / "nets"


def _write(tmp_path: Path, text: str, name: str = "bad.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_scenarios_listed() -> None:
    assert REQUIRED <= set(list_scenarios())


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_every_shipped_scenario_loads_and_validates(name: str) -> None:
    scn = load_scenario(name)
    assert scn.name == name
    assert scn.net_file().is_file()
    assert scn.duration_s > 0 and scn.step_length_s > 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        scn.seed = 3  # type: ignore[misc]
    assert scn.with_(seed=3).seed == 3


@pytest.mark.parametrize("name", sorted(REAL_NETWORKS))
def test_real_network_comes_from_the_sumo_package(name: str) -> None:
    scn = load_scenario(name)
    assert scn.network.kind == "file"
    assert Path(sumo.SUMO_HOME).resolve() in scn.net_file().resolve().parents


def test_default_suite_lists_every_scenario() -> None:
    suite = load_suite("default")
    assert {s.name for s in suite} == REQUIRED | HIGHWAY_ENV
    assert len(suite) >= 10 and suite_seeds("default") == list(range(10))
    hw = [s for s in suite if s.name in HIGHWAY_ENV]
    assert all(s.network.kind == "highway-env" for s in hw)
    with pytest.raises(ScenarioError, match=r"no SUMO network"):
        hw[0].net_file()


def test_highway_env_entries_match_the_backend(tmp_path: Path) -> None:
    assert set(HIGHWAY_ENV_SCENARIOS) == set(ENV_IDS)
    bad = _write(tmp_path, "scenarios: [highway-env:autobahn]\n", "s.yaml")
    with pytest.raises(ScenarioError, match=r"unknown highway-env scenario.*highway-env:merge"):
        load_suite(bad)


def _route_budget(scn: scenarios.Scenario, seed: int) -> tuple[float, float, float]:
    """(route length m, drive time at the speed limit s, the closed loop's timeout s) of an episode.

    The drive time caps the limit at the planner's assured-clear-distance speed, the fastest an
    ideal driver of this testbed goes; the timeout is the environment's rule.
    """
    cfg = PlannerConfig()
    v_cap = math.sqrt(2.0 * cfg.sight_decel_mps2 * cfg.sight_distance_m)
    with SumoWorld(scn) as w:
        state = w.reset(seed)
        path = w.route_path()
    s0, _ = path.project(state.ego.world_T_ego[:2, 3])
    sel = (path.s_m >= s0) & (path.s_m < path.length_m)
    t_limit = float(np.sum(SLICE_M / np.minimum(path.speed_mps[sel], v_cap)))
    length = path.length_m - s0
    t_max = length / (TIMEOUT_SPEED_FRACTION * float(np.mean(path.speed_mps))) + TIMEOUT_SLACK_S
    return length, t_limit, t_max


def _budget_problems(scn: scenarios.Scenario, seed: int) -> list[str]:
    length, t_limit, t_max = _route_budget(scn, seed)
    need = 1.5 * t_limit + 10.0  # margin for accelerating, hazards and queues
    out = []
    if scn.ego.route_length_m is not None and length < scn.ego.route_length_m - 1.0:
        out.append(f"route {length:.0f} m shorter than route_length_m {scn.ego.route_length_m:.0f}")
    if scn.duration_s < need:
        out.append(f"duration {scn.duration_s:.0f} s < {need:.0f} s needed for {length:.0f} m at the limit")
    if t_max < need:
        out.append(f"timeout {t_max:.0f} s < {need:.0f} s needed for {length:.0f} m at the limit")
    return out


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_route_length_speed_limit_and_duration_agree(name: str) -> None:
    scn = load_scenario(name)
    for seed in [0] if scn.ego.route else [0, 1]:  # random routes differ per seed
        assert _budget_problems(scn, seed) == [], f"{name} seed {seed}"


def test_an_unfinishable_route_is_caught() -> None:
    scn = load_scenario("highway")
    assert _budget_problems(scn, 0) == []
    assert any("duration" in p for p in _budget_problems(scn.with_(duration_s=30.0), 0))
    long = scn.with_(ego=dataclasses.replace(scn.ego, route_length_m=5000.0))
    assert any("shorter than route_length_m" in p for p in _budget_problems(long, 0))


def test_route_length_is_checked() -> None:
    base = f"network:\n  plain: {{nodes: {NETS / 'cross.nod.xml'}, edges: {NETS / 'cross.edg.xml'}}}\n"
    with pytest.raises(ScenarioError, match=r"ego.route_length_m.*>= 10"):
        scenarios.spec.parse_scenario(yaml.safe_load(base + "ego: {route: [WC, CE], route_length_m: 2}\n"))


def test_varied_event_parameters_are_drawn_per_seed() -> None:
    (lead, brake) = load_scenario("highway", validate=False).events
    draws = [brake.resolve(np.random.default_rng([seed, 0xE7E])) for seed in range(20)]
    assert all(8.0 <= d.at_s <= 16.0 and 6.0 <= d.decel_mps2 <= 9.0 and 2.0 <= d.hold_s <= 5.0 for d in draws)
    assert len({round(d.at_s, 3) for d in draws}) == 20 and not any(d.vary for d in draws)
    assert brake.resolve(np.random.default_rng([3, 0xE7E])) == draws[3]  # reproducible
    gaps = {lead.resolve(np.random.default_rng([seed, 0xE7E])).gap_m for seed in range(5)}
    assert len(gaps) == 5 and all(35.0 <= g <= 50.0 for g in gaps)


def test_unknown_top_level_key_names_key_and_allowed(tmp_path: Path) -> None:
    p = _write(tmp_path, f"network: {{file: {NETS / 'cross.nod.xml'}}}\ndurration_s: 10\n")
    with pytest.raises(ScenarioError, match=r"durration_s.*allowed.*duration_s"):
        load_scenario(p, validate=False)


def test_unknown_nested_key(tmp_path: Path) -> None:
    p = _write(tmp_path, "network: {netgenerate: {grid: true}}\ndemand: {perod_s: 1}\n")
    with pytest.raises(ScenarioError, match=r"demand\.perod_s.*period_s"):
        load_scenario(p, validate=False)


def test_missing_network_file_names_the_file(tmp_path: Path) -> None:
    p = _write(tmp_path, "network: {file: does_not_exist.net.xml}\n")
    with pytest.raises(ScenarioError, match=r"does_not_exist\.net\.xml"):
        load_scenario(p)


def test_missing_network_key(tmp_path: Path) -> None:
    p = _write(tmp_path, "duration_s: 5\n")
    with pytest.raises(ScenarioError, match=r"missing key 'network'"):
        load_scenario(p)


def test_disconnected_route_is_rejected(tmp_path: Path) -> None:
    text = (
        f"network:\n  plain: {{nodes: {NETS / 'cross.nod.xml'}, edges: {NETS / 'cross.edg.xml'}}}\n"
        "ego: {route: [WC, CE, WC]}\n"
    )
    with pytest.raises(ScenarioError, match=r"disconnected route.*'CE' to 'WC'"):
        load_scenario(_write(tmp_path, text))


def test_unknown_route_edge_and_event_kind(tmp_path: Path) -> None:
    base = (
        f"network:\n  plain: {{nodes: {NETS / 'cross.nod.xml'}, edges: {NETS / 'cross.edg.xml'}}}\n"
    )
    with pytest.raises(ScenarioError, match=r"unknown edge 'XX'"):
        load_scenario(_write(tmp_path, base + "ego: {route: [WC, XX]}\n"))
    with pytest.raises(ScenarioError, match=r"'explode'.*allowed kinds"):
        load_scenario(_write(tmp_path, base + "events: [{kind: explode, at_s: 1}]\n", "b2.yaml"))
    with pytest.raises(ScenarioError, match=r"events\[0\]\.gap_metres.*allowed"):
        load_scenario(
            _write(tmp_path, base + "events: [{kind: cut_in, at_s: 1, gap_metres: 3}]\n", "b3.yaml")
        )


def test_unknown_scenario_name_lists_shipped() -> None:
    with pytest.raises(ScenarioError, match=r"urban_grid"):
        load_scenario("no_such_scenario")
    assert issubclass(ScenarioError, ValueError)


def test_scenario_from_any_net() -> None:
    net = Path(sumo.SUMO_HOME) / "tools" / "game" / "cross" / "cross.net.xml"
    scn = scenario_from_net(net, seed=4)
    assert scn.ego.random_route_m and scn.network.files == (net.resolve(),)
    assert load_scenario(str(net)).network.files == (net.resolve(),)
    with pytest.raises(ScenarioError, match=r"not found"):
        scenario_from_net("/nonexistent/x.net.xml")


def test_network_build_is_cached_by_content(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("BEVCAR_CACHE_DIR", str(tmp_path / "cache"))
    nod = tmp_path / "t.nod.xml"
    edg = tmp_path / "t.edg.xml"
    nod.write_text('<nodes><node id="A" x="0" y="0"/><node id="B" x="100" y="0"/></nodes>')
    edg.write_text('<edges><edge id="AB" from="A" to="B" numLanes="2"/></edges>')
    scn = load_scenario(
        _write(
            tmp_path, f"network: {{plain: {{nodes: {nod}, edges: {edg}}}}}\nego: {{route: [AB]}}\n"
        )
    )
    first = scn.net_file()
    assert (tmp_path / "cache") in first.parents and first.is_file()
    mtime = first.stat().st_mtime_ns
    assert scn.net_file() == first and first.stat().st_mtime_ns == mtime  # not rebuilt
    key = network_key(scn.network)
    edg.write_text('<edges><edge id="AB" from="A" to="B" numLanes="3"/></edges>')
    assert network_key(scn.network) != key
    assert build_network(scn.network) != first


def test_events_are_typed_with_defaults_in_one_place(tmp_path: Path) -> None:
    evs = load_scenario("stop_and_go", validate=False).events
    assert [type(e) for e in evs[:3]] == [SpawnLead, LeadBrake, CutIn]
    assert evs[0].gap_m == 15.0 and evs[0].vary == (("gap_m", (15.0, 25.0)),)  # a per-seed range
    assert evs[0].speed_mps is None and evs[0].vtype == "car"
    assert evs[1].search_m == 100.0  # the default, not in the file
    assert list(EVENT_PARAMS["stopped_vehicle"]) == [
        "ahead_of_ego_m", "edge", "lane", "pos_m", "type", "hold_s", "release_gap_m",
    ]
    assert StoppedVehicle(at_s=0.0).ahead_of_ego_m == 100.0
    with pytest.raises(ScenarioError, match=r"cut_in\.side.*'left', 'right'"):
        CutIn(at_s=1.0, side="up")  # checked in code as well as at load time
    base = f"network:\n  plain: {{nodes: {NETS / 'cross.nod.xml'}, edges: {NETS / 'cross.edg.xml'}}}\n"
    with pytest.raises(ScenarioError, match=r"events\[0\]\.side.*one of \['left', 'right'\]"):
        load_scenario(_write(tmp_path, base + "events: [{kind: cut_in, at_s: 1, side: up}]\n"))
    with pytest.raises(ScenarioError, match=r"events\[0\]\.gap_m.*number"):
        load_scenario(
            _write(tmp_path, base + "events: [{kind: spawn_lead, at_s: 1, gap_m: far}]\n", "c.yaml")
        )
    with pytest.raises(ScenarioError, match=r"events\[0\]\.type.*'car'"):
        load_scenario(
            _write(tmp_path, base + "events: [{kind: spawn_lead, at_s: 1, type: tank}]\n", "d.yaml")
        )


def test_bad_network_file_is_a_scenario_error(tmp_path: Path) -> None:
    junk = _write(tmp_path, "not xml at all", "junk.net.xml")
    with pytest.raises(ScenarioError, match=r"junk\.net\.xml: not a readable SUMO network"):
        read_net(junk)
    text = f"network: {{file: {junk}}}\nego: {{random_route_m: 100}}\n"
    with pytest.raises(BoundaryError, match=r"not a readable SUMO network"):
        load_scenario(_write(tmp_path, text))


def test_scenario_modules_import_without_cycles() -> None:
    for first in ("scenarios.build", "scenarios.spec", "scenarios.demand"):
        code = f"import {first}, scenarios; import sys; assert 'sim' not in sys.modules"
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_bare_network_traffic_is_a_density_not_a_count(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`--net` traffic at t = 0 scales with the network: a fixed count left a city-sized
    network (the DRT city, 48 lane-km) with no vehicle near the ego."""
    from scenarios.demand import write_demand
    from scenarios.spec import RANDOM_TRAFFIC_PER_LANE_KM

    monkeypatch.setenv("BEVCAR_CACHE_DIR", str(tmp_path / "cache"))
    per_km = {}
    for rel in ("tools/game/fkk_in/ingolstadt.net.xml.gz", "tools/game/DRT/osm.net.xml"):
        path = Path(sumo.SUMO_HOME) / rel
        net = read_net(path)
        # lane-km counted here straight from sumolib, not through the product's helper
        km = sum(lane.getLength() for e in net.getEdges(withInternal=False) for lane in e.getLanes() if lane.allows("passenger")) / 1000
        ego = next(e.getID() for e in net.getEdges(withInternal=False) if e.allows("passenger"))
        text = write_demand(scenario_from_net(path, seed=3), path, 3, (ego,)).read_text()
        at_zero = text.count('depart="0.00"')
        assert abs(at_zero - RANDOM_TRAFFIC_PER_LANE_KM * km) <= 1, (rel, at_zero, km)
        per_km[rel] = at_zero / km
    a, b = per_km.values()
    assert abs(a - b) / max(a, b) < 0.25  # the same density on networks of different size
    bad = tmp_path / "bad.yaml"
    bad.write_text("network: {file: sumo:tools/game/cross/cross.net.xml}\ndemand: {initial_per_lane_km: -1}\n")
    with pytest.raises(ScenarioError, match=r"'demand.initial_per_lane_km' must be >= 0"):
        load_scenario(str(bad))
