"""The perception error model itself: how a fitted parameter set perturbs one GT BEV raster.

Why: the closed loop needs thousands of perception calls per second; the network runs at a few
Hz on CPU. The model perturbs the GT the way a BEV segmentation network errs, per frame, seeded
per episode:

* range-dependent misses: each GT vehicle blob is dropped with probability ``miss[ring]`` of the
  distance ring of its centre, times the condition's ``miss_scale``;
* boundary noise: each kept blob is shifted by a Gaussian offset of ``shift_cells[ring]`` cells;
* spill (measured profiles with phantom counts): kept blobs grow by ``grow_cells`` cells, the
  fraction as a per-blob chance of one more ring, fitted to the network's false-positive cells;
* cover (measured profiles whose records count the cars found): each perceived cell on a true
  vehicle stays with probability ``cover[ring]``, fitted to the network's cell recall once the
  misses match the cars it finds;
* false positives: Poisson(``fp_rate``) car-sized blobs on the GT drivable area; measured
  profiles whose records count phantom objects instead draw, per ring, Poisson(``phantoms.
  per_frame_rings[r]``) blobs of ``phantoms.blob_cells`` cells, centred on the GT drivable area
  with probability ``phantoms.on_drivable_rings[r]`` and off it otherwise;
* map reach: map class c is kept only within ``reach_m[c] * map_scale`` metres (jittered per
  frame), area classes are eroded by ``erode_cells[c]`` and dividers get a random one-cell offset.

Which of these numbers are fitted and which are set by hand is stated in one place,
:data:`FIXED_ASSUMPTIONS` (shown by ``python -m sim.closedloop.surrogate list``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import DEFAULT_GRID, MAP_CLASSES, BEVTarget, ring_masks
from sim.sensors.gt import vehicle_blobs

RING_NAMES: tuple[str, ...] = ("0-20m", "20-35m", "35-50m")
#: Map classes that are areas (eroded); the others are lines (shifted).
AREA_CLASSES: tuple[str, ...] = ("drivable_area", "carpark_area", "ped_crossing", "walkway")
LINE_CLASSES: tuple[str, ...] = ("road_divider", "lane_divider")

#: Every parameter of the model that no fit sets, with its value and why it is set by hand.
#: The fitted ones are ``miss`` (per ring), ``miss_scale`` (per condition), ``reach_m`` (per map
#: class; paper profiles: one scale times ``class_weight``), ``map_scale`` (per condition) and,
#: for measured profiles, ``fp_rate`` or (records with phantom counts) ``phantoms`` and
#: ``grow_cells``, and (records with true-object counts) ``cover``.
FIXED_ASSUMPTIONS: dict[str, dict[str, Any]] = {
    "shift_cells": {
        "value": [0.35, 0.6, 0.9],
        "reason": "boundary error (cells, per ring): an IoU table cannot tell shape error from "
        "misses, both lower the IoU; the shift is set and the ring miss rates absorb the rest "
        "(measured profiles whose records count the cars found fit a cover per ring instead)",
    },
    "fp_rate": {
        "value": 0.25,
        "reason": "false-positive blobs per frame, paper profiles only: the paper reports IoU "
        "only, so precision is not identifiable and the ring miss rates absorb the difference. "
        "Measured profiles fit it to the network's false-positive cells per frame when their "
        "robustness records hold predicted cells (records written before that keep this value)",
    },
    "fp_blob_cells": {
        "value": [9, 4],
        "reason": "size (rows, cols) of a false-positive blob: a 4.5 m x 2 m car footprint "
        "(measured profiles with phantom counts scale it to the fitted blob size, same aspect)",
    },
    "class_weight": {
        "value": {"carpark_area": 0.8, "ped_crossing": 0.8, "walkway": 0.9, "stop_line": 0.6, "road_divider": 0.8},
        "reason": "paper profiles: relative reach of the map classes the paper gives no IoU of its "
        "own (thin lines least); one reach scale is fitted to the mean map IoU, the split between "
        "these classes is set (drivable area and lane divider are fitted to the baseline table; "
        "measured profiles fit every class's reach)",
    },
    "erode_cells": {
        "value": {"drivable_area": 0, "carpark_area": 1, "ped_crossing": 1, "walkway": 1},
        "reason": "area classes lose one boundary cell (networks shrink small areas); not "
        "separable from the reach in an IoU table",
    },
    "line_shift_prob": {
        "value": 0.5,
        "reason": "probability that a divider raster is offset by one cell per frame (lines are "
        "localised to about a cell); not separable from the reach in an IoU table",
    },
    "map_jitter_sd": {
        "value": 0.1,
        "reason": "relative per-frame jitter of the map reach (clipped to 0.7..1.3) so the map "
        "edge is not a fixed circle; its mean effect is absorbed by the fitted reach",
    },
    "p_on_off": {
        "value": [0.9, 0.05],
        "reason": "probabilities written for perceived / empty cells: above the vehicle (0.5) "
        "and map (0.4) thresholds of metrics.iou and the planner, below 1 so nothing reads as "
        "certain",
    },
    "day_reference": {
        "value": {"miss_scale": 1.0, "map_scale": 1.0},
        "reason": "paper profiles: day is the reference condition (74 % of the paper's val "
        "frames, and its day vehicle IoU 58.3 is the all-frame 58.4), so the ring miss rates are "
        "fitted at day and rain / night scale them",
    },
    "condition_vehicle_relative": {
        "value": True,
        "reason": "paper profiles: rain / night vehicle IoU is fitted as the paper's ratio to day "
        "times the day IoU achieved on simulated frames, because the simulated frames' range "
        "mix differs from nuScenes' (the absolute paper value is shown next to it)",
    },
}


def fixed(name: str) -> Any:
    """The value of one fixed assumption."""
    return FIXED_ASSUMPTIONS[name]["value"]


def fixed_params() -> dict[str, Any]:
    """The hand-set part of every parameter set (values of :data:`FIXED_ASSUMPTIONS`)."""
    return {
        "shift_cells": list(fixed("shift_cells")),
        "fp_rate": float(fixed("fp_rate")),
        "erode_cells": dict(fixed("erode_cells")),
        "line_shift_prob": float(fixed("line_shift_prob")),
        "miss_scale": 1.0,
        "map_scale": 1.0,
    }


@lru_cache(maxsize=1)
def _grid_geometry() -> tuple[NDArray[np.int8], NDArray[np.float32]]:
    """(ring index per cell (Z, X) int8, Euclidean distance (m) from the grid centre (Z, X))."""
    rings = ring_masks(DEFAULT_GRID)
    idx = np.zeros((DEFAULT_GRID.Z, DEFAULT_GRID.X), np.int8)
    for k, name in enumerate(RING_NAMES):
        idx[rings[name]] = k
    cell_m = float(DEFAULT_GRID.voxel_size_m[0])
    r_m = (np.arange(DEFAULT_GRID.Z) - (DEFAULT_GRID.Z - 1) / 2) * cell_m
    dist_m = np.hypot(r_m[:, None], r_m[None, :]).astype(np.float32)
    return idx, dist_m


@lru_cache(maxsize=1)
def _ring_cells() -> tuple[NDArray[np.int64], ...]:
    """Per ring the flat (row-major) indices of its cells (phantom placement picks among them)."""
    idx, _ = _grid_geometry()
    return tuple(np.flatnonzero(idx == k) for k in range(len(RING_NAMES)))


def blob_shape(cells: float) -> tuple[int, int]:
    """(rows, cols) of a false-positive blob of about ``cells`` cells, in the car's 9 : 4 aspect."""
    h0, w0 = fixed("fp_blob_cells")
    k = float(np.sqrt(max(cells, 1.0) / (h0 * w0)))
    return max(1, int(round(h0 * k))), max(1, int(round(w0 * k)))


