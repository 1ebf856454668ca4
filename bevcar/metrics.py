"""Segmentation and robustness metrics of the testbed (numpy only; importable without torch).

Two families live here:

* **BEV IoU**, computed exactly like BEVCar's ``eval.py`` so that our numbers can be put next to
  the paper's (see ``bevcar-architecture.md`` §6):

  - vehicle: positive iff ``p > 0.5`` (``round(sigmoid)`` sends exactly 0.5 to 0), cells with
    ``valid == 0`` ignored, intersections and unions **summed over the dataset**, then
    ``IoU = 100 * sum(I) / (sum(U) + 1e-4)``; the same per Chebyshev distance ring;
  - map classes: positive iff ``p >= 0.4``, no ignore mask, ``IoU = 100 * sum(TP) /
    sum(TP + FP + FN + 1e-4)`` where the 1e-4 is added once per sample;
  - mean map IoU: **ours** divides by all seven classes (a class the model never gets right must
    hurt the mean); the **official** figure divides by the number of classes with non-zero IoU.
    Both are reported, under different keys.

* **Robustness over a corruption suite** (``corruptions.md`` §4): CE / mCE against a named
  baseline model, relative CE, resilience rate RR / mRR, relative drop, RRA / mRRA, mPC / rPC and
  the fusion gain. Inputs are plain ``{corruption: {severity: score}}`` mappings of scores in
  percent (an IoU as the accumulator reports it), so results loaded from JSON work directly.

Everything an accumulator knows is integer counts, so accumulators of disjoint shards merge
exactly (``merge``) and a stored result can be reloaded and recomputed (``from_result``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcar.contract import (
    CONDITIONS,
    DEFAULT_GRID,
    DISTANCE_RINGS_M,
    MAP_CLASSES,
    OUTPUT_CHANNELS,
    VEHICLE_CHANNEL,
    BEVGrid,
    BEVTarget,
    ring_masks,
)

#: Vehicle rule of the official evaluation: ``round(p)``, i.e. strictly above 0.5.
VEHICLE_THRESHOLD: float = 0.5
#: Map rule of the official evaluation: ``p >= 0.4`` for every class.
MAP_THRESHOLD: float = 0.4
#: Thresholds of the official "best" (per-class oracle) map table: 0.25, 0.30, ..., 0.80.
ORACLE_THRESHOLDS: tuple[float, ...] = tuple(round(0.25 + 0.05 * i, 2) for i in range(12))
#: Added to the summed vehicle union (once per dataset) by the official code.
VEHICLE_EPS: float = 1e-4
#: Added to each map class union once per sample by the official code.
MAP_EPS_PER_SAMPLE: float = 1e-4

#: Names of the distance rings, in the order of contract.DISTANCE_RINGS_M.
RING_NAMES: tuple[str, ...] = tuple(name for name, _, _ in DISTANCE_RINGS_M)
GROUPS: tuple[str, ...] = ("all", *CONDITIONS)
RESULT_FORMAT = "bevcar.metrics.IoUAccumulator/1"

_N_MAP = len(MAP_CLASSES)


# --- input checks ---------------------------------------------------------------------------------


def _sigmoid(x: NDArray[np.floating]) -> NDArray[np.floating]:
    """Logistic function in the input's precision; large negative logits give exactly 0."""
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


