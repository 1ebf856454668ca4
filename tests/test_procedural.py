"""Procedural training networks, the rendered weather looks and the training data selection (fast)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bevcontract.errors import ScenarioError, UsageError
from bevcar.training import block_scenarios, check_trainable, parse_conditions
from scenarios import load_scenario
from scenarios.procedural import HELD_OUT_SEED_OFFSET, parse_name, procedural_names, procedural_scenario
from sim.frame_source import TRAIN_CONDITIONS, episode_condition
from sim.sensors.camera import Appearance, random_appearance, street_lights
from sim.sensors.demo import demo_world
from sim.sensors.rig import SensorRig, SensorRigConfig
from sim.world.netmap import static_map


@pytest.fixture(scope="module")
def grid_map():  # noqa: ANN201
    scn = load_scenario("procedural:grid:3")
    return scn, static_map(scn.net_file(), scn.network.additional)


def test_same_seed_same_scenario_other_seed_other_network() -> None:
    a, b = procedural_scenario("grid", 3), procedural_scenario("grid", 3)
    assert a == b
    assert a.net_file() == b.net_file()
    assert procedural_scenario("grid", 4).network.options != a.network.options
    assert procedural_scenario("rand", 3).network.options != a.network.options


def test_generated_network_has_every_map_class(grid_map) -> None:  # noqa: ANN001
    scn, smap = grid_map
    assert scn.name == "procedural:grid:3"
    for name in ("drivable_area", "walkway", "ped_crossing", "stop_line", "road_divider", "carpark_area"):
        assert len(getattr(smap, name)) > 0, name
    opts = dict(scn.network.options)
    assert opts["sidewalks.guess"] == "true" and opts["crossings.guess"] == "true"


def test_car_parks_stay_off_the_road(grid_map) -> None:  # noqa: ANN001
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    _, smap = grid_map
    road = unary_union([Polygon(p).buffer(0) for p in smap.drivable_area])
    for park in smap.carpark_area:
        assert Polygon(park).buffer(0).intersection(road).area < 1.0


def test_names_are_checked_and_held_out_seeds_are_separate() -> None:
    assert parse_name("procedural:spider:12") == ("spider", 12)
    for bad in ("procedural:grid", "procedural:maze:1", "procedural:grid:-1"):
        with pytest.raises(ScenarioError, match="procedural:KIND:SEED"):
            parse_name(bad)
    with pytest.raises(ScenarioError, match="held-out"):
        procedural_names(range(HELD_OUT_SEED_OFFSET - 1, HELD_OUT_SEED_OFFSET + 1))


def test_training_selection_interleaves_generated_networks_and_refuses_sumo_nets() -> None:
    tokens = ("procedural", "procedural", "urban_grid")
    b0 = block_scenarios(tokens, 0, 8, 5)
    assert b0 == block_scenarios(tokens, 0, 8, 5)
    assert b0[:3] == ("procedural:grid:0", "procedural:spider:0", "urban_grid")
    generated = [n for n in block_scenarios(tokens, 1, 8, 5) if n.startswith("procedural")]
    assert set(b0).isdisjoint(generated)  # the next block moves on to the next networks
    assert all(int(n.split(":")[2]) < 5 for n in block_scenarios(tokens, 9, 8, 5) if n.startswith("proc"))
    check_trainable("urban_grid")
    check_trainable("procedural:town")
    with pytest.raises(UsageError, match="kind must be one of"):
        check_trainable("procedural:village")
    with pytest.raises(UsageError, match="held out"):
        check_trainable("braunschweig_fokr")
    assert parse_conditions("day:0.7,night:0.3") == (("day", 0.7), ("night", 0.3))
    with pytest.raises(UsageError):
        parse_conditions("fog:1")


def test_kind_tokens_step_through_their_own_kind() -> None:
    # 'procedural:town' walks town seeds 0, 1, 2, ... on its own; 'procedural' still interleaves kinds
    tokens = ("procedural", "procedural:town")
    names = block_scenarios(tokens, 0, 8, 3) + block_scenarios(tokens, 1, 8, 3)
    assert names[1::2] == tuple(f"procedural:town:{s % 3}" for s in range(8))
    assert names[0:8:2] == ("procedural:grid:0", "procedural:spider:0", "procedural:rand:0", "procedural:town:0")
    # a bare 'procedural' never draws a kind added after the first four: old recipes keep their stream
    plain = block_scenarios(("procedural",), 0, 8, 3) + block_scenarios(("procedural",), 1, 8, 3)
    assert {n.split(":")[1] for n in plain} == {"grid", "spider", "rand", "town"}
    assert block_scenarios(("procedural:suburb",), 0, 2, 3) == ("procedural:suburb:0", "procedural:suburb:1")


def test_suburb_networks_mix_streets_with_and_without_sidewalks() -> None:
    """The suburb kind exists because a model trained on sidewalk-lined streets only missed roads
    without them: each network must hold both, and the ones without lie outside the sidewalk band."""
    from scenarios.build import build_network, is_drivable, read_net
    from scenarios.procedural import SIDEWALK_SPEED_BAND_MPS

    lo, hi = SIDEWALK_SPEED_BAND_MPS
    for seed in (0, 3):
        scn = procedural_scenario("suburb", seed)
        assert scn == procedural_scenario("suburb", seed)  # the type file is named by its content
        net = read_net(build_network(scn.network))
        edges = [e for e in net.getEdges(withInternal=False) if is_drivable(e)]
        walk = {e.getID(): any(ln.allows("pedestrian") and not ln.allows("passenger") for ln in e.getLanes()) for e in edges}
        length = {e.getID(): e.getLength() for e in edges}
        share = sum(length[i] for i, w in walk.items() if w) / sum(length.values())
        assert 0.2 < share < 0.8, share
        assert len({e.getType() for e in edges}) >= 2
        for e in edges:
            assert walk[e.getID()] == (lo <= e.getSpeed() <= hi), (e.getID(), e.getSpeed())


def test_episode_conditions_follow_the_shares() -> None:
    draws = [episode_condition(TRAIN_CONDITIONS, s) for s in range(400)]
    assert draws == [episode_condition(TRAIN_CONDITIONS, s) for s in range(400)]
    share = {c: draws.count(c) / len(draws) for c in ("day", "rain", "night")}
    assert 0.6 < share["day"] < 0.8 and share["rain"] > 0.08 and share["night"] > 0.08


def test_renderer_draws_night_and_rain() -> None:
    rig = SensorRig(SensorRigConfig.named("tiny"))
    world = demo_world()
    imgs = {c: rig.render(world, "f", np.random.default_rng(0), condition=c).images.astype(float) for c in ("day", "rain", "night")}
    again = rig.render(world, "f", np.random.default_rng(0), condition="night").images
    assert np.array_equal(again, imgs["night"].astype(np.uint8))
    assert imgs["night"].mean() < 0.4 * imgs["day"].mean()
    assert imgs["rain"].std() < imgs["day"].std()  # overcast, hazy, low contrast
    # lit lamps: the night views hold pixels far brighter than the dark scene around them
    assert (imgs["night"].max(axis=-1) > 200).sum() > 5


def test_appearance_randomisation_is_seeded_and_changes_the_ground() -> None:
    a = random_appearance(np.random.default_rng(1))
    assert a == random_appearance(np.random.default_rng(1)) and a != Appearance()
    rig = SensorRig(SensorRigConfig(width=224, height=112, randomise_appearance=True))
    rig.new_episode(5)
    first = rig.appearance
    rig.new_episode(6)
    assert rig.appearance != first
    assert len(street_lights(demo_world().static_map)) > 0


def test_town_networks_are_narrow_short_block_streets() -> None:
    """The town kind exists for OSM-like old towns: mostly single lanes, short edges, narrow lanes."""
    from scenarios.build import build_network, is_drivable, read_net

    edges = []
    for seed in (0, 2, 4):
        net = read_net(build_network(procedural_scenario("town", seed).network))
        edges += [e for e in net.getEdges(withInternal=False) if is_drivable(e)]
    car_lanes = [sum(lane.allows("passenger") for lane in e.getLanes()) for e in edges]
    assert np.mean(np.array(car_lanes) == 1) > 0.6
    assert np.median([e.getLength() for e in edges]) < 60.0
    assert max(lane.getWidth() for e in edges for lane in e.getLanes() if lane.allows("passenger")) <= 3.4
    assert "procedural:town:0" in procedural_names(range(1))


def test_generated_networks_are_pinned_to_their_draws() -> None:
    """A name is a network for good: the shipped weights' training stream (model card, v6 and v7) is
    rebuilt from these draws, so reordering them must fail here, not silently change the data."""
    grid = dict(procedural_scenario("grid", 0).network.options)
    assert {k: grid[k] for k in ("grid.x-number", "grid.x-length", "default.lanenumber", "default.lanewidth", "default.speed")} == {
        "grid.x-number": "5", "grid.x-length": "132.6", "default.lanenumber": "2", "default.lanewidth": "3.76", "default.speed": "18.71",
    }  # fmt: skip
    suburb = dict(procedural_scenario("suburb", 0).network.options)
    assert {k: suburb[k] for k in ("grid.x-number", "grid.x-length", "default-junction-type", "default.sidewalk-width")} == {
        "grid.x-number": "6", "grid.x-length": "93.2", "default-junction-type": "traffic_light", "default.sidewalk-width": "2.62",
    }  # fmt: skip
    assert Path(suburb["type-files"]).name == "2a3f4a85bb801227.typ.xml"  # the street types, by content
    town = dict(procedural_scenario("town", 0).network.options)
    assert {k: town[k] for k in ("rand.iterations", "bidi-probability", "default.lanenumber", "default.lanewidth", "default.speed")} == {
        "rand.iterations": "136", "bidi-probability": "0.77", "default.lanenumber": "1", "default.lanewidth": "2.88", "default.speed": "10.16",
    }  # fmt: skip
