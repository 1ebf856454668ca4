"""BEV IoU, the one definition every part of the testbed uses (numpy and SciPy; importable without torch).

Computed exactly like BEVCar's ``eval.py`` so that our numbers can be put next to the paper's
(rules in ``docs/metrics.md``):

- vehicle: positive iff ``p > 0.5`` (``round(sigmoid)`` sends exactly 0.5 to 0), cells with
  ``valid == 0`` ignored, intersections and unions **summed over the dataset**, then
  ``IoU = 100 * sum(I) / (sum(U) + 1e-4)``; the same per Chebyshev distance ring;
- map classes: positive iff ``p >= 0.4``, no ignore mask, ``IoU = 100 * sum(TP) /
  sum(TP + FP + FN + 1e-4)`` where the 1e-4 is added once per sample;
- mean map IoU: **ours** divides by all seven classes (a class the model never gets right must
  hurt the mean); the **official** figure divides by the number of classes with non-zero IoU.
  Both are reported, under different keys.

Two aggregations, always named where they are shown: **dataset-level** (:class:`IoUAccumulator`,
integer sums over all frames, the official one) and **per-frame** (:func:`frame_iou`, the same
thresholds on one frame; the closed loop averages it per episode).

Everything an accumulator knows is integer counts, so accumulators of disjoint shards merge
exactly (``merge``) and a stored result can be reloaded and recomputed (``from_result``).
Robustness over a corruption suite (mCE, mRR, ...) lives in :mod:`metrics.robustness`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcontract import (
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
    finite = np.isfinite(arr)
    if not np.all(finite):
        # A channel that is NaN everywhere is "not predicted" (bevcontract.model); NaN or inf
        # anywhere else is a broken prediction.
        unpredicted = np.isnan(arr).all(axis=(1, 2))
        if not np.all(finite[~unpredicted]):
            raise ValueError("probs contains NaN or inf (a channel the model does not predict must be NaN everywhere)")
        if unpredicted.all():
            raise ValueError("probs predicts no channel (every channel is NaN)")
        arr = arr.copy()
        arr[unpredicted] = 0.0  # counted as "nothing predicted"; the summary shows these as n/a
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
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Intersections, unions and predicted cells (one per region, None = whole grid) of the
    masked vehicle. The predicted count is what IoU alone hides: precision = I / P."""
    inter = pred & gt & valid
    union = (pred | gt) & valid
    predv = pred & valid
    i_list, u_list, p_list = [], [], []
    for region in regions:
        if region is None:
            i_list.append(np.count_nonzero(inter))
            u_list.append(np.count_nonzero(union))
            p_list.append(np.count_nonzero(predv))
        else:
            i_list.append(np.count_nonzero(inter & region))
            u_list.append(np.count_nonzero(union & region))
            p_list.append(np.count_nonzero(predv & region))
    return tuple(np.asarray(v, dtype=np.int64) for v in (i_list, u_list, p_list))  # type: ignore[return-value]


#: Rows of the phantom-object counts (:func:`_phantom_counts`), per region.
PHANTOM_ROWS: tuple[str, ...] = ("blobs", "on_drivable", "cells")
_DRIVABLE_INDEX = MAP_CLASSES.index("drivable_area")
#: A phantom keeps this many cells (1 m on the 0.5 m grid) from every GT vehicle: closer, a blob
#: is a vehicle's boundary error, and whether it merged with that vehicle's own (kept or missed)
#: blob must not decide whether it counts.
PHANTOM_CLEARANCE_CELLS = 2
_EIGHT_NEIGHBOURS = np.ones((3, 3), dtype=bool)