def _as_probs(
    probs: NDArray[np.floating], logits: bool, zx: tuple[int, int] | None
) -> NDArray[np.floating]:
    """Check an (8, Z, X) prediction and return probabilities (float32 or float64)."""
    arr = np.asarray(probs)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"probs must be a floating-point array, got dtype {arr.dtype}")
    if arr.dtype != np.float64:
        arr = arr.astype(np.float32, copy=False)  # the official code thresholds float32
    n_ch = len(OUTPUT_CHANNELS)
    if arr.ndim != 3 or arr.shape[0] != n_ch:
        raise ValueError(
            f"probs must have shape ({n_ch}, Z, X) in OUTPUT_CHANNELS order, got {arr.shape}"
        )
    if zx is not None and arr.shape[1:] != zx:
        raise ValueError(f"probs grid {arr.shape[1:]} does not match the metric grid {zx}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("probs contains NaN or inf")
    if logits:
        return _sigmoid(arr)
    if arr.min(initial=0.0) < 0.0 or arr.max(initial=0.0) > 1.0:
        raise ValueError(
            "probs must lie in [0, 1]; pass logits=True if these are raw network outputs "
            f"(got min {float(arr.min()):.4g}, max {float(arr.max()):.4g})"
        )
    return arr


def _target_masks(
    target: BEVTarget, zx: tuple[int, int]
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """Return (vehicle, map (7, Z, X), valid) of a target as booleans, checking shapes."""
    for name, arr, shape in (
        ("vehicle", target.vehicle, zx),
        ("map", target.map, (_N_MAP, *zx)),
        ("valid", target.valid, zx),
    ):
        if np.shape(arr) != shape:
            raise ValueError(f"BEVTarget.{name} must have shape {shape}, got {np.shape(arr)}")
    return (
        np.asarray(target.vehicle) > 0,
        np.asarray(target.map) > 0,
        np.asarray(target.valid) > 0,
    )


def _threshold(p: NDArray[np.floating], t: float, strict: bool) -> NDArray[np.bool_]:
    """Compare in the array's own precision, as torch does with a Python scalar."""
    tt = p.dtype.type(t)
    return p > tt if strict else p >= tt


def _check_condition(condition: str) -> None:
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")


def _check_rings(rings: Mapping[str, NDArray[np.bool_]], zx: tuple[int, int]) -> None:
    if tuple(rings) != RING_NAMES:
        raise ValueError(f"ring masks must be named {RING_NAMES} in that order, got {tuple(rings)}")
    for name, m in rings.items():
        if np.shape(m) != zx:
            raise ValueError(f"ring mask {name!r} has shape {np.shape(m)}, expected {zx}")


# --- counts of one frame --------------------------------------------------------------------------


def _vehicle_counts(
    pred: NDArray[np.bool_],
    gt: NDArray[np.bool_],
    valid: NDArray[np.bool_],
    regions: Iterable[NDArray[np.bool_] | None],
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Intersections and unions (one per region, None = whole grid) of the masked vehicle."""
    inter = pred & gt & valid
    union = (pred | gt) & valid
    i_list, u_list = [], []
    for region in regions:
        if region is None:
            i_list.append(np.count_nonzero(inter))
            u_list.append(np.count_nonzero(union))
        else:
            i_list.append(np.count_nonzero(inter & region))
            u_list.append(np.count_nonzero(union & region))
    return np.asarray(i_list, dtype=np.int64), np.asarray(u_list, dtype=np.int64)


def _map_counts(
    pred: NDArray[np.bool_], gt: NDArray[np.bool_]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Per-class TP, FP, FN of (7, Z, X) boolean maps, no ignore mask."""
    tp = np.count_nonzero(pred & gt, axis=(1, 2)).astype(np.int64)
    fp = np.count_nonzero(pred & ~gt, axis=(1, 2)).astype(np.int64)
    fn = np.count_nonzero(~pred & gt, axis=(1, 2)).astype(np.int64)
    return tp, fp, fn


# --- dataset-level sums ---------------------------------------------------------------------------


@dataclass
class _Sums:
    """Integer counts of one group of frames (a condition, all frames, or one scene)."""

    n_frames: int = 0
    veh_i: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(1 + len(RING_NAMES), np.int64)
    )
    veh_u: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(1 + len(RING_NAMES), np.int64)
    )
    map_tp: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_N_MAP, np.int64))
    map_fp: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_N_MAP, np.int64))
    map_fn: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_N_MAP, np.int64))
    oracle_tp: NDArray[np.int64] | None = None  # (7, len(ORACLE_THRESHOLDS))
    oracle_fp: NDArray[np.int64] | None = None
    oracle_fn: NDArray[np.int64] | None = None

    @staticmethod
    def new(oracle: bool) -> _Sums:
        s = _Sums()
        if oracle:
            shape = (_N_MAP, len(ORACLE_THRESHOLDS))
            s.oracle_tp = np.zeros(shape, np.int64)
            s.oracle_fp = np.zeros(shape, np.int64)
            s.oracle_fn = np.zeros(shape, np.int64)
        return s

    @property
    def has_oracle(self) -> bool:
        return self.oracle_tp is not None

    def add(self, other: _Sums) -> None:
        """Add another group's counts in place (oracle counts only if both carry them)."""
        self.n_frames += other.n_frames
        self.veh_i += other.veh_i
        self.veh_u += other.veh_u
        self.map_tp += other.map_tp
        self.map_fp += other.map_fp
        self.map_fn += other.map_fn
        if self.has_oracle and other.has_oracle:
            self.oracle_tp += other.oracle_tp  # type: ignore[operator]
            self.oracle_fp += other.oracle_fp  # type: ignore[operator]
            self.oracle_fn += other.oracle_fn  # type: ignore[operator]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "n_frames": self.n_frames,
            "vehicle_intersections": self.veh_i.tolist(),
            "vehicle_unions": self.veh_u.tolist(),
            "map_tp": self.map_tp.tolist(),
            "map_fp": self.map_fp.tolist(),
            "map_fn": self.map_fn.tolist(),
        }
        if self.has_oracle:
            out["oracle_tp"] = self.oracle_tp.tolist()  # type: ignore[union-attr]
            out["oracle_fp"] = self.oracle_fp.tolist()  # type: ignore[union-attr]
            out["oracle_fn"] = self.oracle_fn.tolist()  # type: ignore[union-attr]
        return out

    @staticmethod
    def from_json(d: Mapping[str, Any], where: str) -> _Sums:
        def arr(key: str, shape: tuple[int, ...]) -> NDArray[np.int64]:
            if key not in d:
                raise ValueError(f"{where}: missing key {key!r}")
            a = np.asarray(d[key], dtype=np.int64)
            if a.shape != shape:
                raise ValueError(f"{where}.{key}: expected shape {shape}, got {a.shape}")
            if np.any(a < 0):
                raise ValueError(f"{where}.{key}: counts must be >= 0")
            return a

        if "n_frames" not in d:
            raise ValueError(f"{where}: missing key 'n_frames'")
        n_v = 1 + len(RING_NAMES)
        s = _Sums(
            n_frames=int(d["n_frames"]),
            veh_i=arr("vehicle_intersections", (n_v,)),
            veh_u=arr("vehicle_unions", (n_v,)),
            map_tp=arr("map_tp", (_N_MAP,)),
            map_fp=arr("map_fp", (_N_MAP,)),
            map_fn=arr("map_fn", (_N_MAP,)),
        )
        if "oracle_tp" in d:
            shape = (_N_MAP, len(ORACLE_THRESHOLDS))
            s.oracle_tp = arr("oracle_tp", shape)
            s.oracle_fp = arr("oracle_fp", shape)
            s.oracle_fn = arr("oracle_fn", shape)
        return s


def vehicle_iou_from_sums(intersections: float, unions: float) -> float:
    """Official dataset-level vehicle IoU in percent: 100 * sum(I) / (sum(U) + 1e-4)."""
    return 100.0 * float(intersections) / (float(unions) + VEHICLE_EPS)


def map_iou_from_sums(tp: float, fp: float, fn: float, n_frames: int) -> float:
    """Official dataset-level map IoU in percent: 100 * TP / (TP + FP + FN + n_frames * 1e-4)."""
    return 100.0 * float(tp) / (float(tp + fp + fn) + n_frames * MAP_EPS_PER_SAMPLE)