_KERNEL_3X3 = np.ones((3, 3), np.uint8)


def _grow(veh: NDArray[np.uint8], blob_id: NDArray[np.float32], cells: float, u: NDArray[np.float64]) -> NDArray[np.uint8]:
    """Kept vehicle blobs grown by ``cells`` cells (8-neighbour rings): every blob by the whole
    part, blob i by one ring more where ``u[i]`` falls below the fraction (a network's blobs
    spill over the true outline: its false-positive cells sit mostly next to true vehicles)."""
    # veh > 0 exactly where blob_id > 0, so one dilation of blob_id (a max filter) grows both
    whole = int(cells)
    if whole:
        blob_id = cv2.dilate(blob_id, _KERNEL_3X3, iterations=whole)
        veh = (blob_id > 0).astype(np.uint8)
    frac = cells - whole
    if frac > 0.0 and len(u):
        owner_f = cv2.dilate(blob_id, _KERNEL_3X3)  # a neighbouring blob's 1 + index
        ring = (owner_f > 0) & (veh == 0)
        extra = np.concatenate([[False], u < frac])
        veh = veh.copy()
        veh[ring & extra[owner_f.astype(np.int64)]] = 1
    return veh


def _cover(veh: NDArray[np.uint8], gt: NDArray[np.uint8], cover: NDArray[np.float64], rng: np.random.Generator) -> None:
    """Drop, in place, the perceived cells on true vehicles with probability ``1 - cover`` of
    their cell's ring: a network finds a car but marks only part of it (tight or offset blobs).

    One uniform per grid cell from a generator seeded by one draw of ``rng`` (a fixed number of
    draws whatever the cover), so the dropped cells only shrink as the cover rises: the common
    random numbers the fit's bisection needs. Cells off the true vehicles (spill, phantoms) are
    never dropped, so the cover moves the recall and leaves the false positives alone."""
    u = np.random.default_rng(int(rng.integers(0, 2**62))).random(veh.shape)
    veh[(veh > 0) & (gt > 0) & (u >= cover)] = 0


