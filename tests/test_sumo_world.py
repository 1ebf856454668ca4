"""SumoWorld with real SUMO: every scenario runs, geometry conventions, determinism, control, events."""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import math
from collections.abc import Iterator
from pathlib import Path

import libsumo
import numpy as np
import pytest
import sumo

from bevcontract.errors import ScenarioError, UsageError
from scenarios import (
    EVENT_TYPES,
    DemandSpec,
    LeadBrake,
    list_scenarios,
    load_scenario,
    scenario_from_net,
)
from sim.world.state import EGO_ID, EGO_REAR_AXLE_TO_CENTRE_M, EgoState, VehicleBox, WorldState
from sim.world.sumo import EVENT_HANDLERS, SumoAlreadyRunningError, SumoWorld, _clip_convex


@pytest.fixture
def world_factory() -> Iterator[list[SumoWorld]]:
    """Worlds created in a test are closed afterwards (libsumo allows one per process)."""
    made: list[SumoWorld] = []
    yield made
    for w in made:
        w.close()


def _world(made: list[SumoWorld], scn: object) -> SumoWorld:
    w = SumoWorld(scn)  # type: ignore[arg-type]
    made.append(w)
    return w


def _digest(states: list[WorldState]) -> str:
    h = hashlib.sha256()
    for s in states:
        h.update(np.round(s.ego.world_T_ego, 9).tobytes())
        for v in s.vehicles:
            h.update(
                repr(
                    (
                        v.vid,
                        round(v.centre_xy_m[0], 6),
                        round(v.centre_xy_m[1], 6),
                        round(v.heading_rad, 6),
                    )
                ).encode()
            )
    return h.hexdigest()


@pytest.mark.parametrize("name", list_scenarios())
def test_every_scenario_runs_a_few_steps(world_factory: list[SumoWorld], name: str) -> None:
    w = _world(world_factory, name)
    state = w.reset(0)
    for _ in range(5):
        state = w.step()
    assert state.time_s == pytest.approx(6 * w.scenario.step_length_s)
    assert state.ego_active and np.all(np.isfinite(state.ego.world_T_ego))
    np.testing.assert_allclose(
        state.ego.world_T_ego[:3, :3] @ state.ego.world_T_ego[:3, :3].T, np.eye(3), atol=1e-9
    )
    assert len(state.static_map.drivable_area) > 0
    for v in state.vehicles:
        assert v.vid != "ego" and v.category.startswith("vehicle.")
        assert v.length_m > 0 and v.width_m > 0 and v.height_m > 0
        assert np.all(np.isfinite(v.centre_xy_m)) and len(v.colour_rgb) == 3


def test_poses_convert_front_bumper_to_centre_and_rear_axle(world_factory: list[SumoWorld]) -> None:
    w = _world(world_factory, "highway")
    state = w.reset(0)
    for _ in range(20):
        state = w.step()
    fx, fy = libsumo.vehicle.getPosition(EGO_ID)
    fwd = state.ego.world_T_ego[:2, 0]
    front = state.ego.world_T_ego[:2, 3] + fwd * (
        EGO_REAR_AXLE_TO_CENTRE_M + state.ego.length_m / 2
    )
    np.testing.assert_allclose(front, (fx, fy), atol=1e-6)
    # Driving east on AB: math heading ~0 (SUMO's navigational 90 deg).
    assert abs(math.atan2(fwd[1], fwd[0])) < 0.05
    v = state.vehicles[0]
    vx, vy = libsumo.vehicle.getPosition(v.vid)
    c = np.asarray(v.centre_xy_m) + v.length_m / 2 * np.array(
        [math.cos(v.heading_rad), math.sin(v.heading_rad)]
    )
    np.testing.assert_allclose(c, (vx, vy), atol=1e-6)
    assert v.length_m == pytest.approx(libsumo.vehicle.getLength(v.vid))