def mean_map_iou(per_class_iou: Iterable[float], *, official: bool = False) -> float:
    """Mean map IoU. Ours divides by every class; ``official=True`` skips classes at exactly 0.

    The official code divides by the count of non-zero class IoUs, which rewards a model for
    never predicting a rare class; our headline number therefore uses the fixed denominator.
    A model with every class at 0 gets 0 under both rules (the official code would give NaN).
    """
    vals = [float(v) for v in per_class_iou]
    if not vals:
        raise ValueError("mean_map_iou needs at least one class IoU")
    if official:
        nonzero = [v for v in vals if v != 0.0]
        return sum(nonzero) / len(nonzero) if nonzero else 0.0
    return sum(vals) / len(vals)


def _summary(s: _Sums) -> dict[str, Any]:
    """IoUs (percent) of one group; None everywhere when the group saw no frame."""
    if s.n_frames == 0:
        out: dict[str, Any] = {
            "n_frames": 0,
            "vehicle_iou": None,
            "vehicle_iou_rings": {r: None for r in RING_NAMES},
            "map_iou": {c: None for c in MAP_CLASSES},
            "map_miou": None,
            "map_miou_official": None,
            "map_n_nonzero": 0,
        }
        if s.has_oracle:
            out["oracle"] = None
        return out
    veh = [vehicle_iou_from_sums(i, u) for i, u in zip(s.veh_i, s.veh_u, strict=True)]
    per_class = [
        map_iou_from_sums(tp, fp, fn, s.n_frames)
        for tp, fp, fn in zip(s.map_tp, s.map_fp, s.map_fn, strict=True)
    ]
    out = {
        "n_frames": s.n_frames,
        "vehicle_iou": veh[0],
        "vehicle_iou_rings": dict(zip(RING_NAMES, veh[1:], strict=True)),
        "map_iou": dict(zip(MAP_CLASSES, per_class, strict=True)),
        "map_miou": mean_map_iou(per_class),
        "map_miou_official": mean_map_iou(per_class, official=True),
        "map_n_nonzero": sum(1 for v in per_class if v != 0.0),
    }
    if s.has_oracle:
        out["oracle"] = _oracle_summary(s)
    return out


def _oracle_summary(s: _Sums) -> dict[str, Any]:
    """Per-class best threshold table (chosen on the evaluated data itself: an oracle)."""
    tp, fp, fn = s.oracle_tp, s.oracle_fp, s.oracle_fn
    assert tp is not None and fp is not None and fn is not None
    table = 100.0 * tp / (tp + fp + fn + s.n_frames * MAP_EPS_PER_SAMPLE)
    best_idx = np.argmax(table, axis=1)  # first maximum on ties
    best = [float(table[k, j]) for k, j in enumerate(best_idx)]
    return {
        "thresholds": list(ORACLE_THRESHOLDS),
        "iou": {c: [float(v) for v in table[k]] for k, c in enumerate(MAP_CLASSES)},
        "best_iou": dict(zip(MAP_CLASSES, best, strict=True)),
        "best_threshold": {
            c: ORACLE_THRESHOLDS[int(j)] for c, j in zip(MAP_CLASSES, best_idx, strict=True)
        },
        "best_miou": mean_map_iou(best),
        "best_miou_official": mean_map_iou(best, official=True),
    }


