"""Procedurally generated road networks, named ``procedural:KIND:SEED`` (KIND: grid, spider, rand, town, suburb).

Why: a network learned from six hand-written scenarios does not transfer to unseen towns. Every seed
draws a different netgenerate network (layout, lane counts and widths, junction control, sidewalks,
crossings, speeds), car parks placed in free space beside the roads, and traffic (density, vehicle
mix, pedestrians), so training sees many layouts of all seven map classes. The ``town`` kind is an
old town centre: short blocks (25-80 m), mostly one lane per direction, narrow lanes (2.6-3.4 m),
some one-way streets and an irregular (perturbed) grid or random layout. The other kinds are
suburban (2-3 lanes of 2.9-3.8 m, 50-220 m blocks); OSM cities such as SUMO's DRT map are 85 %
single-lane edges with a median length of 35 m, which a model trained only on the suburban kinds
misses beyond 20 m. The ``suburb`` kind mixes street types within one network: each edge draws one
of a few types, streets with sidewalks and streets without (slow service / living streets, or
faster rural roads). In SUMO's DRT city the model trained on the other kinds found roads by
their sidewalks: the same held-out networks with sidewalks removed fell from 85 to 43 drivable
IoU (``benchmarks/sidewalk_reliance.py``). Everything is a pure function of (kind, seed): the same name gives the same
network, car parks and demand in any process (the network is built once and cached like any
netgenerate scenario).

Seeds below :data:`HELD_OUT_SEED_OFFSET` are for training; seeds from it on are held out for
evaluation, so a held-out procedural network was never trained on.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from bevcontract.errors import ScenarioError
from scenarios.build import NetworkSpec, build_network, cache_path, is_drivable, read_net
from scenarios.spec import MAX_SEED, DemandSpec, EgoSpec, Scenario, check_seed, register_scenario_prefix

#: Generator kinds (netgenerate modes).
KINDS: tuple[str, ...] = ("grid", "spider", "rand", "town", "suburb")
#: The kinds a bare ``procedural`` training token cycles through. Kinds added later join a training
#: stream only through ``procedural:KIND`` tokens, so an old recipe's stream stays what it was.
TOKEN_KINDS: tuple[str, ...] = ("grid", "spider", "rand", "town")
#: sidewalks.guess adds sidewalks to edges whose speed lies in this band (m/s); suburb street
#: types without sidewalks draw their speed outside it.
SIDEWALK_SPEED_BAND_MPS: tuple[float, float] = (9.0, 13.9)
#: Junction controls drawn per network (all four give different stop-line / right-of-way layouts).
JUNCTION_TYPES: tuple[str, ...] = ("traffic_light", "priority", "right_before_left", "allway_stop")
#: Network seeds from here on are evaluation only; training draws seeds below it.
HELD_OUT_SEED_OFFSET: int = 50_000
PREFIX = "procedural"
_VERSION = 1  # part of the car-park file name: bump when the generator below changes


def procedural_name(kind: str, seed: int) -> str:
    """The scenario name of one generated network (``procedural:grid:17``)."""
    return f"{PREFIX}:{kind}:{int(seed)}"


def parse_name(name: str) -> tuple[str, int]:
    """(kind, seed) of ``procedural:KIND:SEED``; raises ScenarioError naming the allowed form."""
    parts = name.split(":")
    if (
        len(parts) != 3 or parts[0] != PREFIX or parts[1] not in KINDS
        or not (parts[2].isascii() and parts[2].isdigit()) or int(parts[2]) > MAX_SEED
    ):
        raise ScenarioError(
            f"bad procedural scenario name {name!r}; write procedural:KIND:SEED with KIND one of "
            f"{list(KINDS)} and SEED an integer in [0, {MAX_SEED}], e.g. procedural:grid:17"
        )
    return parts[1], int(parts[2])


def _grid_layout(
    rng: np.random.Generator, number: tuple[int, int], x_length_m: tuple[float, float],
    y_length_m: tuple[float, float], attach_m: tuple[float, float],
) -> list[tuple[str, object]]:
    """netgenerate grid options drawn from the given ranges (junction counts half-open)."""
    return [
        ("grid", "true"),
        ("grid.x-number", int(rng.integers(*number))),
        ("grid.y-number", int(rng.integers(*number))),
        ("grid.x-length", round(float(rng.uniform(*x_length_m)), 1)),
        ("grid.y-length", round(float(rng.uniform(*y_length_m)), 1)),
        ("grid.attach-length", round(float(rng.uniform(*attach_m)), 1)),
    ]


def _rand_layout(
    rng: np.random.Generator, iterations: tuple[int, int], min_distance_m: tuple[float, float],
    max_distance_m: tuple[float, float], min_angle_deg: tuple[float, float], connectivity: tuple[float, float],
) -> list[tuple[str, object]]:
    """netgenerate random-network options drawn from the given ranges."""
    return [
        ("rand", "true"),
        ("rand.iterations", int(rng.integers(*iterations))),
        ("rand.min-distance", round(float(rng.uniform(*min_distance_m)), 1)),
        ("rand.max-distance", round(float(rng.uniform(*max_distance_m)), 1)),
        ("rand.min-angle", round(float(rng.uniform(*min_angle_deg)), 1)),
        ("rand.connectivity", round(float(rng.uniform(*connectivity)), 2)),
    ]


def _netgenerate_options(kind: str, rng: np.random.Generator, seed: int) -> tuple[tuple[str, str], ...]:
    """netgenerate options of one network: layout by kind, then shared road parameters."""
    if kind == "suburb":  # street types per edge: its own option set
        return _suburb_options(rng, seed)
    opts: list[tuple[str, object]] = []
    if kind == "grid":
        opts += _grid_layout(rng, (3, 6), (70, 170), (70, 170), (40, 100))
    elif kind == "spider":
        opts += [
            ("spider", "true"),
            ("spider.arm-number", int(rng.integers(4, 8))),
            ("spider.circle-number", int(rng.integers(2, 4))),
            ("spider.space-radius", round(float(rng.uniform(60, 120)), 1)),
        ]
        if rng.random() < 0.3:
            opts.append(("spider.omit-center", "true"))
    elif kind == "town":
        if rng.random() < 0.5:  # a perturbed grid: junctions moved a few metres, streets not parallel
            dev = round(float(rng.uniform(2.0, 6.0)), 1)
            opts += _grid_layout(rng, (5, 9), (30, 80), (25, 70), (20, 60))
            opts += [("perturb-x", f"norm(0,{dev})"), ("perturb-y", f"norm(0,{dev})")]
        else:
            opts += _rand_layout(rng, (80, 160), (20, 35), (50, 110), (55, 85), (0.9, 0.98))
        if rng.random() < 0.6:  # some one-way streets
            opts.append(("bidi-probability", round(float(rng.uniform(0.7, 0.95)), 2)))
    else:
        opts += _rand_layout(rng, (25, 70), (50, 80), (120, 220), (45, 80), (0.8, 0.98))
        if rng.random() < 0.4:
            opts.append(("rand.grid", "true"))
    # The order of the draws is part of every network's identity: reordering them changes every
    # generated network (the commit that added `town` did, once; the model card says so).
    if kind == "town":
        lanes = 1 if rng.random() < 0.75 else 2
        width = float(rng.uniform(2.6, 3.4))
        speed = float(rng.uniform(8.3, 13.8))
    else:
        lanes = int(rng.choice([1, 2, 2, 3]))
        width = float(rng.uniform(2.9, 3.8))
        # sidewalks are guessed on roads up to 13.89 m/s: most networks are urban, some are faster
        speed = float(rng.uniform(11.0, 13.8)) if rng.random() < 0.85 else float(rng.uniform(16.0, 22.0))
    opts += [
        ("default.lanenumber", lanes),
        ("default.lanewidth", round(width, 2)),
        ("default.speed", round(speed, 2)),
        ("default-junction-type", JUNCTION_TYPES[int(rng.integers(len(JUNCTION_TYPES)))]),
        ("sidewalks.guess", "true"),
        ("default.sidewalk-width", round(float(rng.uniform(1.5, 3.5)), 2)),
        ("crossings.guess", "true"),
        ("default.crossing-width", round(float(rng.uniform(3.0, 5.0)), 2)),
        ("no-turnarounds", "true"),
        ("seed", seed),
    ]
    if lanes > 1 and rng.random() < 0.5:
        opts.append(("random-lanenumber", "true"))  # lane counts drawn per edge in [1, lanes]
    return tuple((k, str(v)) for k, v in opts)


def _suburb_options(rng: np.random.Generator, seed: int) -> tuple[tuple[str, str], ...]:
    """netgenerate options of a suburb: a perturbed grid or a sparse random layout (dead ends),
    and 1-3 street types with sidewalks beside 1-2 without, drawn per edge (``--random-type``).

    Why types: netgenerate has one lane count, width and speed per network; a type file gives
    each edge one of several. Sidewalks follow the speed (``sidewalks.guess`` within
    :data:`SIDEWALK_SPEED_BAND_MPS`), so the types without one are slow service streets or
    faster rural roads, as in OSM towns."""
    opts: list[tuple[str, object]] = []
    if rng.random() < 0.5:
        dev = round(float(rng.uniform(2.0, 8.0)), 1)
        opts += _grid_layout(rng, (4, 8), (40, 120), (35, 110), (20, 80))
        opts += [("perturb-x", f"norm(0,{dev})"), ("perturb-y", f"norm(0,{dev})")]
    else:
        opts += _rand_layout(rng, (60, 140), (30, 55), (70, 150), (50, 85), (0.75, 0.95))
    lo, hi = SIDEWALK_SPEED_BAND_MPS
    types = []
    for i in range(int(rng.integers(1, 4))):  # streets with sidewalks
        types.append((f"street{i}", int(rng.choice([1, 1, 2])), float(rng.uniform(2.8, 3.6)), float(rng.uniform(lo + 0.3, hi - 0.2))))
    for i in range(int(rng.integers(1, 3))):  # streets without
        if rng.random() < 0.6:  # service / living street
            types.append((f"service{i}", 1, float(rng.uniform(2.5, 3.2)), float(rng.uniform(4.0, lo - 0.3))))
        else:  # rural road
            types.append((f"rural{i}", int(rng.choice([1, 1, 2])), float(rng.uniform(3.0, 3.7)), float(rng.uniform(hi + 0.3, 22.0))))
    rows = [f'    <type id="{t}" numLanes="{n}" width="{w:.2f}" speed="{v:.2f}" priority="{2 if n > 1 else 1}"/>' for t, n, w, v in types]
    opts += [
        ("type-files", str(_write_types(rows))),
        ("random-type", "true"),
        ("default-junction-type", JUNCTION_TYPES[int(rng.integers(len(JUNCTION_TYPES)))]),
        ("sidewalks.guess", "true"),
        ("sidewalks.guess.min-speed", lo),
        ("sidewalks.guess.max-speed", hi),
        ("default.sidewalk-width", round(float(rng.uniform(1.5, 3.0)), 2)),
        ("crossings.guess", "true"),
        ("default.crossing-width", round(float(rng.uniform(3.0, 5.0)), 2)),
        ("no-turnarounds", "true"),
        ("seed", seed),
    ]
    return tuple((k, str(v)) for k, v in opts)


def _write_types(rows: list[str]) -> Path:
    """The edge-type file holding ``rows``, named by its content so the option (and with it the
    network's cache key) changes whenever a type does."""
    text = "\n".join(["<types>", *rows, "</types>"]) + "\n"
    path = cache_path("types", f"{hashlib.sha256(text.encode()).hexdigest()[:16]}.typ.xml")
    if not path.is_file():
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        tmp.replace(path)  # atomic: concurrent builders never read a half file
    return path


def _carpark_polygons(net_file: Path, rng: np.random.Generator, n: int) -> list[Polygon]:
    """Up to ``n`` rectangular car parks beside random roads, clear of every lane and junction."""
    net = read_net(net_file)
    occupied = []
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
            if len(shape) >= 2:
                occupied.append(LineString(shape).buffer(lane.getWidth() / 2.0 + 1.0))
    for node in net.getNodes():
        shape = node.getShape()
        if shape is not None and len(shape) >= 3:
            occupied.append(Polygon(np.asarray(shape)[:, :2]).buffer(2.0))
    if not occupied:
        return []
    blocked = unary_union(occupied)
    edges = sorted(
        (e for e in net.getEdges(withInternal=False) if is_drivable(e) and e.getLength() > 40.0),
        key=lambda e: e.getID(),
    )
    out: list[Polygon] = []
    for _ in range(4 * n):
        if len(out) >= n or not edges:
            break
        edge = edges[int(rng.integers(len(edges)))]
        lanes = edge.getLanes()
        right = np.asarray(lanes[0].getShape(), dtype=np.float64)[:, :2]
        if len(right) < 2:
            continue
        line = LineString(right)
        length = min(line.length * float(rng.uniform(0.4, 0.8)), 60.0)
        start = float(rng.uniform(0.1, 0.9)) * (line.length - length)
        a = np.asarray(line.interpolate(start).coords[0])
        b = np.asarray(line.interpolate(start + length).coords[0])
        d = (b - a) / (np.linalg.norm(b - a) + 1e-9)
        normal = np.array([d[1], -d[0]])  # to the right of the driving direction
        gap = lanes[0].getWidth() / 2.0 + float(rng.uniform(4.0, 7.0))  # beyond the sidewalk
        depth = float(rng.uniform(12.0, 30.0))
        rect = Polygon([a + normal * gap, b + normal * gap, b + normal * (gap + depth), a + normal * (gap + depth)])
        free = rect.difference(blocked)
        for other in out:
            free = free.difference(other.buffer(2.0))
        if free.is_empty:
            continue
        piece = max(getattr(free, "geoms", [free]), key=lambda g: g.area)
        if piece.geom_type == "Polygon" and piece.area > 150.0:
            out.append(piece.simplify(0.2))
    return out


def _write_carparks(path: Path, polys: list[Polygon]) -> None:
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<!-- generated by scenarios.procedural -->", "<additional>"]
    for i, poly in enumerate(polys):
        shape = " ".join(f"{x:.2f},{y:.2f}" for x, y in np.asarray(poly.exterior.coords)[:-1])
        lines.append(f'    <poly id="carpark{i}" type="parking" color="0.5,0.5,0.5" fill="1" layer="0" shape="{shape}"/>')
    lines.append("</additional>")
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)  # atomic: concurrent builders never read a half file


