"""Fitting the surrogate to IoU tables: the paper's, or a real network's robustness records.

Why: the surrogate's closed-loop effects are only as credible as its calibration, so the fit is
code that runs, deterministically: fixed GT frame sets (SUMO scenarios and episode seeds), common
random numbers (every evaluation reseeds the model identically, so the IoU is a deterministic,
monotone function of each parameter), and a fixed bisection schedule. Every IoU comes from
:class:`metrics.iou.IoUAccumulator` (dataset-level sums, official rules). Validation reuses the
code path of the closed loop (:func:`profiles.params_of`) on scenarios the fit never saw.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bevcontract import DEFAULT_GRID, MAP_CLASSES, BEVTarget, records
from bevcontract.errors import FileFormatError, UsageError
from metrics.iou import IoUAccumulator
from scenarios import load_scenario
from sim.closedloop.planner import default_ego_T_ref
from sim.closedloop.surrogate.model import RING_NAMES, SurrogatePEM, fixed
from sim.closedloop.surrogate.profiles import PAPER_TARGETS, params_of, paper_reach_m
from sim.sensors.gt import rasterize_target
from sim.world.sumo import SumoWorld

#: Fewest GT frames a fit accepts, and fewest evaluated frames per (model, run) of a records fit.
MIN_FIT_FRAMES = 8
#: Fit frames: the robustness job's default scenarios (what a measured profile was measured on).
FIT_SCENARIOS: tuple[str, ...] = ("urban_grid", "highway", "unprotected_turn")
#: Validation frames: scenarios the fit never sees (one on a real SUMO-shipped network).
VALIDATION_SCENARIOS: tuple[str, ...] = ("stop_and_go", "onramp_merge", "stopped_vehicle", "braunschweig_fokr")
FIT_SEED = 2000
VALIDATION_SEED = 3000
#: Bisection brackets: ring miss rate, condition miss scale, reach (m) and reach scale (m),
#: condition map scale.
MISS_RANGE = (0.0, 1.0)
MISS_SCALE_RANGE = (0.2, 3.0)
REACH_RANGE_M = (0.0, 90.0)
MAP_SCALE_RANGE = (0.2, 2.0)
#: False-positive blobs per frame (measured profiles; the network may over-predict a lot).
FP_RATE_RANGE = (0.0, 256.0)
#: Phantom objects per frame and ring, and cells per phantom (measured profiles).
PHANTOM_RATE_RANGE = (0.0, 64.0)
#: Ring misses held while the phantoms are fitted (phantom counts hardly depend on them).
PHANTOM_FIT_MISS = 0.2
#: Growth of kept vehicle blobs (cells), its value before the fit, and rounds of (ring misses to
#: recall, then growth to FP cells).
GROW_RANGE_CELLS = (0.0, 6.0)
GROW_START_CELLS = 1.5
RECALL_GROW_ROUNDS = 2
#: Cover of found cars (share of their cells, per ring; records with true-object counts):
#: bracket, and rounds of (misses to object recall, cover to cell recall, growth to FP cells).
COVER_RANGE = (0.05, 1.0)
OBJECT_ROUNDS = 3
PHANTOM_CELLS_RANGE = (4.0, 160.0)
#: Rounds of (false positives given misses, then misses given false positives): the false-positive
#: cell count depends on the misses only through the shifted blobs, so a few rounds settle both.
FP_ROUNDS = 3
#: Measured profiles: reach of a map class the fit frames do not hold (nothing to fit it to).
ABSENT_REACH_M = 30.0


@dataclass(frozen=True)
class FrameSet:
    """A deterministic set of GT frames: ``episodes`` per scenario, one keyframe every ``stride``
    steps after ``warmup_steps``, at most ``frames_per_episode`` per episode; episode e of
    scenario i uses seed ``seed + 100 * i + e``."""

    scenarios: tuple[str, ...]
    seed: int
    episodes: int = 4
    frames_per_episode: int = 8
    stride: int = 5
    warmup_steps: int = 20


def gt_frames(fs: FrameSet) -> list[BEVTarget]:
    """The frames of ``fs`` (GT with visibility, in the closed loop's reference-camera grid)."""
    ego_T_ref = default_ego_T_ref()
    out: list[BEVTarget] = []
    for i, name in enumerate(fs.scenarios):
        for e in range(fs.episodes):
            with SumoWorld(load_scenario(name)) as world:
                state = world.reset(fs.seed + 100 * i + e)
                for _ in range(fs.warmup_steps):
                    if world.done:
                        break
                    state = world.step()
                taken = 0
                while taken < fs.frames_per_episode and not world.done:
                    out.append(rasterize_target(state, ego_T_ref))
                    taken += 1
                    for _ in range(fs.stride):
                        if world.done:
                            break
                        state = world.step()
    return out


def fingerprint(targets: Sequence[BEVTarget]) -> str:
    """First 16 hex digits of a sha256 over every target's rasters (detects changed frames)."""
    h = hashlib.sha256()
    for t in targets:
        for a in (t.vehicle, t.map, t.valid):
            h.update(np.ascontiguousarray(a, dtype=np.uint8).tobytes())
    return h.hexdigest()[:16]


def check_frames(targets: Sequence[BEVTarget], what: str) -> None:
    """A fit needs MIN_FIT_FRAMES frames and GT vehicles in every ring (UsageError otherwise)."""
    if len(targets) < MIN_FIT_FRAMES:
        raise UsageError(
            f"{what}: {len(targets)} GT frames, a fit needs at least {MIN_FIT_FRAMES}; "
            "raise --episodes or --frames-per-episode, or add --scenarios"
        )
    acc = IoUAccumulator(DEFAULT_GRID)
    for t in targets:
        acc.update(np.zeros((8, *t.vehicle.shape), np.float32), t, "day")
    unions = acc.sums()["all"]["vehicle_unions"][1:]
    empty = [r for r, u in zip(RING_NAMES, unions, strict=True) if u == 0]
    if empty:
        raise UsageError(
            f"{what}: no GT vehicle in ring(s) {', '.join(empty)} over {len(targets)} frames; "
            "raise --episodes or --frames-per-episode, or add --scenarios"
        )


# --- evaluation ----------------------------------------------------------------------------------


def iou_table(acc: IoUAccumulator) -> dict[str, float]:
    """The cells a fit matches, from an accumulator's result (percent): ``vehicle``,
    ``vehicle_<ring>``, ``map`` (official mean over non-zero classes, as the paper's map
    figures), ``map_<class>`` and, where the counts hold predicted cells, ``vehicle_fp_cells``
    (predicted vehicle cells outside the GT, inside valid, per frame: what precision hides
    behind an IoU), ``vehicle_precision`` and ``vehicle_recall`` / ``vehicle_recall_<ring>``
    (share of the GT vehicle cells predicted); where they hold true-object counts,
    ``vehicle_object_recall_<ring>`` (share of true vehicles with a predicted cell); where they hold phantom objects, ``phantoms`` and
    ``phantoms_<ring>`` (per frame), ``phantom_on_drivable_<ring>`` (share; 0.5 for a ring
    without any) and ``phantom_cells`` (mean cells per phantom)."""
    res = acc.result()
    out = {"vehicle": float(res["vehicle_iou"] or 0.0)}
    for name in RING_NAMES:
        out[f"vehicle_{name}"] = float(res["vehicle_iou_rings"][name] or 0.0)
    s = acc.sums()["all"]
    if "vehicle_predicted" in s and s["n_frames"]:
        out["vehicle_fp_cells"] = (s["vehicle_predicted"][0] - s["vehicle_intersections"][0]) / s["n_frames"]
        out["vehicle_precision"] = float(res["vehicle_precision"] or 0.0)
        # recall: intersections over GT cells (union - predicted + intersection), all and per ring
        for k, key in enumerate(["vehicle_recall", *(f"vehicle_recall_{r}" for r in RING_NAMES)]):
            i, u, p = (int(s[c][k]) for c in ("vehicle_intersections", "vehicle_unions", "vehicle_predicted"))
            out[key] = 100.0 * i / (u - p + i) if u - p + i > 0 else 0.0
    if "vehicle_objects" in s and s["n_frames"]:
        for name in RING_NAMES:  # share of true vehicles with a predicted cell (0 for a ring without any)
            out[f"vehicle_object_recall_{name}"] = float(res["vehicle_object_recall_rings"][name] or 0.0)
    ph = res.get("vehicle_phantoms")
    if ph is not None:
        out["phantoms"] = ph["per_frame"]
        for name in RING_NAMES:
            out[f"phantoms_{name}"] = ph["per_frame_rings"][name]
            share = ph["on_drivable_rings"][name]
            out[f"phantom_on_drivable_{name}"] = 0.5 if share is None else float(share)
        out["phantom_cells"] = float(ph["cells_per_blob"] or 0.0)
    out["map"] = float(res["map_miou_official"] or 0.0)
    for c in MAP_CLASSES:
        out[f"map_{c}"] = float(res["map_iou"][c] or 0.0)
    return out


def evaluate(params: dict[str, Any], targets: Sequence[BEVTarget], seed: int = 0, repeats: int = 2) -> dict[str, float]:
    """Dataset-level IoU (%) of the model with ``params`` on ``targets`` over ``repeats`` draws.

    Deterministic per ``seed``: draw r uses ``default_rng([seed, r])`` (common random numbers).
    """
    pem = SurrogatePEM(params)
    acc = IoUAccumulator(DEFAULT_GRID)
    for r in range(repeats):
        pem.reset(np.random.default_rng([seed, r]))
        for t in targets:
            acc.update(pem.apply(t), t, "day")
    return iou_table(acc)


def bisect_many(
    fn: Callable[[list[float]], list[float]],
    brackets: Sequence[tuple[float, float]],
    goals: Sequence[float],
    decreasing: Sequence[bool],
    iters: int,
) -> list[float]:
    """Solve fn(x)[k] = goals[k] for every k at once (each value monotone mainly in its own x[k]).

    One evaluation of ``fn`` per iteration moves every bracket; the result is the mid-points,
    rounded to 4 decimals so the stored numbers are exactly the ones evaluated.
    """
    lo = [float(b[0]) for b in brackets]
    hi = [float(b[1]) for b in brackets]
    for _ in range(iters):
        mid = [0.5 * (a + b) for a, b in zip(lo, hi, strict=True)]
        vals = fn(mid)
        for k, (v, g, dec) in enumerate(zip(vals, goals, decreasing, strict=True)):
            if (v > g) == dec:
                lo[k] = mid[k]
            else:
                hi[k] = mid[k]
    return [round(0.5 * (a + b), 4) for a, b in zip(lo, hi, strict=True)]


@dataclass(frozen=True)
class FitSettings:
    """The optimiser: noise draws per evaluation, bisection iterations, seed."""

    repeats: int = 2
    iters: int = 12
    seed: int = 0


def _fit_rings_and_reach(
    targets: Sequence[BEVTarget],
    ring_goals: Sequence[float],
    reach_of: Callable[[list[float]], dict[str, float]],
    reach_cells: Sequence[str],
    reach_goals: Sequence[float],
    fs: FitSettings,
    base: dict[str, Any] | None = None,
) -> tuple[list[float], list[float]]:
    """Ring miss rates and map reach parameters in one simultaneous bisection.

    ``reach_of`` turns the reach unknowns into the per-class ``reach_m``; ``reach_cells`` are the
    IoU cells they are fitted to; ``base``: other parameters held fixed (e.g. ``fp_rate``).
    Vehicles and map draw separately, so the two groups do not disturb each other; between
    rings the cross-talk (blobs straddling a ring edge) is small.
    """
    def fn(x: list[float]) -> list[float]:
        ev = evaluate({**(base or {}), "miss": x[:3], "reach_m": reach_of(x[3:])}, targets, fs.seed, fs.repeats)
        return [ev[f"vehicle_{r}"] for r in RING_NAMES] + [ev[n] for n in reach_cells]

    x = bisect_many(
        fn,
        [MISS_RANGE] * 3 + [REACH_RANGE_M] * len(reach_cells),
        [*ring_goals, *reach_goals],
        [True] * 3 + [False] * len(reach_cells),
        fs.iters,
    )
    return x[:3], x[3:]


def fit_paper(name: str, targets: Sequence[BEVTarget], fs: FitSettings) -> dict[str, Any]:
    """A paper profile. At day (the reference): the ring miss rates (ring table), the reach of
    drivable area and lane divider (baseline table) and one reach scale for the other classes
    (day map IoU). Then per rain / night: the miss scale (vehicle IoU, relative to day) and the
    map scale (map IoU)."""
    goal = PAPER_TARGETS[name]
    day_veh, day_map = goal["cond"]["day"]
    own = list(goal["classes"])  # classes with their own IoU in the paper: their own reach

    def reach_of(x: list[float]) -> dict[str, float]:
        return paper_reach_m(x[0], dict(zip(own, x[1:], strict=True)))

    miss, x = _fit_rings_and_reach(
        targets, [goal["rings"][r] for r in RING_NAMES], reach_of,
        ["map", *(f"map_{c}" for c in own)], [day_map, *goal["classes"].values()], fs,
    )
    scale_m = x[0]
    params = {"miss": miss, "reach_m": reach_of(x)}
    day_achieved = evaluate(params, targets, fs.seed, fs.repeats)["vehicle"]
    conditions: dict[str, dict[str, float]] = {"day": dict(fixed("day_reference"))}
    fit_goals: dict[str, dict[str, float]] = {}
    for cond in ("rain", "night"):
        veh, mp = goal["cond"][cond]
        veh_goal = round(veh / day_veh * day_achieved, 4)

        def fn(x: list[float]) -> list[float]:
            ev = evaluate({**params, "miss_scale": x[0], "map_scale": x[1]}, targets, fs.seed, fs.repeats)
            return [ev["vehicle"], ev["map"]]

        s_veh, s_map = bisect_many(fn, [MISS_SCALE_RANGE, MAP_SCALE_RANGE], [veh_goal, mp], [True, False], fs.iters)
        conditions[cond] = {"miss_scale": s_veh, "map_scale": s_map}
        fit_goals[cond] = {"vehicle": veh_goal, "map": mp}
    return {
        "kind": "paper",
        "params": {**params, "reach_scale_m": scale_m},
        "conditions": conditions,
        "fit_goals": fit_goals,
    }


def fit_measured(table: dict[str, float], targets: Sequence[BEVTarget], fs: FitSettings) -> dict[str, Any]:
    """A measured profile: one reach per map class to the network's class IoUs (a class absent
    from the fit frames gets ``ABSENT_REACH_M``) and the vehicle errors, by what the records hold:

    * true-object and phantom counts (and predicted cells): phantom rate per ring and size to the
      network's phantoms, then ring misses to its per-ring object recall (cars found), the cover
      of found cars per ring to its cell recall, and blob growth to its false-positive cells per
      frame (ring IoU and precision are the checks);
    * phantom counts without true-object counts (older records): as above, but ring misses to
      the cell recall and no cover, so a network with tight blobs reads as one that misses cars;
    * predicted cells only (older records): ``fp_rate`` to the false-positive cells and ring
      misses to the ring IoUs, in turn;
    * neither: ring misses to the ring IoUs (``fp_rate`` stays the fixed assumption).

    Why the false positives matter: two networks with the same IoU can miss vehicles or
    hallucinate them, and the planner brakes for phantoms but drives into misses.
    """
    present = _present_classes(targets)
    names = [f"map_{c}" for c in present]

    def reach_of(x: list[float]) -> dict[str, float]:
        r = {c: ABSENT_REACH_M for c in MAP_CLASSES}
        r.update({c: float(v) for c, v in zip(present, x, strict=True)})
        return r

    ring_goals = [table[f"vehicle_{r}"] for r in RING_NAMES]
    fitted = list(names)
    params: dict[str, Any] = {}
    miss = [0.5, 0.5, 0.5]
    if "phantoms_0-20m" in table and "vehicle_recall_0-20m" in table:
        fitted += [f"phantoms_{r}" for r in RING_NAMES] + ["phantom_cells"]
        fitted += [f"vehicle_recall_{r}" for r in RING_NAMES] + ["vehicle_fp_cells"]
        phantoms = _phantom_start(table)
        hold = [PHANTOM_FIT_MISS] * 3
        phantoms["blob_cells"] = _fit_phantom_size(table, hold, phantoms, targets, fs)
        phantoms["per_frame_rings"] = _fit_phantom_rates(table, hold, phantoms, targets, fs)
        params["phantoms"] = phantoms
        if "vehicle_object_recall_0-20m" in table:
            fitted += [f"vehicle_object_recall_{r}" for r in RING_NAMES]
            miss, params["cover"], params["grow_cells"] = _fit_objects_cover_and_growth(table, phantoms, targets, fs)
        else:
            miss, params["grow_cells"] = _fit_recall_and_growth(table, phantoms, targets, fs)
        reach = _fit_reach(targets, reach_of, names, [table[n] for n in names], fs)
    elif "vehicle_fp_cells" in table:
        fitted.append("vehicle_fp_cells")
        for _ in range(FP_ROUNDS):
            params["fp_rate"] = _fit_fp_rate(table["vehicle_fp_cells"], miss, targets, fs)
            miss, reach = _fit_rings_and_reach(targets, ring_goals, reach_of, names, [table[n] for n in names], fs, params)
    else:
        miss, reach = _fit_rings_and_reach(targets, ring_goals, reach_of, names, [table[n] for n in names], fs)
    params.update({"miss": miss, "reach_m": reach_of(reach)})
    return {"kind": "measured", "params": params, "conditions": {}, "fitted_cells": fitted}


def _fit_fp_rate(goal_cells: float, miss: list[float], targets: Sequence[BEVTarget], fs: FitSettings) -> float:
    """``fp_rate`` whose false-positive vehicle cells per frame match ``goal_cells`` (misses held)."""

    def fn(x: list[float]) -> list[float]:
        ev = evaluate({"miss": miss, "reach_m": {c: 0.0 for c in MAP_CLASSES}, "fp_rate": x[0]}, targets, fs.seed, fs.repeats)
        return [ev["vehicle_fp_cells"]]

    return bisect_many(fn, [FP_RATE_RANGE], [goal_cells], [False], fs.iters + 4)[0]


def _phantom_start(goal: dict[str, float]) -> dict[str, Any]:
    """Phantom parameters before the fit: rates at the goal counts, the car-sized blob, and the
    network's own share on the drivable area per ring (where blobs are placed, not a rate)."""
    h, w = fixed("fp_blob_cells")
    return {
        "per_frame_rings": [goal[f"phantoms_{r}"] for r in RING_NAMES],
        "on_drivable_rings": [round(goal[f"phantom_on_drivable_{r}"], 4) for r in RING_NAMES],
        "blob_cells": float(h * w),
    }


def _fit_phantom_size(
    goal: dict[str, float], miss: list[float], phantoms: dict[str, Any], targets: Sequence[BEVTarget], fs: FitSettings
) -> float:
    """Blob size (cells) whose phantoms have the network's mean size, rates and misses held."""

    def fn(x: list[float]) -> list[float]:
        ph = {**phantoms, "blob_cells": x[0]}
        return [evaluate({"miss": miss, "reach_m": {c: 0.0 for c in MAP_CLASSES}, "phantoms": ph}, targets, fs.seed, fs.repeats)["phantom_cells"]]

    return bisect_many(fn, [PHANTOM_CELLS_RANGE], [goal["phantom_cells"]], [False], fs.iters + 4)[0]


def _fit_phantom_rates(
    goal: dict[str, float], miss: list[float], phantoms: dict[str, Any], targets: Sequence[BEVTarget], fs: FitSettings
) -> list[float]:
    """Phantom rates per ring whose counted phantoms match the network's, size and misses held.

    Counted phantoms hardly depend on the misses (a phantom is a blob more than
    ``metrics.iou.PHANTOM_CLEARANCE_CELLS`` from every GT vehicle, kept or missed), so this and
    the ring misses can be fitted in turn.
    """

    def fn(x: list[float]) -> list[float]:
        ph = {**phantoms, "per_frame_rings": x}
        ev = evaluate({"miss": miss, "reach_m": {c: 0.0 for c in MAP_CLASSES}, "phantoms": ph}, targets, fs.seed, fs.repeats)
        return [ev[f"phantoms_{r}"] for r in RING_NAMES]

    goals = [goal[f"phantoms_{r}"] for r in RING_NAMES]
    return bisect_many(fn, [PHANTOM_RATE_RANGE] * 3, goals, [False] * 3, fs.iters + 4)


def _fit_recall_and_growth(
    goal: dict[str, float], phantoms: dict[str, Any], targets: Sequence[BEVTarget], fs: FitSettings
) -> tuple[list[float], float]:
    """Ring misses to the network's per-ring recall and blob growth (cells) to its false-positive
    cells per frame, phantoms held: ``RECALL_GROW_ROUNDS`` rounds of (misses with the growth
    held, then growth with the misses held).

    Why recall and not IoU: an IoU cannot tell a missed car from a smeared one, and the planner
    drives into the first. Recall depends on the misses (growth only adds cells around kept
    blobs, and wins back a little of a shifted blob), so the rounds settle fast; the ring IoUs
    follow and are the check. Why in turn and not in one simultaneous bisection: the FP cells
    depend on the misses too, and a simultaneous bisection's first growth decisions, taken at
    misses far from their solution, cannot be undone.
    """
    base = {"reach_m": {c: 0.0 for c in MAP_CLASSES}, "phantoms": phantoms}
    miss, grow = [PHANTOM_FIT_MISS] * 3, GROW_START_CELLS
    for _ in range(RECALL_GROW_ROUNDS):

        def fn_miss(x: list[float], grow: float = grow) -> list[float]:
            ev = evaluate({**base, "miss": x, "grow_cells": grow}, targets, fs.seed, fs.repeats)
            return [ev[f"vehicle_recall_{r}"] for r in RING_NAMES]

        miss = bisect_many(fn_miss, [MISS_RANGE] * 3, [goal[f"vehicle_recall_{r}"] for r in RING_NAMES], [True] * 3, fs.iters)

        def fn_grow(x: list[float], miss: list[float] = miss) -> list[float]:
            return [evaluate({**base, "miss": miss, "grow_cells": x[0]}, targets, fs.seed, fs.repeats)["vehicle_fp_cells"]]

        grow = bisect_many(fn_grow, [GROW_RANGE_CELLS], [goal["vehicle_fp_cells"]], [False], fs.iters + 4)[0]
    return miss, grow


def _fit_objects_cover_and_growth(
    goal: dict[str, float], phantoms: dict[str, Any], targets: Sequence[BEVTarget], fs: FitSettings
) -> tuple[list[float], list[float], float]:
    """Ring misses to the network's object recall per ring, the cover of found cars per ring to
    its cell recall, and blob growth to its false-positive cells per frame, phantoms held:
    ``OBJECT_ROUNDS`` rounds of the three in turn.

    Why: a network may find nearly every car yet mark only part of it (tight or offset blobs).
    Misses fitted to the cell recall turn that into cars that are not seen, and the closed loop
    then drives into them. Here the misses are the cars the network does not find, the cover
    the part of a found car it marks, and the growth its spill; each moves mainly its own
    figure (the cover never touches false positives, the growth never touches true cells).
    """
    base = {"reach_m": {c: 0.0 for c in MAP_CLASSES}, "phantoms": phantoms}
    miss, cover, grow = [PHANTOM_FIT_MISS] * 3, [1.0] * 3, GROW_START_CELLS
    for _ in range(OBJECT_ROUNDS):

        def fn_miss(x: list[float], cover: list[float] = cover, grow: float = grow) -> list[float]:
            ev = evaluate({**base, "miss": x, "cover": cover, "grow_cells": grow}, targets, fs.seed, fs.repeats)
            return [ev[f"vehicle_object_recall_{r}"] for r in RING_NAMES]

        miss = bisect_many(fn_miss, [MISS_RANGE] * 3, [goal[f"vehicle_object_recall_{r}"] for r in RING_NAMES], [True] * 3, fs.iters)

        def fn_cover(x: list[float], miss: list[float] = miss, grow: float = grow) -> list[float]:
            ev = evaluate({**base, "miss": miss, "cover": x, "grow_cells": grow}, targets, fs.seed, fs.repeats)
            return [ev[f"vehicle_recall_{r}"] for r in RING_NAMES]

        cover = bisect_many(fn_cover, [COVER_RANGE] * 3, [goal[f"vehicle_recall_{r}"] for r in RING_NAMES], [False] * 3, fs.iters)

        def fn_grow(x: list[float], miss: list[float] = miss, cover: list[float] = cover) -> list[float]:
            ev = evaluate({**base, "miss": miss, "cover": cover, "grow_cells": x[0]}, targets, fs.seed, fs.repeats)
            return [ev["vehicle_fp_cells"]]

        grow = bisect_many(fn_grow, [GROW_RANGE_CELLS], [goal["vehicle_fp_cells"]], [False], fs.iters + 4)[0]
    return miss, cover, grow


def _fit_reach(
    targets: Sequence[BEVTarget],
    reach_of: Callable[[list[float]], dict[str, float]],
    reach_cells: Sequence[str],
    reach_goals: Sequence[float],
    fs: FitSettings,
) -> list[float]:
    """Map reach per class to the class IoUs (the map draws from its own stream, so the vehicle
    parameters do not move it; every vehicle is dropped here, the cheapest evaluation)."""
    if not reach_cells:
        return []

    def fn(x: list[float]) -> list[float]:
        ev = evaluate({"miss": [1.0] * 3, "reach_m": reach_of(x)}, targets, fs.seed, fs.repeats)
        return [ev[n] for n in reach_cells]

    return bisect_many(fn, [REACH_RANGE_M] * len(reach_cells), list(reach_goals), [False] * len(reach_cells), fs.iters)


def _present_classes(targets: Sequence[BEVTarget]) -> list[str]:
    """Map classes with GT cells in ``targets`` (only those can be fitted)."""
    return [c for k, c in enumerate(MAP_CLASSES) if any(t.map[k].any() for t in targets)]


# --- validation ----------------------------------------------------------------------------------


def report_rows(profile: dict[str, Any], fit_t: Sequence[BEVTarget], val_t: Sequence[BEVTarget], fs: FitSettings) -> list[dict[str, Any]]:
    """Per cell: the target, what the fit aimed for, and the IoU achieved on the fit frames (the
    fit's own draws) and on held-out frames (other scenarios, fresh draws), at exactly the
    parameters the closed loop loads (:func:`profiles.params_of`)."""
    rows: list[dict[str, Any]] = []

    def ev(cond: str, t: Sequence[BEVTarget], seed: int) -> dict[str, float] | None:
        return evaluate(params_of(profile, cond), t, seed, fs.repeats) if t else None

    def both(cond: str) -> tuple[Any, Any]:
        """(fit frames with the fit's own draws, held-out frames with fresh draws)."""
        return ev(cond, fit_t, fs.seed), ev(cond, val_t, fs.seed + 1)

    def add(cell: str, target: float | None, fit_goal: float | None, key: str, cond: str, a: Any, b: Any) -> None:
        rows.append({
            "cell": cell, "condition": cond,
            "target": None if target is None else round(float(target), 1),
            "fit_goal": None if fit_goal is None else round(float(fit_goal), 1),
            "fit": round(a[key], 1), "held_out": None if b is None else round(b[key], 1),
        })  # fmt: skip

    a_day, b_day = both("day")
    if profile["kind"] == "paper":
        goal = profile["targets"]
        for r in RING_NAMES:
            add(f"vehicle {r}", goal["rings"][r], goal["rings"][r], f"vehicle_{r}", "day", a_day, b_day)
        add("vehicle 0-50m", goal["overall_vehicle"], None, "vehicle", "day", a_day, b_day)
        for c, v in goal["classes"].items():
            add(f"{c} (all conditions)", v, v, f"map_{c}", "day", a_day, b_day)
        for cond in ("day", "rain", "night"):
            a, b = (a_day, b_day) if cond == "day" else both(cond)
            veh, mp = goal["cond"][cond]
            fg = profile.get("fit_goals", {}).get(cond, {})
            add(f"{cond} vehicle", veh, fg.get("vehicle"), "vehicle", cond, a, b)
            add(f"{cond} map", mp, mp, "map", cond, a, b)
    else:
        goal = profile["targets"]
        fitted_cells = profile.get("fitted_cells", [])
        recall_fitted = f"vehicle_recall_{RING_NAMES[0]}" in fitted_cells  # then the ring IoUs are checks
        for r in RING_NAMES:
            add(f"vehicle {r}", goal[f"vehicle_{r}"], None if recall_fitted else goal[f"vehicle_{r}"], f"vehicle_{r}", "any", a_day, b_day)
        add("vehicle 0-50m", goal["vehicle"], None, "vehicle", "any", a_day, b_day)
        if recall_fitted:
            for r in RING_NAMES:
                add(f"vehicle recall {r}", goal[f"vehicle_recall_{r}"], goal[f"vehicle_recall_{r}"], f"vehicle_recall_{r}", "any", a_day, b_day)
        if f"vehicle_object_recall_{RING_NAMES[0]}" in fitted_cells:
            for r in RING_NAMES:
                key = f"vehicle_object_recall_{r}"
                add(f"vehicle object recall {r}", goal[key], goal[key], key, "any", a_day, b_day)
        fitted = {c for c in MAP_CLASSES if f"map_{c}" in fitted_cells}
        for c in MAP_CLASSES:
            add(f"map {c}", goal[f"map_{c}"], goal[f"map_{c}"] if c in fitted else None, f"map_{c}", "any", a_day, b_day)
        add("map (official mean)", goal["map"], None, "map", "any", a_day, b_day)
        if "vehicle_fp_cells" in goal:
            fp_fitted = "vehicle_fp_cells" in fitted_cells
            add("vehicle FP cells / frame", goal["vehicle_fp_cells"], goal["vehicle_fp_cells"] if fp_fitted else None, "vehicle_fp_cells", "any", a_day, b_day)
            add("vehicle precision", goal["vehicle_precision"], None, "vehicle_precision", "any", a_day, b_day)
        if "phantoms_0-20m" in goal:
            for r in RING_NAMES:
                add(f"phantoms / frame {r}", goal[f"phantoms_{r}"], goal[f"phantoms_{r}"], f"phantoms_{r}", "any", a_day, b_day)
            add("phantom size (cells)", goal["phantom_cells"], goal["phantom_cells"], "phantom_cells", "any", a_day, b_day)
    return rows


# --- measured targets from robustness records ------------------------------------------------------


def records_tables(run_dir: Path) -> tuple[dict[tuple[str, str], dict[str, Any]], list[Path]]:
    """Per (model, run) of a robustness run folder: its IoU table, frame count and fingerprint.

    Reads every ``records*.jsonl`` (torn last lines do not count, as in the job itself) and sums
    each frame's raw counts with :meth:`IoUAccumulator.from_result` / ``merge``.
    """
    if not run_dir.is_dir():
        raise FileFormatError(f"--from {run_dir}: not a folder; pass the --out folder of 'python -m bevcar.robustness'")
    files = sorted(run_dir.glob("records*.jsonl"))
    if not files:
        raise FileFormatError(
            f"--from {run_dir}: no records*.jsonl in this folder; pass the --out folder of a "
            "'python -m bevcar.robustness' run"
        )
    groups: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for f in records.read_all(files):
        for r in f.records:
            if not all(k in r for k in ("model", "run", "frame_index", "sums")):
                raise FileFormatError(
                    f"--from {run_dir}: a record lacks model / run / frame_index / sums; this is "
                    "not a 'python -m bevcar.robustness' run folder"
                )
            groups.setdefault((str(r["model"]), str(r["run"])), {})[int(r["frame_index"])] = r
    if not groups:
        raise FileFormatError(f"--from {run_dir}: the records files hold no complete record; run the robustness job first")
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for key, frames in sorted(groups.items()):
        acc = IoUAccumulator(DEFAULT_GRID)
        h = hashlib.sha256()
        for idx in sorted(frames):
            try:
                acc.merge(IoUAccumulator.from_result({"sums": frames[idx]["sums"]}))
            except ValueError as exc:
                raise FileFormatError(f"--from {run_dir}: record {key} frame {idx}: {exc}") from None
            h.update(json.dumps([idx, frames[idx]["sums"]], sort_keys=True).encode())
        out[key] = {"table": iou_table(acc), "frames": len(frames), "fingerprint": h.hexdigest()[:16]}
    return out, files


def frameset_meta(fs: FrameSet, targets: Sequence[BEVTarget]) -> dict[str, Any]:
    """How a frame set was made and what it holds (stored with every fitted profile)."""
    return {**asdict(fs), "scenarios": list(fs.scenarios), "n_frames": len(targets), "fingerprint": fingerprint(targets)}