class IoUAccumulator:
    """Dataset-level BEV IoU exactly as BEVCar's ``eval.py`` computes it (sums, not means).

    Feed one frame at a time with :meth:`update`; read percentages with :meth:`result`. Frames are
    counted in "all" and in their condition (day / rain / night). Passing ``scene=`` additionally
    keeps per-scene counts, which :meth:`scene_bootstrap` resamples for confidence intervals.

    Args:
        grid: the BEV grid; fixes the expected (Z, X) and the distance rings.
        oracle: also accumulate the per-class threshold sweep of the official "best" table.
        rings: ring masks to use instead of ``contract.ring_masks(grid)`` (same names and order).
    """

    def __init__(
        self,
        grid: BEVGrid = DEFAULT_GRID,
        *,
        oracle: bool = False,
        rings: Mapping[str, NDArray[np.bool_]] | None = None,
    ) -> None:
        self.grid = grid
        self.zx: tuple[int, int] = (grid.Z, grid.X)
        self.oracle = oracle
        self.custom_rings = rings is not None
        ring_dict = dict(rings) if rings is not None else ring_masks(grid)
        _check_rings(ring_dict, self.zx)
        self._rings: list[NDArray[np.bool_]] = [
            np.asarray(ring_dict[r], dtype=bool) for r in RING_NAMES
        ]
        self._groups: dict[str, _Sums] = {g: _Sums.new(oracle) for g in GROUPS}
        self._scenes: dict[str, _Sums] = {}

    @property
    def n_frames(self) -> int:
        """Frames accumulated so far."""
        return self._groups["all"].n_frames

    def _frame_sums(
        self, probs: NDArray[np.floating], target: BEVTarget, *, logits: bool = False
    ) -> _Sums:
        """Counts of one frame (not accumulated); what :meth:`update` adds."""
        p = _as_probs(probs, logits, self.zx)
        gt_veh, gt_map, valid = _target_masks(target, self.zx)
        s = _Sums.new(self.oracle)
        s.n_frames = 1
        pred_veh = _threshold(p[VEHICLE_CHANNEL], VEHICLE_THRESHOLD, strict=True)
        s.veh_i, s.veh_u = _vehicle_counts(pred_veh, gt_veh, valid, [None, *self._rings])
        p_map = p[:_N_MAP]
        s.map_tp, s.map_fp, s.map_fn = _map_counts(
            _threshold(p_map, MAP_THRESHOLD, strict=False), gt_map
        )
        if self.oracle:
            assert s.oracle_tp is not None and s.oracle_fp is not None and s.oracle_fn is not None
            for j, t in enumerate(ORACLE_THRESHOLDS):
                tp, fp, fn = _map_counts(_threshold(p_map, t, strict=False), gt_map)
                s.oracle_tp[:, j], s.oracle_fp[:, j], s.oracle_fn[:, j] = tp, fp, fn
        return s

    def update(
        self,
        probs: NDArray[np.floating],
        target: BEVTarget,
        condition: str,
        *,
        logits: bool = False,
        scene: str | None = None,
    ) -> None:
        """Add one frame: ``probs`` (8, Z, X) in OUTPUT_CHANNELS order (or logits), its target."""
        _check_condition(condition)
        s = self._frame_sums(probs, target, logits=logits)
        self._groups["all"].add(s)
        self._groups[condition].add(s)
        if scene is not None:
            self._scenes.setdefault(str(scene), _Sums.new(False)).add(s)

    def merge(self, other: IoUAccumulator) -> IoUAccumulator:
        """Add another accumulator's counts (disjoint frames) in place; returns self.

        A scene present in both gets its counts added, so shards may split a scene.
        """
        if not isinstance(other, IoUAccumulator):
            raise ValueError(f"can only merge an IoUAccumulator, got {type(other).__name__}")
        if other.zx != self.zx:
            raise ValueError(
                f"cannot merge accumulators of different grids: {self.zx} vs {other.zx}"
            )
        if other.oracle != self.oracle:
            raise ValueError(
                "cannot merge an accumulator with the oracle table into one without it"
            )
        if any(not np.array_equal(a, b) for a, b in zip(self._rings, other._rings, strict=True)):
            raise ValueError("cannot merge accumulators that use different ring masks")
        for g in GROUPS:
            self._groups[g].add(other._groups[g])
        for name, s in other._scenes.items():
            self._scenes.setdefault(name, _Sums.new(False)).add(s)
        return self

    def sums(self) -> dict[str, Any]:
        """Raw integer counts (JSON-serialisable) from which every figure can be recomputed."""
        out: dict[str, Any] = {g: self._groups[g].to_json() for g in GROUPS}
        if self._scenes:
            out["scenes"] = {name: s.to_json() for name, s in sorted(self._scenes.items())}
        return out

    def result(self) -> dict[str, Any]:
        """All figures in percent plus the raw sums (JSON-serialisable).

        Top-level keys describe "all" frames: ``vehicle_iou``, ``vehicle_iou_rings``, ``map_iou``
        (per class), ``map_miou`` (ours: mean over all 7), ``map_miou_official`` (mean over
        non-zero classes), ``map_n_nonzero`` and, with ``oracle=True``, ``oracle``. The same
        block is repeated per condition under ``conditions``. Groups without frames give None.
        """
        out = _summary(self._groups["all"])
        out["conditions"] = {c: _summary(self._groups[c]) for c in CONDITIONS}
        out["settings"] = {
            "format": RESULT_FORMAT,
            "grid_zx": list(self.zx),
            "grid_bounds_m": [float(b) for b in self.grid.bounds_m],
            "custom_rings": self.custom_rings,
            "vehicle_rule": (
                f"p > {VEHICLE_THRESHOLD} inside valid; 100*sum(I)/(sum(U)+{VEHICLE_EPS})"
            ),
            "map_rule": (
                f"p >= {MAP_THRESHOLD}, no mask; 100*sum(TP)/sum(TP+FP+FN+{MAP_EPS_PER_SAMPLE})"
            ),
            "map_miou": "mean over all 7 classes",
            "map_miou_official": "mean over classes with non-zero IoU",
            "rings": "Chebyshev squares around the grid centre (contract.ring_masks)",
            "classes": list(MAP_CLASSES),
            "oracle": self.oracle,
        }
        out["sums"] = self.sums()
        return out

    @staticmethod
    def from_result(
        result: Mapping[str, Any],
        grid: BEVGrid | None = None,
        *,
        rings: Mapping[str, NDArray[np.bool_]] | None = None,
    ) -> IoUAccumulator:
        """Rebuild an accumulator from a :meth:`result` (or its ``"sums"``), e.g. to merge shards.

        The grid is read from the result's settings when present, else ``grid`` (default grid).
        A result made with custom ring masks needs the same ``rings`` again (they are not stored).
        """
        sums = result.get("sums", result)
        if not isinstance(sums, Mapping) or any(g not in sums for g in GROUPS):
            raise ValueError(f"result has no raw sums: expected keys {GROUPS} under 'sums'")
        settings = result.get("settings", {})
        if settings.get("custom_rings") and rings is None:
            raise ValueError(
                "this result used custom ring masks: pass the same rings= to from_result"
            )
        if grid is None:
            zx = settings.get("grid_zx")
            bounds = settings.get("grid_bounds_m")
            if zx is None:
                grid = DEFAULT_GRID
            elif bounds is None:
                grid = BEVGrid(Z=int(zx[0]), X=int(zx[1]))
            else:
                b = tuple(float(v) for v in bounds)
                if len(b) != 6:
                    raise ValueError(f"settings.grid_bounds_m must hold 6 numbers, got {bounds!r}")
                grid = BEVGrid(Z=int(zx[0]), X=int(zx[1]), bounds_m=b)
        groups = {g: _Sums.from_json(sums[g], f"sums.{g}") for g in GROUPS}
        oracle = groups["all"].has_oracle
        if any(s.has_oracle != oracle for s in groups.values()):
            raise ValueError("sums: the oracle table must be present in every group or in none")
        acc = IoUAccumulator(grid, oracle=oracle, rings=rings)
        acc._groups = groups
        acc._scenes = {
            str(k): _Sums.from_json(v, f"sums.scenes.{k}")
            for k, v in sums.get("scenes", {}).items()
        }
        return acc

    def scene_bootstrap(
        self, *, n_resamples: int = 1000, confidence: float = 0.95, seed: int = 0
    ) -> dict[str, tuple[float, float]]:
        """Percentile intervals of the headline IoUs by resampling scenes (``corruptions.md`` §4.3).

        Scenes are drawn with replacement and the dataset-level sums recomputed, so the intervals
        reflect scene-to-scene variance of the same sum-based metric. Needs ``scene=`` in update.
        Returns ``{"vehicle_iou": (lo, hi), "vehicle_iou_<ring>": ..., "map_miou": ...,
        "map_miou_official": ..., "map_iou_<class>": ...}``.
        """
        if len(self._scenes) < 2:
            raise ValueError(
                "scene_bootstrap needs per-scene counts of at least 2 scenes (update(scene=...))"
            )
        if n_resamples < 1:
            raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {confidence}")
        scenes = [self._scenes[k] for k in sorted(self._scenes)]
        n = len(scenes)
        rng = np.random.default_rng(seed)
        draws = rng.integers(0, n, size=(n_resamples, n))
        weights = np.stack([np.bincount(row, minlength=n) for row in draws]).astype(np.float64)
        vi = weights @ np.stack([s.veh_i for s in scenes]).astype(np.float64)
        vu = weights @ np.stack([s.veh_u for s in scenes]).astype(np.float64)
        tp = weights @ np.stack([s.map_tp for s in scenes]).astype(np.float64)
        den = weights @ np.stack([s.map_tp + s.map_fp + s.map_fn for s in scenes]).astype(
            np.float64
        )
        nf = weights @ np.asarray([s.n_frames for s in scenes], dtype=np.float64)
        veh = 100.0 * vi / (vu + VEHICLE_EPS)
        cls = 100.0 * tp / (den + nf[:, None] * MAP_EPS_PER_SAMPLE)
        miou = cls.mean(axis=1)
        nz = np.count_nonzero(cls, axis=1)
        miou_off = np.where(nz > 0, cls.sum(axis=1) / np.maximum(nz, 1), 0.0)
        q = [(1.0 - confidence) / 2.0 * 100.0, (1.0 + confidence) / 2.0 * 100.0]

        def ci(x: NDArray[np.float64]) -> tuple[float, float]:
            lo, hi = np.percentile(x, q)
            return float(lo), float(hi)

        out = {"vehicle_iou": ci(veh[:, 0])}
        for k, r in enumerate(RING_NAMES, start=1):
            out[f"vehicle_iou_{r}"] = ci(veh[:, k])
        out["map_miou"] = ci(miou)
        out["map_miou_official"] = ci(miou_off)
        for k, c in enumerate(MAP_CLASSES):
            out[f"map_iou_{c}"] = ci(cls[:, k])
        return out


