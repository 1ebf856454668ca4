"""A perception error model (PEM) acting on GT BEV rasters, fitted to the BEVCar paper's IoUs.

Why: closed-loop studies need thousands of perception calls per second; the network runs at a
few Hz on CPU. The PEM perturbs the GT the way a BEV segmentation network errs, and its
parameters are fitted so that its IoU on simulated frames matches the paper (docs/perception.md):
vehicle IoU per distance ring (0-20 / 20-35 / 35-50 m) and vehicle / map IoU per condition
(day / rain / night), for the ``bevcar`` (C+R, ViT-B/14) and ``camera-only`` profiles.

Error processes (per frame, seeded per episode):

* range-dependent misses: each GT vehicle blob is dropped with probability ``miss[ring]`` of the
  ring of its centre, scaled by the condition factor ``miss_scale``;
* boundary noise: each kept blob is shifted by a Gaussian offset of ``shift_cells[ring]`` cells;
* false-positive blobs: Poisson(``fp_rate``) car-sized blobs on the GT drivable area;
* per-class map erosion: map class c is kept only within ``map_range_m * class_weight[c]``
  (jittered per frame), area classes are eroded by ``erode[c]`` cells and dividers get a random
  one-cell lateral offset.

Fitted parameters live in ``sim/closedloop/surrogate_params.json`` (package data, written by
``benchmarks/fit_surrogate.py``, which also prints target vs achieved per table cell). The fit
scores with the official dataset-level IoU of :mod:`metrics.iou` (summed over frames), taking the
map figure as the paper does: the official mean over classes with non-zero IoU.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcar.contract import DEFAULT_GRID, MAP_CLASSES, BEVTarget, ring_masks
from metrics.iou import IoUAccumulator

PROFILES: tuple[str, ...] = ("bevcar", "camera-only")
RING_NAMES: tuple[str, ...] = ("0-20m", "20-35m", "35-50m")

#: Fit targets (IoU %, BEVCar paper on nuScenes val; docs/perception.md).
#: rings: vehicle IoU per ring; cond: (vehicle, map).
PAPER_TARGETS: dict[str, dict[str, Any]] = {
    "bevcar": {
        "rings": {"0-20m": 74.0, "20-35m": 56.5, "35-50m": 41.0},
        "overall_vehicle": 58.4,
        "cond": {"day": (58.3, 57.3), "rain": (59.1, 48.8), "night": (57.4, 42.4)},
    },
    "camera-only": {
        "rings": {"0-20m": 68.7, "20-35m": 45.8, "35-50m": 29.1},
        "overall_vehicle": 48.8,
        "cond": {"day": (48.7, 53.3), "rain": (49.9, 45.1), "night": (42.1, 39.2)},
    },
}
#: Relative reach of each map class (drivable area is the easiest, thin lines the hardest).
CLASS_WEIGHT: dict[str, float] = {
    "drivable_area": 1.5,
    "carpark_area": 0.8,
    "ped_crossing": 0.8,
    "walkway": 0.9,
    "stop_line": 0.6,
    "road_divider": 0.8,
    "lane_divider": 0.8,
}
ERODE: dict[str, int] = {"drivable_area": 0, "carpark_area": 1, "ped_crossing": 1, "walkway": 1}
_P_ON, _P_OFF = 0.9, 0.05


@lru_cache(maxsize=1)
def _grid_geometry() -> tuple[NDArray[np.int8], NDArray[np.float32]]:
    """(ring index per cell (Z, X) int8, Euclidean distance (m) from the grid centre)."""
    rings = ring_masks(DEFAULT_GRID)
    idx = np.zeros((DEFAULT_GRID.Z, DEFAULT_GRID.X), np.int8)
    for k, name in enumerate(RING_NAMES):
        idx[rings[name]] = k
    cell = float(DEFAULT_GRID.voxel_size_m[0])
    r = (np.arange(DEFAULT_GRID.Z) - (DEFAULT_GRID.Z - 1) / 2) * cell
    dist = np.hypot(r[:, None], r[None, :]).astype(np.float32)
    return idx, dist


def default_params() -> dict[str, Any]:
    """Unfitted starting parameters."""
    return {
        "miss": [0.1, 0.3, 0.5],
        "shift_cells": [0.35, 0.6, 0.9],
        "miss_scale": 1.0,
        "fp_rate": 0.3,
        "map_range_m": 30.0,
        "line_shift_prob": 0.5,
    }


@lru_cache(maxsize=1)
def _all_params() -> dict[str, Any]:
    text = resources.files("sim.closedloop").joinpath("surrogate_params.json").read_text()
    return json.loads(text)


def load_params(profile: str = "bevcar", condition: str = "day") -> dict[str, Any]:
    """Fitted parameters of ``profile`` under ``condition`` (from the package data JSON)."""
    data = _all_params()["profiles"]
    if profile not in data:
        raise ValueError(f"unknown surrogate profile {profile!r}; use one of {sorted(data)}")
    prof = data[profile]
    if condition not in prof["conditions"]:
        raise ValueError(f"unknown condition {condition!r}; use one of {sorted(prof['conditions'])}")
    out = dict(prof["base"])
    out.update(prof["conditions"][condition])
    return out


class SurrogatePEM:
    """Apply the error model to BEV targets; ``reset`` reseeds it (per episode)."""

    def __init__(self, params: dict[str, Any]) -> None:
        self.p = {**default_params(), **params}
        self.rng = np.random.default_rng(0)
        self._ring, self._dist = _grid_geometry()

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def apply(self, target: BEVTarget) -> NDArray[np.float32]:
        """(8, Z, X) float32 perceived probabilities for one GT frame."""
        p, rng = self.p, self.rng
        Z, X = target.vehicle.shape
        out = np.full((8, Z, X), _P_OFF, dtype=np.float32)
        # --- vehicles: misses and shifts per blob
        veh = np.zeros((Z, X), np.uint8)
        n, labels, stats, cent = cv2.connectedComponentsWithStats(target.vehicle, connectivity=8)
        if n > 1:
            c = np.clip(np.round(cent[1:]).astype(int), 0, [X - 1, Z - 1])
            ring = self._ring[c[:, 1], c[:, 0]]
            miss = np.clip(np.asarray(p["miss"])[ring] * p["miss_scale"], 0.0, 1.0)
            keep = rng.random(n - 1) >= miss
            sig = np.asarray(p["shift_cells"])[ring]
            off = np.round(rng.normal(size=(n - 1, 2)) * sig[:, None]).astype(np.int64)
            rr, cc = np.nonzero(target.vehicle)
            lab = labels[rr, cc] - 1
            k = keep[lab]
            r2 = rr[k] + off[lab[k], 0]
            c2 = cc[k] + off[lab[k], 1]
            ok = (r2 >= 0) & (r2 < Z) & (c2 >= 0) & (c2 < X)
            veh[r2[ok], c2[ok]] = 1
        # --- false-positive blobs on the drivable area
        n_fp = int(rng.poisson(p["fp_rate"]))
        if n_fp:
            dr, dc = np.nonzero(target.map[0])
            if len(dr):
                pick = rng.integers(len(dr), size=n_fp)
                for r0, c0 in zip(dr[pick], dc[pick]):
                    veh[max(0, r0 - 4) : r0 + 5, max(0, c0 - 2) : c0 + 2] = 1
        out[7][veh > 0] = _P_ON
        # --- map classes: range-limited, eroded, dividers offset
        jitter = float(np.clip(1.0 + 0.1 * rng.normal(), 0.7, 1.3))
        for ch, name in enumerate(MAP_CLASSES):
            m = target.map[ch]
            if not m.any():
                continue
            reach = p["map_range_m"] * CLASS_WEIGHT[name] * jitter
            m = m & (self._dist < reach)
            e = ERODE.get(name, 0)
            if e:
                m = cv2.erode(m, np.ones((3, 3), np.uint8), iterations=e)
            if name in ("road_divider", "lane_divider") and rng.random() < p["line_shift_prob"]:
                dy, dx = rng.integers(-1, 2, size=2)
                m = np.roll(m, (int(dy), int(dx)), axis=(0, 1))
            out[ch][m > 0] = _P_ON
        return out


# --- fitting -------------------------------------------------------------------------------------


def dataset_iou(preds: list[NDArray[np.float32]], targets: list[BEVTarget]) -> dict[str, float]:
    """Dataset-level IoU (%) with the official rules (:class:`metrics.iou.IoUAccumulator`).

    Keys: ``vehicle``, ``vehicle_<ring>``, ``map`` (the official mean over classes with non-zero
    IoU, which is what the paper's map figures are).
    """
    acc = IoUAccumulator(DEFAULT_GRID)
    for pr, t in zip(preds, targets, strict=True):
        acc.update(pr, t, "day")
    res = acc.result()
    out = {"vehicle": float(res["vehicle_iou"])}
    for name in RING_NAMES:
        out[f"vehicle_{name}"] = float(res["vehicle_iou_rings"][name])
    out["map"] = float(res["map_miou_official"])
    return out


def evaluate(params: dict[str, Any], targets: list[BEVTarget], seed: int = 0, repeats: int = 3) -> dict[str, float]:
    """IoU of the PEM with ``params`` on ``targets`` (``repeats`` noise draws; deterministic per seed)."""
    pem = SurrogatePEM(params)
    pem.reset(np.random.default_rng(seed))
    preds, tg = [], []
    for _ in range(repeats):
        preds += [pem.apply(t) for t in targets]
        tg += targets
    return dataset_iou(preds, tg)


def _bisect(fn: Any, lo: float, hi: float, target: float, decreasing: bool = True, iters: int = 14) -> float:
    """Solve fn(x) = target for a monotone fn on [lo, hi] (clipped to the ends)."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        above = fn(mid) > target
        if above == decreasing:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def fit_profile(profile: str, targets: list[BEVTarget], seed: int = 0) -> dict[str, Any]:
    """Fit ring miss rates, then per-condition miss scale and map reach, to the paper's figures."""
    goal = PAPER_TARGETS[profile]
    base = default_params()
    base["fp_rate"] = 0.2 if profile == "bevcar" else 0.35
    base["miss_scale"] = 1.0
    for k, ring in enumerate(RING_NAMES):
        def f(x: float, k: int = k, ring: str = ring) -> float:
            prm = dict(base)
            prm["miss"] = list(base["miss"])
            prm["miss"][k] = x
            return evaluate(prm, targets, seed)[f"vehicle_{ring}"]

        base["miss"][k] = round(_bisect(f, 0.0, 1.0, goal["rings"][ring]), 4)
    conds: dict[str, Any] = {}
    for cond, (veh_goal, map_goal) in goal["cond"].items():
        rel_goal = veh_goal

        def fv(x: float) -> float:
            return evaluate({**base, "miss_scale": x}, targets, seed)["vehicle"]

        scale = _bisect(fv, 0.2, 3.0, rel_goal)

        def fm(x: float) -> float:
            return evaluate({**base, "miss_scale": scale, "map_range_m": x}, targets, seed)["map"]

        reach = _bisect(fm, 5.0, 80.0, map_goal, decreasing=False)
        conds[cond] = {"miss_scale": round(scale, 4), "map_range_m": round(reach, 3)}
    return {"base": base, "conditions": conds}


def fit_report(profile: str, fitted: dict[str, Any], targets: list[BEVTarget], seed: int = 1) -> list[dict[str, Any]]:
    """Rows (table, cell, target, achieved) on ``targets`` with a fresh seed (held-out noise)."""
    goal = PAPER_TARGETS[profile]
    rows = []
    ring_eval = evaluate(fitted["base"], targets, seed)
    for ring in RING_NAMES:
        rows.append({"profile": profile, "table": "rings", "cell": f"vehicle {ring}", "target": goal["rings"][ring], "achieved": round(ring_eval[f"vehicle_{ring}"], 1)})
    rows.append({"profile": profile, "table": "rings", "cell": "vehicle 0-50m", "target": goal["overall_vehicle"], "achieved": round(ring_eval["vehicle"], 1)})
    for cond, (vg, mg) in goal["cond"].items():
        ev = evaluate({**fitted["base"], **fitted["conditions"][cond]}, targets, seed)
        rows.append({"profile": profile, "table": "conditions", "cell": f"{cond} vehicle", "target": vg, "achieved": round(ev["vehicle"], 1)})
        rows.append({"profile": profile, "table": "conditions", "cell": f"{cond} map", "target": mg, "achieved": round(ev["map"], 1)})
    return rows