def _phantom_counts(
    pred: NDArray[np.bool_],
    gt: NDArray[np.bool_],
    valid: NDArray[np.bool_],
    drivable: NDArray[np.bool_],
    rings: Sequence[NDArray[np.bool_]],
) -> NDArray[np.int64]:
    """(3, 1 + rings) phantom objects: 8-connected blobs of predicted vehicle cells (inside
    valid) with no cell within PHANTOM_CLEARANCE_CELLS of a GT vehicle cell, counted in the
    region (all, then each ring) of the blob's centroid cell. Rows (:data:`PHANTOM_ROWS`): blobs, blobs whose centroid lies on the GT
    drivable area, and their cells.

    Why: false-positive cells alone cannot tell one large hallucinated car from many small
    specks, nor near from far, and a planner brakes per phantom object in its corridor.
    """
    from scipy import ndimage  # labelling: SciPy does it in C; not worth a hand-written pass

    out = np.zeros((len(PHANTOM_ROWS), 1 + len(rings)), np.int64)
    pv = pred & valid
    lab, n = ndimage.label(pv, structure=_EIGHT_NEIGHBOURS)
    if n == 0:
        return out
    near_gt = ndimage.binary_dilation(gt, structure=_EIGHT_NEIGHBOURS, iterations=PHANTOM_CLEARANCE_CELLS)
    touched = np.zeros(n + 1, bool)
    touched[lab[pv & near_gt]] = True
    flat = lab.ravel()
    size = np.bincount(flat, minlength=n + 1)
    rows, cols = np.divmod(np.arange(flat.size), lab.shape[1])
    ids = np.nonzero(~touched[1:])[0] + 1
    if len(ids) == 0:
        return out
    r0 = np.rint(np.bincount(flat, weights=rows, minlength=n + 1)[ids] / size[ids]).astype(np.int64)
    c0 = np.rint(np.bincount(flat, weights=cols, minlength=n + 1)[ids] / size[ids]).astype(np.int64)
    road = drivable[r0, c0]
    for k, member in enumerate([np.ones(len(ids), bool), *[ring[r0, c0] for ring in rings]]):
        out[0, k] = np.count_nonzero(member)
        out[1, k] = np.count_nonzero(member & road)
        out[2, k] = int(size[ids][member].sum())
    return out


#: Rows of the true-object counts (:func:`_object_counts`), per region.
OBJECT_ROWS: tuple[str, ...] = ("objects", "found")