# --- per-frame IoU for closed-loop logging --------------------------------------------------------


def _frame_ratio(i: int, u: int) -> float:
    """Per-frame IoU in percent; NaN when the union is empty (nothing to get right or wrong)."""
    return 100.0 * i / u if u > 0 else math.nan


def frame_iou(
    probs: NDArray[np.floating],
    target: BEVTarget,
    *,
    corridor: NDArray[np.bool_] | None = None,
    logits: bool = False,
    grid: BEVGrid | None = None,
    rings: Mapping[str, NDArray[np.bool_]] | None = None,
    vehicle_threshold: float = VEHICLE_THRESHOLD,
) -> dict[str, float]:
    """IoU of a single frame with the official rules, as a flat dict for per-step logging.

    Unlike the dataset metric, a frame whose union is empty gets NaN (an empty road is neither
    a hit nor a miss); the raw counts are included so a logger can still sum them. Keys:
    ``vehicle_iou``, ``vehicle_iou_<ring>``, ``vehicle_i``, ``vehicle_u``, ``map_iou_<class>``,
    ``map_miou`` (NaN-skipping mean over classes), and with ``corridor`` (Z, X) bool:
    ``corridor_iou``, ``corridor_i``, ``corridor_u``, ``corridor_fp_cells``, ``corridor_fn_cells``
    (vehicle cells inside the corridor, valid mask applied). The vehicle is positive iff
    ``p > vehicle_threshold`` (official: 0.5, strict).
    """
    p = _as_probs(probs, logits, None)
    zx = (int(p.shape[1]), int(p.shape[2]))
    if grid is not None and zx != (grid.Z, grid.X):
        raise ValueError(f"probs grid {zx} does not match grid ({grid.Z}, {grid.X})")
    if rings is None:
        rings = ring_masks(grid if grid is not None else BEVGrid(Z=zx[0], X=zx[1]))
    _check_rings(rings, zx)
    gt_veh, gt_map, valid = _target_masks(target, zx)
    pred_veh = _threshold(p[VEHICLE_CHANNEL], vehicle_threshold, strict=True)
    regions: list[NDArray[np.bool_] | None] = [
        None,
        *[np.asarray(rings[r], bool) for r in RING_NAMES],
    ]
    if corridor is not None:
        corr = np.asarray(corridor, dtype=bool)
        if corr.shape != zx:
            raise ValueError(f"corridor mask must have shape {zx}, got {corr.shape}")
        regions.append(corr)
    vi, vu = _vehicle_counts(pred_veh, gt_veh, valid, regions)
    out: dict[str, float] = {"vehicle_iou": _frame_ratio(int(vi[0]), int(vu[0]))}
    for k, r in enumerate(RING_NAMES, start=1):
        out[f"vehicle_iou_{r}"] = _frame_ratio(int(vi[k]), int(vu[k]))
    out["vehicle_i"], out["vehicle_u"] = float(vi[0]), float(vu[0])
    if corridor is not None:
        out["corridor_iou"] = _frame_ratio(int(vi[-1]), int(vu[-1]))
        out["corridor_i"], out["corridor_u"] = float(vi[-1]), float(vu[-1])
        out["corridor_fp_cells"] = float(np.count_nonzero(pred_veh & ~gt_veh & valid & corr))
        out["corridor_fn_cells"] = float(np.count_nonzero(~pred_veh & gt_veh & valid & corr))
    tp, fp, fn = _map_counts(_threshold(p[:_N_MAP], MAP_THRESHOLD, strict=False), gt_map)
    per_class = [_frame_ratio(int(a), int(a + b + c)) for a, b, c in zip(tp, fp, fn, strict=True)]
    for c, v in zip(MAP_CLASSES, per_class, strict=True):
        out[f"map_iou_{c}"] = v
    defined = [v for v in per_class if not math.isnan(v)]
    out["map_miou"] = sum(defined) / len(defined) if defined else math.nan
    return out