def test_same_seed_gives_identical_states(world_factory: list[SumoWorld]) -> None:
    w = _world(world_factory, "urban_grid")
    runs = []
    for seed in (3, 3, 4):
        states = [w.reset(seed)] + [w.step() for _ in range(40)]
        runs.append(_digest(states))
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_second_simultaneous_start_is_refused(world_factory: list[SumoWorld]) -> None:
    a = _world(world_factory, "unprotected_turn")
    b = _world(world_factory, "highway")
    a.reset(0)
    with pytest.raises(
        SumoAlreadyRunningError, match=r"one simulation per process.*unprotected_turn.*close\(\)"
    ):
        b.reset(0)
    a.close()
    a.close()  # idempotent
    assert b.reset(0).time_s > 0
    with pytest.raises(RuntimeError, match=r"reset"):
        a.step()


def test_one_owner_rule_errors_and_release(world_factory: list[SumoWorld]) -> None:
    a = _world(world_factory, "highway")
    b = _world(world_factory, "stopped_vehicle")
    a.reset(0)
    a.reset(1)  # a world's own reset restarts it in place
    with pytest.raises(UsageError, match=r"another process"):  # a boundary error naming the fix
        b.reset(0)
    assert issubclass(SumoAlreadyRunningError, RuntimeError)
    assert a.traffic_light_states([]) == {} and a.fault_text() == ""
    # A world dropped without close() does not block the process: finalising it frees libsumo.
    world_factory.remove(a)
    del a
    gc.collect()
    assert b.reset(0).time_s > 0
    b.close()
    with pytest.raises(RuntimeError, match=r"reset"):
        b.fault_text()


def test_bad_network_is_a_scenario_error(world_factory: list[SumoWorld], tmp_path: Path) -> None:
    bad = tmp_path / "broken.net.xml"
    bad.write_text("<net><edge id='a'")  # truncated XML
    broken = SumoWorld(scenario_from_net(bad))
    with pytest.raises(ScenarioError, match=r"broken\.net\.xml.*not a readable SUMO network"):
        broken.reset(0)
    empty = tmp_path / "routes.net.xml"
    empty.write_text("<routes/>")
    with pytest.raises(ScenarioError, match=r"no road edges"):
        SumoWorld(scenario_from_net(empty)).reset(0)
    assert not libsumo.simulation.isLoaded()
    assert _world(world_factory, "highway").reset(0).time_s > 0  # the failed world holds nothing


def test_every_event_type_has_a_handler() -> None:
    assert set(EVENT_HANDLERS) == set(EVENT_TYPES.values())


def test_longitudinal_and_lateral_control(world_factory: list[SumoWorld]) -> None:
    w = _world(world_factory, "highway")
    s = w.reset(0)
    v0 = s.ego.speed_mps
    for _ in range(10):
        s = w.step(accel_mps2=-2.0)
    assert s.ego.speed_mps == pytest.approx(v0 - 2.0, abs=0.05)
    yaw0 = math.atan2(s.ego.world_T_ego[1, 0], s.ego.world_T_ego[0, 0])
    v = s.ego.speed_mps
    for _ in range(10):
        s = w.step(accel_mps2=0.0, curvature_1pm=0.01)
    yaw1 = math.atan2(s.ego.world_T_ego[1, 0], s.ego.world_T_ego[0, 0])
    assert yaw1 - yaw0 == pytest.approx(0.01 * v * 1.0, rel=1e-6)
    fx, fy = libsumo.vehicle.getPosition(EGO_ID)
    front = s.ego.world_T_ego[:2, 3] + s.ego.world_T_ego[:2, 0] * (
        EGO_REAR_AXLE_TO_CENTRE_M + s.ego.length_m / 2
    )
    np.testing.assert_allclose(front, (fx, fy), atol=1e-3)