def _object_counts(
    pred: NDArray[np.bool_], gt: NDArray[np.bool_], valid: NDArray[np.bool_], rings: Sequence[NDArray[np.bool_]]
) -> NDArray[np.int64]:
    """(2, 1 + rings) true vehicles: 8-connected blobs of GT vehicle cells inside valid, and
    how many of them hold at least one predicted cell, counted in the region (all, then each
    ring) of the blob's centroid cell.

    Why: cell recall cannot tell a car predicted a little too small or a cell off from a car not
    seen at all, and a planner brakes for the first and drives into the second. A network whose
    blobs are tight (a calibration that favours precision) has a low cell recall but finds
    nearly every car; the closed-loop surrogate must drop cars at the object rate.
    """
    from scipy import ndimage  # labelling, as in _phantom_counts

    out = np.zeros((len(OBJECT_ROWS), 1 + len(rings)), np.int64)
    gv = gt & valid
    lab, n = ndimage.label(gv, structure=_EIGHT_NEIGHBOURS)
    if n == 0:
        return out
    found = np.zeros(n + 1, bool)
    found[lab[gv & pred]] = True
    flat = lab.ravel()
    size = np.bincount(flat, minlength=n + 1)[1:]
    rows, cols = np.divmod(np.arange(flat.size), lab.shape[1])
    r0 = np.rint(np.bincount(flat, weights=rows, minlength=n + 1)[1:] / size).astype(np.int64)
    c0 = np.rint(np.bincount(flat, weights=cols, minlength=n + 1)[1:] / size).astype(np.int64)
    for k, member in enumerate([np.ones(n, bool), *[ring[r0, c0] for ring in rings]]):
        out[0, k] = np.count_nonzero(member)
        out[1, k] = np.count_nonzero(member & found[1:])
    return out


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
    #: predicted vehicle cells inside valid; None for counts stored before it was recorded
    veh_p: NDArray[np.int64] | None = field(
        default_factory=lambda: np.zeros(1 + len(RING_NAMES), np.int64)
    )
    #: (3, 1 + rings) phantom objects (:func:`_phantom_counts`); None for counts stored before
    phantoms: NDArray[np.int64] | None = field(
        default_factory=lambda: np.zeros((len(PHANTOM_ROWS), 1 + len(RING_NAMES)), np.int64)
    )
    #: (2, 1 + rings) true vehicles and those found (:func:`_object_counts`); None for counts stored before
    objects: NDArray[np.int64] | None = field(
        default_factory=lambda: np.zeros((len(OBJECT_ROWS), 1 + len(RING_NAMES)), np.int64)
    )
    map_tp: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_N_MAP, np.int64))
    map_fp: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_N_MAP, np.int64))
    map_fn: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_N_MAP, np.int64))
    #: per OUTPUT_CHANNELS entry: whether the model predicts it (False: its figures are n/a)
    predicted: tuple[bool, ...] = (True,) * len(OUTPUT_CHANNELS)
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
        if other.n_frames and self.n_frames and other.predicted != self.predicted:
            raise ValueError("cannot add counts of predictions with different predicted channels")
        if other.n_frames and not self.n_frames:
            self.predicted = other.predicted
        self.n_frames += other.n_frames
        self.veh_i += other.veh_i
        self.veh_u += other.veh_u
        if self.veh_p is None or other.veh_p is None:
            self.veh_p = None  # older counts without it: precision unknown for the merged group
        else:
            self.veh_p += other.veh_p
        if self.phantoms is None or other.phantoms is None:
            self.phantoms = None  # likewise for phantom objects
        else:
            self.phantoms += other.phantoms
        if self.objects is None or other.objects is None:
            self.objects = None  # likewise for true-object counts
        else:
            self.objects += other.objects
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
            **({} if self.veh_p is None else {"vehicle_predicted": self.veh_p.tolist()}),
            **({} if self.phantoms is None else {"vehicle_phantoms": self.phantoms.tolist()}),
            **({} if self.objects is None else {"vehicle_objects": self.objects.tolist()}),
            "map_tp": self.map_tp.tolist(),
            "map_fp": self.map_fp.tolist(),
            "map_fn": self.map_fn.tolist(),
        }
        if not all(self.predicted):
            out["not_predicted"] = [c for c, p in zip(OUTPUT_CHANNELS, self.predicted, strict=True) if not p]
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
            veh_p=arr("vehicle_predicted", (n_v,)) if "vehicle_predicted" in d else None,
            phantoms=arr("vehicle_phantoms", (len(PHANTOM_ROWS), n_v)) if "vehicle_phantoms" in d else None,
            objects=arr("vehicle_objects", (len(OBJECT_ROWS), n_v)) if "vehicle_objects" in d else None,
            map_tp=arr("map_tp", (_N_MAP,)),
            map_fp=arr("map_fp", (_N_MAP,)),
            map_fn=arr("map_fn", (_N_MAP,)),
        )
        missing = d.get("not_predicted", [])
        if not isinstance(missing, list) or any(c not in OUTPUT_CHANNELS for c in missing):
            raise ValueError(f"{where}.not_predicted: expected a list of names from {list(OUTPUT_CHANNELS)}")
        s.predicted = tuple(c not in missing for c in OUTPUT_CHANNELS)
        if "oracle_tp" in d:
            shape = (_N_MAP, len(ORACLE_THRESHOLDS))
            s.oracle_tp = arr("oracle_tp", shape)
            s.oracle_fp = arr("oracle_fp", shape)
            s.oracle_fn = arr("oracle_fn", shape)
        return s


def vehicle_iou_from_sums(intersections: float, unions: float) -> float | None:
    """Official dataset-level vehicle IoU in percent: 100 * sum(I) / (sum(U) + 1e-4); None when
    the union is empty (no true and no predicted cell: undefined, not 0)."""
    if unions <= 0:
        return None
    return 100.0 * float(intersections) / (float(unions) + VEHICLE_EPS)


def map_iou_from_sums(tp: float, fp: float, fn: float, n_frames: int) -> float | None:
    """Official dataset-level map IoU in percent: 100 * TP / (TP + FP + FN + n_frames * 1e-4);
    None when TP + FP + FN is 0 (the class is absent from truth and prediction: undefined)."""
    if tp + fp + fn <= 0:
        return None
    return 100.0 * float(tp) / (float(tp + fp + fn) + n_frames * MAP_EPS_PER_SAMPLE)