# --- robustness over a corruption suite -----------------------------------------------------------

Severity = int | str
SuiteScores = Mapping[str, Mapping[Any, float]]


def _severity_key(s: Any, where: str) -> Severity:
    """Severity keys are ints; int-like strings (JSON round trips) become ints."""
    if isinstance(s, bool):
        raise ValueError(f"{where}: severity must be an int or a string label, got {s!r}")
    if isinstance(s, (int, np.integer)):
        return int(s)
    if isinstance(s, str):
        t = s.strip()
        return int(t) if t.lstrip("+-").isdigit() else t
    raise ValueError(f"{where}: severity must be an int or a string label, got {s!r}")


def _score(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: score must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{where}: score must be finite, got {f}")
    return f


def _suite(scores: SuiteScores, what: str) -> dict[str, dict[Severity, float]]:
    """Validate ``{corruption: {severity: score}}`` and normalise the severity keys."""
    if not isinstance(scores, Mapping) or not scores:
        raise ValueError(
            f"{what}: expected a non-empty mapping {{corruption: {{severity: score}}}}"
        )
    out: dict[str, dict[Severity, float]] = {}
    for c, sev in scores.items():
        if not isinstance(c, str):
            raise ValueError(f"{what}: corruption names must be strings, got {c!r}")
        if not isinstance(sev, Mapping) or not sev:
            raise ValueError(
                f"{what}[{c!r}]: expected a non-empty mapping {{severity: score}}, got {sev!r}"
            )
        d: dict[Severity, float] = {}
        for s, v in sev.items():
            key = _severity_key(s, f"{what}[{c!r}]")
            if key in d:
                raise ValueError(f"{what}[{c!r}]: severity {key!r} is given twice")
            d[key] = _score(v, f"{what}[{c!r}][{s!r}]")
        out[c] = d
    return out


def _clean(v: Any, what: str) -> float:
    f = _score(v, what)
    if f <= 0.0:
        raise ValueError(f"{what} must be > 0 to normalise by it, got {f}")
    return f


def _paired(
    a: dict[str, dict[Severity, float]],
    b: dict[str, dict[Severity, float]],
    name_a: str,
    name_b: str,
    corruptions: Iterable[str] | None,
) -> list[str]:
    """Corruptions to compare: all (keys must match) or the chosen ones (must be in both).

    Severities must match per corruption, otherwise sums over severities are not comparable.
    """
    if corruptions is None:
        only_a = [c for c in a if c not in b]
        only_b = [c for c in b if c not in a]
        if only_a or only_b:
            raise ValueError(
                f"corruption keys differ: {name_b} lacks {only_a}, {name_a} lacks {only_b} "
                "(pass corruptions=[...] to compare a subset)"
            )
        chosen = list(a)
    else:
        chosen = list(corruptions)
        if not chosen:
            raise ValueError("corruptions must name at least one corruption")
        for src, name in ((a, name_a), (b, name_b)):
            missing = [c for c in chosen if c not in src]
            if missing:
                raise ValueError(f"{name} has no scores for corruption(s) {missing}")
    for c in chosen:
        if set(a[c]) != set(b[c]):
            raise ValueError(
                f"severities of {c!r} differ: {name_a} has {sorted(map(str, a[c]))}, "
                f"{name_b} has {sorted(map(str, b[c]))}"
            )
    return chosen


def _select(
    a: dict[str, dict[Severity, float]], corruptions: Iterable[str] | None, what: str
) -> list[str]:
    if corruptions is None:
        return list(a)
    chosen = list(corruptions)
    if not chosen:
        raise ValueError("corruptions must name at least one corruption")
    missing = [c for c in chosen if c not in a]
    if missing:
        raise ValueError(f"{what} has no scores for corruption(s) {missing}")
    return chosen


def _mean(values: Iterable[float]) -> float:
    vals = list(values)
    return sum(vals) / len(vals)


def corruption_error(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    max_score: float = 100.0,
    corruptions: Iterable[str] | None = None,
) -> dict[str, float]:
    """Corruption error per corruption, in percent (baseline model = 100).

    ``CE_c = 100 * sum_s (max - M_{c,s}) / sum_s (max - M_{c,s}^base)`` with M in percent
    (``max_score=100``; use 1.0 for fractions). This is ImageNet-C / RoboBEV's CE with the error
    ``1 - M``. The baseline is a named model (ours: the official BEVCar DINOv2 checkpoint). Lower is
    better. Because BEV IoUs are far from 100, plain CE is dominated by clean accuracy; report
    :func:`relative_corruption_error` next to it.
    """
    m = _suite(model_scores, "model_scores")
    b = _suite(baseline_scores, "baseline_scores")
    out: dict[str, float] = {}
    for c in _paired(m, b, "model_scores", "baseline_scores", corruptions):
        for name, d in (("model_scores", m), ("baseline_scores", b)):
            above = [s for s, v in d[c].items() if v > max_score]
            if above:
                raise ValueError(
                    f"{name}[{c!r}] has scores above max_score={max_score} at severities {above}"
                )
        num = sum(max_score - v for v in m[c].values())
        den = sum(max_score - v for v in b[c].values())
        if den == 0.0:
            raise ValueError(f"baseline error of {c!r} is zero (perfect baseline): CE is undefined")
        out[c] = 100.0 * num / den
    return out


def mce(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    max_score: float = 100.0,
    corruptions: Iterable[str] | None = None,
) -> float:
    """Mean corruption error in percent: the plain mean of :func:`corruption_error` over c.

    Pass ``corruptions`` to get a group's mCE (camera photometric, radar, ...).
    """
    return _mean(
        corruption_error(
            model_scores, baseline_scores, max_score=max_score, corruptions=corruptions
        ).values()
    )


def relative_corruption_error(
    model_scores: SuiteScores,
    model_clean: float,
    baseline_scores: SuiteScores,
    baseline_clean: float,
    *,
    corruptions: Iterable[str] | None = None,
) -> dict[str, float]:
    """Relative CE per corruption, in percent: the drop from clean, relative to the baseline's drop.

    ``relCE_c = 100 * sum_s (M_clean - M_{c,s}) / sum_s (M_clean^base - M_{c,s}^base)``. Unlike
    CE it does not charge a model for its clean accuracy. A baseline without any net drop on c
    makes it undefined (ValueError); a negative value means one of the two improved.
    """
    m = _suite(model_scores, "model_scores")
    b = _suite(baseline_scores, "baseline_scores")
    mc = _score(model_clean, "model_clean")
    bc = _score(baseline_clean, "baseline_clean")
    out: dict[str, float] = {}
    for c in _paired(m, b, "model_scores", "baseline_scores", corruptions):
        num = sum(mc - v for v in m[c].values())
        den = sum(bc - v for v in b[c].values())
        if den == 0.0:
            raise ValueError(f"baseline has no net drop on {c!r}: relative CE is undefined")
        out[c] = 100.0 * num / den
    return out


def mean_relative_corruption_error(
    model_scores: SuiteScores,
    model_clean: float,
    baseline_scores: SuiteScores,
    baseline_clean: float,
    *,
    corruptions: Iterable[str] | None = None,
) -> float:
    """Mean of :func:`relative_corruption_error` over corruptions, in percent."""
    return _mean(
        relative_corruption_error(
            model_scores, model_clean, baseline_scores, baseline_clean, corruptions=corruptions
        ).values()
    )


def resilience_rate(
    scores: SuiteScores, clean: float, *, corruptions: Iterable[str] | None = None
) -> dict[str, float]:
    """Resilience rate per corruption, in percent: how much of the clean score survives.

    ``RR_c = 100 * (1/S) * sum_s M_{c,s} / M_clean`` (RoboBEV's RR, MultiCorrupt's RA_c). It needs
    no baseline model, so it compares models of different clean accuracy fairly.
    """
    d = _suite(scores, "scores")
    cl = _clean(clean, "clean")
    return {
        c: 100.0 * _mean(v / cl for v in d[c].values()) for c in _select(d, corruptions, "scores")
    }


def mrr(scores: SuiteScores, clean: float, *, corruptions: Iterable[str] | None = None) -> float:
    """Mean resilience rate in percent: mean of :func:`resilience_rate` over corruptions (= mRA)."""
    return _mean(resilience_rate(scores, clean, corruptions=corruptions).values())


def relative_drop(scores: SuiteScores, clean: float) -> dict[str, dict[Severity, float]]:
    """Relative drop per corruption and severity in percent: ``100 * (M_clean - M_cs) / M_clean``.

    The Dong et al. style figure; positive = worse than clean. Severity keys are normalised
    (int-like strings become ints).
    """
    d = _suite(scores, "scores")
    cl = _clean(clean, "clean")
    return {c: {s: 100.0 * (cl - v) / cl for s, v in sev.items()} for c, sev in d.items()}


def mean_relative_drop(scores: SuiteScores, clean: float) -> dict[str, float]:
    """Per corruption, the mean over severities of :func:`relative_drop` (= 100 - RR_c)."""
    return {c: _mean(sev.values()) for c, sev in relative_drop(scores, clean).items()}


def relative_robustness_accuracy(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    corruptions: Iterable[str] | None = None,
) -> dict[str, float]:
    """RRA per corruption, in percent: ``100 * (sum_s M_{c,s} / sum_s M_{c,s}^base - 1)``.

    MultiCorrupt's form: how much better (positive) or worse than the baseline model a model
    scores under corruption c, summed over severities.
    """
    m = _suite(model_scores, "model_scores")
    b = _suite(baseline_scores, "baseline_scores")
    out: dict[str, float] = {}
    for c in _paired(m, b, "model_scores", "baseline_scores", corruptions):
        den = sum(b[c].values())
        if den == 0.0:
            raise ValueError(f"baseline scores of {c!r} sum to zero: RRA is undefined")
        out[c] = 100.0 * (sum(m[c].values()) / den - 1.0)
    return out


def mrra(
    model_scores: SuiteScores,
    baseline_scores: SuiteScores,
    *,
    corruptions: Iterable[str] | None = None,
) -> float:
    """Mean of :func:`relative_robustness_accuracy` over corruptions, in percent."""
    return _mean(
        relative_robustness_accuracy(
            model_scores, baseline_scores, corruptions=corruptions
        ).values()
    )


def mpc(scores: SuiteScores, *, corruptions: Iterable[str] | None = None) -> float:
    """Mean performance under corruption (Michaelis et al.): mean over c of the mean over s."""
    d = _suite(scores, "scores")
    return _mean(_mean(d[c].values()) for c in _select(d, corruptions, "scores"))


def rpc(scores: SuiteScores, clean: float, *, corruptions: Iterable[str] | None = None) -> float:
    """Relative performance under corruption in percent: ``100 * mPC / M_clean``."""
    return 100.0 * mpc(scores, corruptions=corruptions) / _clean(clean, "clean")


def fusion_gain(
    fusion_scores: SuiteScores,
    camera_scores: SuiteScores,
    *,
    camera_clean: float | None = None,
) -> dict[str, dict[Severity, float]]:
    """Fusion gain in IoU points: ``G_{c,s} = M_{c,s}^{camera+radar} - M_{c,s}^{camera-only}``.

    Same corruption, same severity. A radar corruption leaves the camera-only model untouched, so
    for corruptions missing from ``camera_scores`` the camera-only clean score ``camera_clean`` is
    used at every severity (if given; otherwise that is an error). G < 0 means the fused model is
    worse than not having radar at all.
    """
    f = _suite(fusion_scores, "fusion_scores")
    cam = _suite(camera_scores, "camera_scores") if camera_scores else {}
    cam_clean = None if camera_clean is None else _score(camera_clean, "camera_clean")
    extra = [c for c in cam if c not in f]
    if extra:
        raise ValueError(f"camera_scores has corruption(s) {extra} that fusion_scores lacks")
    out: dict[str, dict[Severity, float]] = {}
    for c, sev in f.items():
        if c in cam:
            if set(cam[c]) != set(sev):
                raise ValueError(
                    f"severities of {c!r} differ: fusion_scores has {sorted(map(str, sev))}, "
                    f"camera_scores has {sorted(map(str, cam[c]))}"
                )
            out[c] = {s: v - cam[c][s] for s, v in sev.items()}
        elif cam_clean is not None:
            out[c] = {s: v - cam_clean for s, v in sev.items()}
        else:
            raise ValueError(
                f"camera_scores has no scores for {c!r}; pass camera_clean= if the camera-only "
                "model is unaffected by it (radar corruptions)"
            )
    return out


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1) over corruption seeds (§4.3: >= 3 seeds).

    A single value gets std 0.0 so that tables still render; report the seed count with it.
    """
    vals = [_score(v, "values") for v in values]
    if not vals:
        raise ValueError("mean_std needs at least one value")
    m = sum(vals) / len(vals)
    if len(vals) == 1:
        return m, 0.0
    var = sum((v - m) ** 2 for v in vals) / (len(vals) - 1)
    return m, math.sqrt(var)


def robustness_summary(
    scores: SuiteScores,
    clean: float,
    *,
    baseline_scores: SuiteScores | None = None,
    baseline_clean: float | None = None,
    max_score: float = 100.0,
    corruptions: Iterable[str] | None = None,
) -> dict[str, Any]:
    """Every suite metric of one model in one JSON-serialisable dict (for the CLI and reports).

    ``per_corruption[c]`` holds ``mean`` (mean score over severities), ``rr`` and ``drop``; with a
    baseline also ``ce``, ``rel_ce`` (needs ``baseline_clean``) and ``rra``. Aggregates: ``mpc``,
    ``rpc``, ``mrr`` and, with a baseline, ``mce``, ``mrce`` and ``mrra``.
    """
    d = _suite(scores, "scores")
    chosen = _select(d, corruptions, "scores")
    sub = {c: d[c] for c in chosen}
    rr = resilience_rate(sub, clean)
    drop = mean_relative_drop(sub, clean)
    per: dict[str, dict[str, float]] = {
        c: {"mean": _mean(sub[c].values()), "rr": rr[c], "drop": drop[c]} for c in chosen
    }
    out: dict[str, Any] = {
        "clean": _score(clean, "clean"),
        "corruptions": chosen,
        "mpc": mpc(sub),
        "rpc": rpc(sub, clean),
        "mrr": _mean(rr.values()),
    }
    if baseline_scores is not None:
        ce = corruption_error(sub, baseline_scores, max_score=max_score, corruptions=chosen)
        rra = relative_robustness_accuracy(sub, baseline_scores, corruptions=chosen)
        for c in chosen:
            per[c]["ce"] = ce[c]
            per[c]["rra"] = rra[c]
        out["mce"] = _mean(ce.values())
        out["mrra"] = _mean(rra.values())
        if baseline_clean is not None:
            rce = relative_corruption_error(
                sub, clean, baseline_scores, baseline_clean, corruptions=chosen
            )
            for c in chosen:
                per[c]["rel_ce"] = rce[c]
            out["mrce"] = _mean(rce.values())
    out["per_corruption"] = per
    return out


# --- rows for bevcar.tables -----------------------------------------------------------------------


def iou_rows(result: Mapping[str, Any], *, per_class: bool = True) -> list[dict[str, Any]]:
    """Rows ALL / DAY / RAIN / NIGHT of an :meth:`IoUAccumulator.result`, as the official tables.

    Keys: ``split``, ``frames``, ``vehicle``, one per ring, ``map_miou`` (ours, / 7),
    ``map_miou_official`` and, with ``per_class``, one per map class. Values are percent or None
    (a split without frames); feed them to ``bevcar.tables.Table.from_rows``.
    """
    if "conditions" not in result or "vehicle_iou" not in result:
        raise ValueError("iou_rows expects the dict returned by IoUAccumulator.result()")
    blocks = [("ALL", result)] + [(c.upper(), result["conditions"][c]) for c in CONDITIONS]
    rows: list[dict[str, Any]] = []
    for name, block in blocks:
        row: dict[str, Any] = {
            "split": name,
            "frames": block["n_frames"],
            "vehicle": block["vehicle_iou"],
        }
        row.update({r: block["vehicle_iou_rings"][r] for r in RING_NAMES})
        row["map_miou"] = block["map_miou"]
        row["map_miou_official"] = block["map_miou_official"]
        if per_class:
            row.update({c: block["map_iou"][c] for c in MAP_CLASSES})
        rows.append(row)
    return rows


def robustness_rows(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One row per corruption of a :func:`robustness_summary`, then a ``mean`` row of aggregates.

    Keys: ``corruption``, ``mean`` (score), ``rr``, ``drop`` and, where computed, ``ce``,
    ``rel_ce``, ``rra``. The last row holds mPC, mRR, mean drop, mCE, mRCE and mRRA.
    """
    if "per_corruption" not in summary:
        raise ValueError("robustness_rows expects the dict returned by robustness_summary()")
    keys = ("mean", "rr", "drop", "ce", "rel_ce", "rra")
    per = summary["per_corruption"]
    rows = [{"corruption": c, **{k: per[c][k] for k in keys if k in per[c]}} for c in per]
    agg: dict[str, Any] = {"corruption": "mean", "mean": summary["mpc"], "rr": summary["mrr"]}
    agg["drop"] = _mean(per[c]["drop"] for c in per)
    for key, src in (("ce", "mce"), ("rel_ce", "mrce"), ("rra", "mrra")):
        if src in summary:
            agg[key] = summary[src]
    rows.append(agg)
    return rows