def _poisson_inverse(u: float, lam: float) -> int:
    """The Poisson(``lam``) count at quantile ``u`` (inverse CDF): monotone in ``lam`` for a
    fixed ``u``, which a sampler that consumes a variable number of uniforms is not."""
    if lam <= 0.0:
        return 0
    k, pmf = 0, math.exp(-lam)
    cdf = pmf
    while u > cdf and pmf > 0.0:
        k += 1
        pmf *= lam / k
        cdf += pmf
    return k


def _stamp(veh: NDArray[np.uint8], r0: NDArray[np.int64], c0: NDArray[np.int64], shape: tuple[int, int]) -> None:
    """Set (h, w) blobs centred on cells (r0, c0) of ``veh`` to 1, clipped at the grid edge."""
    h, w = shape
    Z, X = veh.shape
    # (n, h, w) cells of the blobs
    rr = r0[:, None, None] - h // 2 + np.arange(h)[None, :, None]
    cc = c0[:, None, None] - w // 2 + np.arange(w)[None, None, :]
    rr, cc = np.broadcast_arrays(rr, cc)
    ok = (rr >= 0) & (rr < Z) & (cc >= 0) & (cc < X)
    veh[rr[ok], cc[ok]] = 1


class SurrogatePEM:
    """Apply the error model to BEV targets; ``reset`` reseeds it (per episode).

    Vehicles and map draw from two separate streams, so a change of a vehicle parameter never
    moves the map's random draws (the fit relies on that).
    """

    def __init__(self, params: dict[str, Any]) -> None:
        missing = {"miss", "reach_m"} - set(params)
        if missing:
            raise ValueError(f"surrogate parameters lack {sorted(missing)}")
        self.p = {**fixed_params(), **params}
        self._ring, self._dist_m = _grid_geometry()
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """Reseed from ``rng`` (one vehicle and one map stream)."""
        seeds = rng.integers(0, 2**62, size=2)
        self._rng_veh = np.random.default_rng(int(seeds[0]))
        self._rng_map = np.random.default_rng(int(seeds[1]))

    def apply(self, target: BEVTarget) -> NDArray[np.float32]:
        """(8, Z, X) float32 perceived probabilities for one GT frame (a new array)."""
        p_on, p_off = fixed("p_on_off")
        Z, X = target.vehicle.shape
        out = np.full((8, Z, X), p_off, dtype=np.float32)
        # putmask: the same float32(p_on) writes as boolean indexing, 3-5x faster
        np.putmask(out[7], self._vehicles(target) > 0, p_on)
        for ch, m in enumerate(self._map(target)):
            if m is not None:
                np.putmask(out[ch], m > 0, p_on)
        return out

    def _vehicles(self, target: BEVTarget) -> NDArray[np.uint8]:
        """(Z, X) uint8 perceived vehicle raster: misses, shifts and false positives."""
        p, rng = self.p, self._rng_veh
        Z, X = target.vehicle.shape
        veh = np.zeros((Z, X), np.uint8)
        blobs = vehicle_blobs(target.vehicle)
        n = blobs.n
        if n > 1:
            rr, cc = np.divmod(blobs.flat, X)  # the vehicle cells, row-major
            lab = blobs.lab - 1
            # blob centroids (n-1, 2) x, z: cv2's (integer coordinate sums / area, in float64)
            area = np.bincount(lab, minlength=n - 1)
            cent = np.stack([np.bincount(lab, weights=cc, minlength=n - 1), np.bincount(lab, weights=rr, minlength=n - 1)], 1) / area[:, None]
            c = np.clip(np.round(cent).astype(int), 0, [X - 1, Z - 1])
            ring = self._ring[c[:, 1], c[:, 0]]
            miss = np.clip(np.asarray(p["miss"])[ring] * p["miss_scale"], 0.0, 1.0)
            keep = rng.random(n - 1) >= miss
            sig = np.asarray(p["shift_cells"])[ring]
            off = np.round(rng.normal(size=(n - 1, 2)) * sig[:, None]).astype(np.int64)
            k = keep[lab]
            r2 = rr[k] + off[lab[k], 0]
            c2 = cc[k] + off[lab[k], 1]
            ok = (r2 >= 0) & (r2 < Z) & (c2 >= 0) & (c2 < X)
            veh[r2[ok], c2[ok]] = 1
            if "grow_cells" in p:
                blob_id = np.zeros((Z, X), np.float32)  # 1 + GT blob index of each kept cell
                blob_id[r2[ok], c2[ok]] = (lab[k][ok] + 1).astype(np.float32)
                veh = _grow(veh, blob_id, float(p["grow_cells"]), rng.random(n - 1))
            if "cover" in p:
                _cover(veh, target.vehicle, np.asarray(p["cover"], np.float64)[self._ring], rng)
        if "phantoms" in p:
            self._phantoms(target, veh)
            return veh
        n_fp = int(rng.poisson(p["fp_rate"]))
        if n_fp:
            road = np.flatnonzero(target.map[0] != 0)  # row-major, as np.nonzero (of a bool: faster)
            if len(road):
                pick = rng.integers(len(road), size=n_fp)
                dr, dc = np.divmod(road[pick], X)
                _stamp(veh, dr, dc, tuple(fixed("fp_blob_cells")))
        return veh

    def _phantoms(self, target: BEVTarget, veh: NDArray[np.uint8]) -> None:
        """Draw the per-ring phantom objects of a measured profile into ``veh`` (in place)."""
        ph = self.p["phantoms"]
        shape = blob_shape(float(ph["blob_cells"]))
        road = target.map[0].ravel() > 0  # (Z * X,) flat, as _ring_cells
        # Common random numbers for the fit: per ring one uniform sets the count by inversion (so
        # the count never falls as the rate rises) and a separate stream places the blobs (blob i
        # lands where it would with any larger count).
        seeds = self._rng_veh.integers(0, 2**62, size=(len(RING_NAMES), 2))
        X = veh.shape[1]
        for k, ring_cells in enumerate(_ring_cells()):
            u = np.random.default_rng(int(seeds[k, 0])).random()
            n = _poisson_inverse(u, float(ph["per_frame_rings"][k]))
            if n == 0:
                continue
            draws = np.random.default_rng(int(seeds[k, 1])).random((n, 2))  # (road?, which cell)
            on_road = draws[:, 0] < float(ph["on_drivable_rings"][k])
            cell_on_road = road[ring_cells]
            for flag in (True, False):
                sel = on_road == flag
                if not sel.any():
                    continue
                cand = ring_cells[cell_on_road == flag]  # flat indices, row-major as np.nonzero
                if len(cand) == 0:  # no such cell in this frame's ring: the other kind
                    cand = ring_cells
                pick = np.minimum((draws[sel, 1] * len(cand)).astype(np.int64), len(cand) - 1)
                rr, cc = np.divmod(cand[pick], X)
                _stamp(veh, rr, cc, shape)

    def _map(self, target: BEVTarget) -> list[NDArray[np.uint8] | None]:
        """Per map class the perceived (Z, X) uint8 raster (None where the GT class is empty)."""
        p, rng = self.p, self._rng_map
        jitter = min(max(1.0 + fixed("map_jitter_sd") * float(rng.normal()), 0.7), 1.3)  # clipped to [0.7, 1.3]
        out: list[NDArray[np.uint8] | None] = []
        for ch, name in enumerate(MAP_CLASSES):
            m = target.map[ch]
            shift = rng.integers(-1, 2, size=2) if name in LINE_CLASSES else None  # drawn always
            line_go = rng.random() < p["line_shift_prob"] if name in LINE_CLASSES else False
            if not m.any():
                out.append(None)
                continue
            reach_m = float(p["reach_m"][name]) * float(p["map_scale"]) * jitter
            m = m & (self._dist_m < reach_m)
            e = int(p["erode_cells"].get(name, 0))
            if e:
                m = cv2.erode(m, np.ones((3, 3), np.uint8), iterations=e)
            if shift is not None and line_go:
                m = np.roll(m, (int(shift[0]), int(shift[1])), axis=(0, 1))
            out.append(m)
        return out