def test_ego_rear_ends_stopped_vehicle_at_fault(world_factory: list[SumoWorld]) -> None:
    # The stopped car stands 120-220 m ahead in the ego's lane (far enough for SUMO's insertion checks).
    scn = load_scenario("stopped_vehicle").with_(demand=DemandSpec(period_s=None))
    w = _world(world_factory, scn)
    s = w.reset(0)
    hits = []
    for _ in range(200):
        s = w.step(accel_mps2=0.0)  # keep speed, no lane change: must hit it
        if s.collisions:
            hits = list(s.collisions)
            break
    assert hits, "expected a collision with the stopped vehicle"
    assert hits[0].other_id.startswith("stopped") and hits[0].ego_at_fault
    assert any("stopped_vehicle" in e for e in w.event_log)


def test_lead_brake_event_slows_the_leader(world_factory: list[SumoWorld]) -> None:
    scn = load_scenario("highway")
    scn = scn.with_(
        events=tuple(
            dataclasses.replace(e, at_s=3.0, vary=tuple(v for v in e.vary if v[0] != "at_s"))
            if isinstance(e, LeadBrake)
            else e
            for e in scn.events
        )
    )
    w = _world(world_factory, scn)
    w.reset(0)
    for _ in range(30):
        w.step()
    log = " ".join(w.event_log)
    assert "spawn_lead" in log and "lead_brake" in log
    entry = next(e for e in w.event_log if "lead_brake" in e)
    assert entry.startswith("t=3.00s")  # fired at its scheduled time
    lead = entry.split()[2]
    v_before = libsumo.vehicle.getSpeed(lead)
    for _ in range(10):
        w.step()
    assert libsumo.vehicle.getSpeed(lead) < v_before - 5.0


def test_any_sumo_network_runs_without_a_scenario_file(world_factory: list[SumoWorld]) -> None:
    net = Path(sumo.SUMO_HOME) / "tools" / "game" / "cross" / "cross.net.xml"
    w = _world(world_factory, scenario_from_net(net, seed=1))
    s = w.reset()
    for _ in range(10):
        s = w.step()
    assert s.ego_active and len(s.ego.route_edges) >= 1


class _LaneStub:
    """Stands in for a SumoWorld in the at-fault classification (no libsumo needed)."""

    def __init__(self, in_lane: bool) -> None:
        self.in_lane = in_lane

    def _ego_in_one_lane(self) -> bool:
        return self.in_lane


def test_at_fault_rule_follows_nuplan_classes() -> None:
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    np.testing.assert_allclose(_clip_convex(square, square + 1.0).mean(axis=0), (1.5, 1.5))
    assert len(_clip_convex(square, square + 5.0)) == 0

    ego = EgoState(np.eye(4), speed_mps=5.0)  # rear axle at the origin, heading +x; centre at x = 1
    front_x = 1.0 + ego.length_m / 2

    def classify(x: float, y: float, speed_mps: float, in_lane: bool = True, ego_v: float = 5.0):
        other = VehicleBox("o", (x, y), 0.0, 0.0, 4.0, 1.8, 1.5, (speed_mps, 0.0))
        e = EgoState(ego.world_T_ego, speed_mps=ego_v)
        (c,) = SumoWorld._geometric_collisions(_LaneStub(in_lane), e, (other,))  # type: ignore[arg-type]
        return c.kind, c.ego_at_fault

    assert classify(front_x + 1.5, 0.0, 3.0) == ("front", True)  # ego drives into a slower car
    assert classify(1.0 - ego.length_m / 2 - 1.5, 0.0, 8.0) == ("rear", False)  # rear-ended
    # hit at its rear by a car that reads as standing (it braked to 0 on contact): the ego
    # never reverses, so it is not the ego's fault; nor when the ego stands (rear-ended at a red)
    assert classify(1.0 - ego.length_m / 2 - 1.5, 0.0, 0.0) == ("rear", False)
    assert classify(1.0 - ego.length_m / 2 - 1.5, 0.0, 6.0, ego_v=0.0) == ("rear", False)
    assert classify(1.0, 1.6, 5.0, in_lane=True) == ("lateral", False)
    assert classify(1.0, 1.6, 5.0, in_lane=False) == ("lateral", True)
    assert classify(front_x + 1.5, 0.0, 3.0, ego_v=0.0) == ("front", False)  # ego stopped