def procedural_scenario(kind: str, seed: int) -> Scenario:
    """The scenario of network ``seed`` of ``kind``: built (cached) network, car parks, demand."""
    if kind not in KINDS:
        raise ScenarioError(f"unknown procedural kind {kind!r}; use one of {list(KINDS)}")
    seed = check_seed(seed, f"procedural {kind} network")  # before netgenerate sees it
    rng = np.random.default_rng([int(seed), KINDS.index(kind), 0xB0AD])
    spec = NetworkSpec("netgenerate", options=_netgenerate_options(kind, rng, seed))
    net_file = build_network(spec)
    key = hashlib.sha256(f"{net_file}|{seed}|{kind}|v{_VERSION}".encode()).hexdigest()[:12]
    add = cache_path("nets", net_file.parent.name, f"carparks-{key}.add.xml")
    park_rng = np.random.default_rng([int(seed), KINDS.index(kind), 0xCA4])
    if not add.is_file():
        _write_carparks(add, _carpark_polygons(net_file, park_rng, int(park_rng.integers(2, 6))))
    n_edges = len(read_net(net_file).getEdges(withInternal=False))
    mix = rng.dirichlet([8.0, 0.6, 0.5, 0.4, 0.4, 0.3])
    types = ("car", "van", "truck", "bus", "motorcycle", "bicycle")
    demand = DemandSpec(
        period_s=round(float(rng.uniform(0.5, 3.0)), 2),
        initial_vehicles=int(rng.uniform(0.6, 2.0) * n_edges),
        fringe_factor=5.0,
        vehicle_mix=tuple((t, round(float(w), 3)) for t, w in zip(types, mix)),
        sigma=round(float(rng.uniform(0.2, 0.7)), 2),
        pedestrian_period_s=round(float(rng.uniform(2.0, 8.0)), 1),
    )
    return Scenario(
        name=procedural_name(kind, seed),
        network=NetworkSpec("netgenerate", options=spec.options, additional=(add,)),
        demand=demand,
        ego=EgoSpec(random_route_m=round(float(rng.uniform(400, 800)), 0)),
        duration_s=60.0,
        seed=int(seed),
        description=f"procedural {kind} network, seed {seed}",
    )


def load_procedural(name: str) -> Scenario:
    """:func:`procedural_scenario` of ``procedural:KIND:SEED`` (the load_scenario hook)."""
    return procedural_scenario(*parse_name(name))


def procedural_names(seeds: range | list[int], kinds: tuple[str, ...] = KINDS) -> list[str]:
    """Scenario names for every (seed, kind), kinds interleaved: ``seeds`` must not mix train and held-out."""
    seeds = list(seeds)
    if seeds and (min(seeds) < HELD_OUT_SEED_OFFSET <= max(seeds)):
        raise ScenarioError(
            f"procedural seeds {min(seeds)}..{max(seeds)} straddle the held-out offset "
            f"{HELD_OUT_SEED_OFFSET}; keep training seeds below it and evaluation seeds above"
        )
    return [procedural_name(k, s) for s in seeds for k in kinds]


register_scenario_prefix(PREFIX, load_procedural)