def replicate_ious(
    weights: NDArray[np.floating],
    veh_i: NDArray[np.number],
    veh_u: NDArray[np.number],
    map_tp: NDArray[np.number],
    map_union: NDArray[np.number],
    n_frames: NDArray[np.number],
    predicted: Sequence[bool],
) -> dict[str, NDArray[np.float64]]:
    """Dataset-level IoUs of B weighted sums of S scenes' counts (the bootstrap's replicates).

    ``weights`` (B, S): how often each scene is drawn; ``veh_i`` / ``veh_u`` (S, R) per ring
    column (column 0 = all cells); ``map_tp`` / ``map_union`` (TP + FP + FN) (S, 7); ``n_frames``
    (S,); ``predicted`` per OUTPUT_CHANNELS entry. Returns ``vehicle_iou`` (B, R), ``map_iou``
    (B, 7), ``map_miou`` and ``map_miou_official`` (B,), with the official epsilons; NaN where a
    figure is undefined (empty union, channel not predicted), as None in :meth:`IoUAccumulator.result`.
    """
    w = np.asarray(weights, np.float64)
    vi, vu = w @ np.asarray(veh_i, np.float64), w @ np.asarray(veh_u, np.float64)
    tp, den = w @ np.asarray(map_tp, np.float64), w @ np.asarray(map_union, np.float64)
    nf = w @ np.asarray(n_frames, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        veh = np.where(vu > 0, 100.0 * vi / (vu + VEHICLE_EPS), np.nan)
        cls = np.where(den > 0, 100.0 * tp / (den + nf[:, None] * MAP_EPS_PER_SAMPLE), np.nan)
    if not predicted[VEHICLE_CHANNEL]:
        veh[:] = np.nan
    cls[:, [not p for p in predicted[:_N_MAP]]] = np.nan
    defined = np.isfinite(cls)
    n_def = defined.sum(axis=1)
    cls0 = np.where(defined, cls, 0.0)
    nz = np.count_nonzero(cls0, axis=1)
    return {
        "vehicle_iou": veh,
        "map_iou": cls,
        "map_miou": np.where(n_def > 0, cls0.sum(axis=1) / np.maximum(n_def, 1), np.nan),
        "map_miou_official": np.where(nz > 0, cls0.sum(axis=1) / np.maximum(nz, 1), np.where(n_def > 0, 0.0, np.nan)),
    }


def mean_map_iou(per_class_iou: Iterable[float | None], *, official: bool = False) -> float | None:
    """Mean map IoU over the *defined* classes (None = undefined: not predicted, or no true and
    no predicted cell); ours divides by every defined class, ``official=True`` skips classes at
    exactly 0. None when no class is defined.

    The official code divides by the count of non-zero class IoUs, which rewards a model for
    never predicting a rare class; our headline number therefore uses the fixed denominator.
    A model with every class at 0 gets 0 under both rules (the official code would give NaN).
    """
    given = list(per_class_iou)
    if not given:
        raise ValueError("mean_map_iou needs at least one class IoU")
    vals = [float(v) for v in given if v is not None]
    if not vals:
        return None
    if official:
        nonzero = [v for v in vals if v != 0.0]
        return sum(nonzero) / len(nonzero) if nonzero else 0.0
    return sum(vals) / len(vals)


def _phantom_summary(s: _Sums) -> dict[str, Any] | None:
    """Phantom objects per frame (all and per ring), their share on the drivable area and their
    mean size in cells; None for counts stored before phantoms were recorded."""
    if s.phantoms is None:
        return None
    blobs, road, cells = (s.phantoms[k].astype(float) for k in range(len(PHANTOM_ROWS)))
    share = [float(r / b) if b > 0 else None for r, b in zip(road, blobs, strict=True)]
    return {
        "per_frame": float(blobs[0] / s.n_frames),
        "per_frame_rings": {r: float(b / s.n_frames) for r, b in zip(RING_NAMES, blobs[1:], strict=True)},
        "on_drivable": share[0],
        "on_drivable_rings": dict(zip(RING_NAMES, share[1:], strict=True)),
        "cells_per_blob": float(cells[0] / blobs[0]) if blobs[0] > 0 else None,
    }


def _summary(s: _Sums) -> dict[str, Any]:
    """IoUs (percent) of one group; None everywhere when the group saw no frame."""
    if s.n_frames == 0:
        out: dict[str, Any] = {
            "n_frames": 0,
            "vehicle_iou": None,
            "vehicle_iou_rings": {r: None for r in RING_NAMES},
            "vehicle_precision": None,
            "vehicle_precision_rings": {r: None for r in RING_NAMES},
            "vehicle_phantoms": None,
            "vehicle_object_recall": None,
            "vehicle_object_recall_rings": {r: None for r in RING_NAMES},
            "map_iou": {c: None for c in MAP_CLASSES},
            "map_miou": None,
            "map_miou_official": None,
            "map_n_nonzero": 0,
            "map_n_defined": 0,
            "not_predicted": [c for c, p in zip(OUTPUT_CHANNELS, s.predicted, strict=True) if not p],
        }
        if s.has_oracle:
            out["oracle"] = None
        return out
    veh_predicted = s.predicted[VEHICLE_CHANNEL]
    veh = [vehicle_iou_from_sums(i, u) if veh_predicted else None for i, u in zip(s.veh_i, s.veh_u, strict=True)]
    prec: list[float | None] = (
        [None] * len(veh) if s.veh_p is None or not veh_predicted
        else [100.0 * float(i) / float(p) if p > 0 else None for i, p in zip(s.veh_i, s.veh_p, strict=True)]
    )
    found: list[float | None] = (
        [None] * len(veh) if s.objects is None or not veh_predicted
        else [100.0 * float(f) / float(o) if o > 0 else None for o, f in zip(s.objects[0], s.objects[1], strict=True)]
    )
    per_class = [
        map_iou_from_sums(tp, fp, fn, s.n_frames) if predicted else None
        for tp, fp, fn, predicted in zip(s.map_tp, s.map_fp, s.map_fn, s.predicted[:_N_MAP], strict=True)
    ]
    out = {
        "n_frames": s.n_frames,
        "vehicle_iou": veh[0],
        "vehicle_iou_rings": dict(zip(RING_NAMES, veh[1:], strict=True)),
        "vehicle_precision": prec[0],
        "vehicle_precision_rings": dict(zip(RING_NAMES, prec[1:], strict=True)),
        "vehicle_phantoms": _phantom_summary(s) if veh_predicted else None,
        "vehicle_object_recall": found[0],
        "vehicle_object_recall_rings": dict(zip(RING_NAMES, found[1:], strict=True)),
        "map_iou": dict(zip(MAP_CLASSES, per_class, strict=True)),
        "map_miou": mean_map_iou(per_class),
        "map_miou_official": mean_map_iou(per_class, official=True),
        "map_n_nonzero": sum(1 for v in per_class if v is not None and v != 0.0),
        "map_n_defined": sum(1 for v in per_class if v is not None),
        "not_predicted": [c for c, p in zip(OUTPUT_CHANNELS, s.predicted, strict=True) if not p],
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
        s.predicted = tuple(bool(v) for v in ~np.isnan(np.asarray(probs, dtype=np.float32)).all(axis=(1, 2)))
        pred_veh = _threshold(p[VEHICLE_CHANNEL], VEHICLE_THRESHOLD, strict=True)
        s.veh_i, s.veh_u, s.veh_p = _vehicle_counts(pred_veh, gt_veh, valid, [None, *self._rings])
        s.phantoms = _phantom_counts(pred_veh, gt_veh, valid, gt_map[_DRIVABLE_INDEX], self._rings)
        s.objects = _object_counts(pred_veh, gt_veh, valid, self._rings)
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

        Top-level keys describe "all" frames: ``vehicle_iou``, ``vehicle_iou_rings``,
        ``vehicle_precision`` / ``vehicle_precision_rings`` (100 * I / predicted cells; None with
        no predicted cell or for counts stored before predicted cells were), ``map_iou``
        (per class), ``map_miou`` (ours: mean over the ``map_n_defined`` defined classes),
        ``map_miou_official`` (mean over non-zero classes), ``map_n_nonzero``, ``not_predicted``
        and, with ``oracle=True``, ``oracle``. The same block is repeated per condition under
        ``conditions``. Undefined figures are None, never 0: a group without frames, a channel
        the model does not predict, a class or ring whose union is empty.
        """
        out = _summary(self._groups["all"])
        out["conditions"] = {c: _summary(self._groups[c]) for c in CONDITIONS}
        for block in out["conditions"].values():  # a condition without frames: the model's channels still hold
            if block["n_frames"] == 0:
                block["not_predicted"] = list(out["not_predicted"])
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
            "map_miou": "mean over the defined classes (map_n_defined of 7; undefined: not predicted, or no true and no predicted cell)",
            "map_miou_official": "mean over defined classes with non-zero IoU",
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
        """Percentile intervals of the headline IoUs by resampling scenes (docs/metrics.md).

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
        rep = replicate_ious(
            weights, np.stack([s.veh_i for s in scenes]), np.stack([s.veh_u for s in scenes]),
            np.stack([s.map_tp for s in scenes]), np.stack([s.map_tp + s.map_fp + s.map_fn for s in scenes]),
            np.asarray([s.n_frames for s in scenes]), self._groups["all"].predicted,
        )  # fmt: skip
        veh, cls, miou, miou_off = rep["vehicle_iou"], rep["map_iou"], rep["map_miou"], rep["map_miou_official"]
        q = [(1.0 - confidence) / 2.0 * 100.0, (1.0 + confidence) / 2.0 * 100.0]

        def ci(x: NDArray[np.float64]) -> tuple[float, float] | None:
            x = x[np.isfinite(x)]
            if x.size == 0:
                return None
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
    predicted = ~np.isnan(np.asarray(probs, dtype=np.float32)).all(axis=(1, 2))  # NaN channel: not predicted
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
    vi, vu, _ = _vehicle_counts(pred_veh, gt_veh, valid, regions)
    out: dict[str, float] = {"vehicle_iou": _frame_ratio(int(vi[0]), int(vu[0]))}
    for k, r in enumerate(RING_NAMES, start=1):
        out[f"vehicle_iou_{r}"] = _frame_ratio(int(vi[k]), int(vu[k]))
    if not predicted[VEHICLE_CHANNEL]:
        out = {k: math.nan for k in out}
    out["vehicle_i"], out["vehicle_u"] = float(vi[0]), float(vu[0])
    if corridor is not None:
        out["corridor_iou"] = _frame_ratio(int(vi[-1]), int(vu[-1]))
        out["corridor_i"], out["corridor_u"] = float(vi[-1]), float(vu[-1])
        out["corridor_fp_cells"] = float(np.count_nonzero(pred_veh & ~gt_veh & valid & corr))
        out["corridor_fn_cells"] = float(np.count_nonzero(~pred_veh & gt_veh & valid & corr))
    tp, fp, fn = _map_counts(_threshold(p[:_N_MAP], MAP_THRESHOLD, strict=False), gt_map)
    per_class = [
        _frame_ratio(int(a), int(a + b + c)) if pred else math.nan
        for a, b, c, pred in zip(tp, fp, fn, predicted[:_N_MAP], strict=True)
    ]
    for c, v in zip(MAP_CLASSES, per_class, strict=True):
        out[f"map_iou_{c}"] = v
    defined = [v for v in per_class if not math.isnan(v)]
    out["map_miou"] = sum(defined) / len(defined) if defined else math.nan
    return out


# --- rows for reports.format -----------------------------------------------------------------------


def iou_rows(result: Mapping[str, Any], *, per_class: bool = True) -> list[dict[str, Any]]:
    """Rows ALL / DAY / RAIN / NIGHT of an :meth:`IoUAccumulator.result`, as the official tables.

    Keys: ``split``, ``frames``, ``vehicle``, one per ring, ``map_miou`` (ours, / 7),
    ``map_miou_official`` and, with ``per_class``, one per map class. Values are percent or None
    (a split without frames); feed them to ``reports.format.Table.from_rows``.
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