def test_pedestrians_on_crossings_are_reported_apart(world_factory: list[SumoWorld]) -> None:
    """The privileged pedestrian input: persons on crossing edges, a subset of all persons."""
    w = _world(world_factory, load_scenario("unprotected_turn"))
    w.reset(11)
    seen = 0
    for _ in range(300):
        st = w.step()
        assert len(st.pedestrians_on_crossings) <= len(st.pedestrians)
        for p in st.pedestrians_on_crossings:
            assert np.min(np.hypot(*(st.pedestrians - p).T)) == 0.0
        seen += len(st.pedestrians_on_crossings)
    assert seen > 0 and len(st.pedestrians) > 0


def test_cut_in_and_repeated_braking_in_stop_and_go(world_factory: list[SumoWorld]) -> None:
    w = _world(world_factory, "stop_and_go")
    s = w.reset(0)
    speeds = []
    while s.time_s < 14.5:
        s = w.step()
        speeds.append(s.ego.speed_mps)
    cut = [e for e in w.event_log if "cut_in:" in e]
    assert cut and "skipped" not in cut[0]
    assert 11.0 <= float(cut[0].split("s ", 1)[0][2:]) <= 14.0  # drawn from at_s: [11, 14]
    assert min(speeds) < 1.0 < max(speeds) - 5.0  # the ego came (almost) to a stop and moved again


def _hazard_log(made: list[SumoWorld], seed: int, until_s: float = 17.0) -> list[str]:
    """The event log of highway.yaml up to ``until_s`` with SUMO driving the ego."""
    w = _world(made, "highway")
    s = w.reset(seed)
    while s.time_s < until_s:
        s = w.step()
    log = list(w.event_log)
    w.close()
    return log


def test_hazard_events_fire_and_vary_with_the_seed(world_factory: list[SumoWorld]) -> None:
    # highway.yaml: spawn_lead gap [35, 50] m, lead_brake at [8, 16] s with decel [6, 9] m/s^2
    a, b, a2 = (_hazard_log(world_factory, seed) for seed in (0, 1, 0))
    assert a == a2  # same seed, same hazard
    for log in (a, b):
        brake = [e for e in log if "lead_brake:" in e]
        assert brake and "skipped" not in brake[0], log
        t_brake = float(brake[0].split("s ", 1)[0][2:])
        assert 8.0 <= t_brake <= 16.1
        spawn = next(e for e in log if "spawn_lead:" in e)
        assert "skipped" not in spawn
    key = lambda log: [e for e in log if "lead_brake:" in e or "spawn_lead:" in e]  # noqa: E731
    assert key(a) != key(b)  # another seed draws another gap, time and deceleration


def test_roads_that_share_no_junction_never_collide(world_factory: list[SumoWorld]) -> None:
    """SUMO-shipped A10 interchange (OSM, no elevation): a primary road crosses over the motorway
    at about 320 m of the ego's route. Their boxes overlap in 2D, but they share no junction, so
    that is a bridge, not a crash (it used to end oracle episodes as collisions there)."""
    w = _world(world_factory, load_scenario("a10_motorway"))
    w.reset(0)
    assert w._road_junctions("4054057") & w._road_junctions("264308383")  # one carriageway, consecutive
    assert not (w._road_junctions("4054057") & w._road_junctions("308396219"))  # the overpass
    internal = next(e for e in libsumo.edge.getIDList() if e.startswith(":"))
    assert len(w._road_junctions(internal)) == 1  # a junction's internal edge: that junction only
