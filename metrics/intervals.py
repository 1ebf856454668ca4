"""95 % intervals of open-loop IoU figures: a bootstrap over scenes, paired across runs.

Why scenes, not frames: frames of one scene (a simulated episode, a nuScenes scene) share the
road, the traffic and the light, so they are not independent; resampling frames would make the
intervals too narrow. Each replicate draws the evaluated scenes with replacement and recomputes
the *dataset-level* IoU (summed intersections over summed unions, the official rule) from the
drawn scenes' counts, so an interval is about exactly the figure the table prints.

Why paired: a corrupted run is the clean run's frames under a corruption. Drawing the same
scenes for both (one set of indices per model, shared by all its runs) gives the interval of the
*drop* on the same frames, far narrower than two independent intervals would suggest.

numpy only; seeded (``seed``), so the same records give the same intervals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcontract import MAP_CLASSES, OUTPUT_CHANNELS
from metrics.iou import replicate_ious
from metrics.robustness import mce, mrr

_N_MAP = len(MAP_CLASSES)

BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
#: What the intervals are, for captions and summary.json.
INTERVAL_NOTE = (
    "95 % percentile bootstrap over scenes ({n} resamples, seed {seed}): each replicate redraws the "
    "evaluated scenes with replacement and recomputes the dataset-level IoU; drops are paired (the "
    "same scenes for the clean and the corrupted run)"
)


@dataclass(frozen=True)
class SceneCounts:
    """Per-scene summed counts of one (model, run): arrays over S scenes (same order in every run).

    Attributes:
        veh_i, veh_u: (S,) vehicle intersections and unions (all rings).
        map_tp, map_fp, map_fn: (S, 7) map counts per class (MAP_CLASSES order).
        n_frames: (S,) frames per scene (the map rule's per-sample epsilon).
        predicted: per OUTPUT_CHANNELS entry, whether the model predicts it.
    """

    veh_i: NDArray[np.float64]
    veh_u: NDArray[np.float64]
    map_tp: NDArray[np.float64]
    map_fp: NDArray[np.float64]
    map_fn: NDArray[np.float64]
    n_frames: NDArray[np.float64]
    predicted: tuple[bool, ...]


def scene_counts(frames: Sequence[tuple[str, Mapping[str, Any]]], scenes: Sequence[str]) -> SceneCounts:
    """Sum per-frame ``sums["all"]`` blocks (``(scene, block)`` pairs) into the given scene order."""
    missing = {c for _, block in frames for c in block.get("not_predicted", [])}
    predicted = [c not in missing for c in OUTPUT_CHANNELS]
    pos = {s: k for k, s in enumerate(scenes)}
    n = len(scenes)
    veh_i, veh_u, n_frames = np.zeros(n), np.zeros(n), np.zeros(n)
    tp, fp, fn = (np.zeros((n, _N_MAP)) for _ in range(3))
    for scene, block in frames:
        k = pos[scene]
        veh_i[k] += float(block["vehicle_intersections"][0])
        veh_u[k] += float(block["vehicle_unions"][0])
        tp[k] += np.asarray(block["map_tp"], np.float64)
        fp[k] += np.asarray(block["map_fp"], np.float64)
        fn[k] += np.asarray(block["map_fn"], np.float64)
        n_frames[k] += float(block.get("n_frames", 1))
    return SceneCounts(veh_i, veh_u, tp, fp, fn, n_frames, tuple(bool(p) for p in predicted))


def resample_indices(n_scenes: int, n_boot: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> NDArray[np.int64]:
    """(n_boot, n_scenes) scene indices drawn with replacement (share them to pair runs)."""
    rng = np.random.default_rng(seed)
    return rng.integers(n_scenes, size=(n_boot, n_scenes))


def replicates(c: SceneCounts, idx: NDArray[np.int64]) -> dict[str, NDArray[np.float64]]:
    """Per replicate (rows of ``idx``): ``vehicle_iou`` (B,), ``map_iou`` (B, 7) and ``map_miou``
    (metrics.iou.replicate_ious, the rule IoUAccumulator.scene_bootstrap uses); NaN where a
    figure is undefined in a replicate (empty union, channel not predicted)."""
    n = len(c.n_frames)
    weights = np.stack([np.bincount(row, minlength=n) for row in idx]).astype(np.float64)
    rep = replicate_ious(
        weights, c.veh_i[:, None], c.veh_u[:, None], c.map_tp, c.map_tp + c.map_fp + c.map_fn, c.n_frames, c.predicted
    )
    return {"vehicle_iou": rep["vehicle_iou"][:, 0], "map_iou": rep["map_iou"], "map_miou": rep["map_miou"]}


def percentile_ci(values: NDArray[np.float64]) -> list[float] | None:
    """[2.5, 97.5] percentiles of the finite replicates; None if under half of them are finite
    (the figure is undefined in too many resamples to bound)."""
    v = values[np.isfinite(values)]
    if len(v) < max(2, len(values) // 2):
        return None
    return [float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5))]


def open_loop_intervals(
    frames_by_run: Mapping[str, Sequence[tuple[str, Mapping[str, Any]]]],
    clean_key: str,
    corruption_of: Mapping[str, tuple[str, int]],
    n_boot: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[dict[str, dict[str, Any]], dict[str, list[float] | None]]:
    """Intervals of one model's runs: per run ``vehicle_iou`` / ``map_miou`` / ``map_iou[class]``
    CIs and, for corrupted runs, the paired ``drop`` (clean minus corrupted) CIs; and the mRR CI
    per metric. ``frames_by_run``: run key -> (scene, ``sums["all"]``) per frame;
    ``corruption_of``: corrupted run key -> (corruption, severity). Empty when the clean run has
    fewer than 2 scenes (no spread to resample) or a run covers other scenes than the clean one."""
    clean = frames_by_run.get(clean_key, ())
    scenes = sorted({s for s, _ in clean})
    if len(scenes) < 2:
        return {}, {}
    idx = resample_indices(len(scenes), n_boot, seed)
    reps = {
        key: replicates(scene_counts(frames, scenes), idx)  # counted twice (cheap): once here, once below
        for key, frames in frames_by_run.items()
        if frames and {s for s, _ in frames} == set(scenes)
    }
    if clean_key not in reps:
        return {}, {}
    counts = {key: scene_counts(frames, scenes) for key, frames in frames_by_run.items() if key in reps}
    out: dict[str, dict[str, Any]] = {}
    for key, rp in reps.items():
        c = counts[key]
        # a figure whose union comes from one scene only has no spread to resample: n/a, not [x, x]
        veh_scenes = int((c.veh_u > 0).sum())
        cls_scenes = ((c.map_tp + c.map_fp + c.map_fn) > 0).sum(axis=0)
        block: dict[str, Any] = {
            "vehicle_iou": percentile_ci(rp["vehicle_iou"]) if veh_scenes >= 2 else None,
            "map_miou": percentile_ci(rp["map_miou"]),
            "map_iou": {
                cls: percentile_ci(rp["map_iou"][:, j]) if cls_scenes[j] >= 2 else None for j, cls in enumerate(MAP_CLASSES)
            },
            "n_scenes": len(scenes),
            "n_scenes_with_vehicles": veh_scenes,
        }
        if key != clean_key:
            # the vehicle drop is bounded only where the clean figure is (>= 2 scenes with vehicles)
            clean_veh_scenes = int((counts[clean_key].veh_u > 0).sum())
            block["drop"] = {
                m: percentile_ci(reps[clean_key][m] - rp[m]) if m != "vehicle_iou" or clean_veh_scenes >= 2 else None
                for m in ("vehicle_iou", "map_miou")
            }
        out[key] = block
    mrr_ci: dict[str, list[float] | None] = {}
    for metric in ("vehicle_iou", "map_miou"):
        keys = [k for k in corruption_of if k in reps]
        if not keys:
            continue
        values = np.full(n_boot, np.nan)
        for b in range(n_boot):
            clean_b = float(reps[clean_key][metric][b])
            scores = _scores_at(reps, keys, corruption_of, metric, b)
            if scores and np.isfinite(clean_b) and clean_b > 0:
                values[b] = mrr(scores, clean_b)
        mrr_ci[metric] = percentile_ci(values)
    return out, mrr_ci


def _scores_at(reps: Mapping[str, Mapping[str, NDArray[np.float64]]], keys: Sequence[str], corruption_of: Mapping[str, tuple[str, int]], metric: str, b: int) -> dict[str, dict[int, float]]:
    """Replicate ``b``'s scores {corruption: {severity: value}} of the runs ``keys`` (NaN left out)."""
    scores: dict[str, dict[int, float]] = {}
    for k in keys:
        v = float(reps[k][metric][b])
        if np.isfinite(v):
            c, sev = corruption_of[k]
            scores.setdefault(c, {})[sev] = v
    return scores


def mce_interval(
    frames_by_run: Mapping[str, Sequence[tuple[str, Mapping[str, Any]]]],
    baseline_frames_by_run: Mapping[str, Sequence[tuple[str, Mapping[str, Any]]]],
    corruption_of: Mapping[str, tuple[str, int]],
    n_boot: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, list[float] | None]:
    """95 % CI of the mCE against a baseline, per metric (``vehicle_iou``, ``map_miou``).

    Paired like the drops: each replicate draws one set of scenes for the model and the baseline
    (the same frames, so the baseline's runs must cover exactly the model's scenes) and
    recomputes both models' IoUs and the mCE from them. ``{}`` when the runs share fewer than
    2 scenes or the baseline misses a corrupted run (the mCE is then not this one)."""
    keys = sorted(corruption_of)
    scene_sets = [{s for s, _ in frames_by_run.get(k, ())} for k in keys] + [{s for s, _ in baseline_frames_by_run.get(k, ())} for k in keys]
    if not keys or any(ss != scene_sets[0] for ss in scene_sets) or len(scene_sets[0]) < 2:
        return {}
    scenes = sorted(scene_sets[0])
    idx = resample_indices(len(scenes), n_boot, seed)
    mine = {k: replicates(scene_counts(frames_by_run[k], scenes), idx) for k in keys}
    base = {k: replicates(scene_counts(baseline_frames_by_run[k], scenes), idx) for k in keys}
    out: dict[str, list[float] | None] = {}
    for metric in ("vehicle_iou", "map_miou"):
        values = np.full(n_boot, np.nan)
        for b in range(n_boot):
            m, bl = _scores_at(mine, keys, corruption_of, metric, b), _scores_at(base, keys, corruption_of, metric, b)
            if m and m.keys() == bl.keys() and all(m[c].keys() == bl[c].keys() for c in m) and all(v < 100.0 for c in bl for v in bl[c].values()):
                values[b] = mce(m, bl)
        out[metric] = percentile_ci(values)
    return out


def drop_text(point: float | None, ci: list[float] | None) -> str | None:
    """``"9.2 [6.1, 12.0]"``: a drop in IoU points with its paired interval (None if undefined)."""
    if point is None:
        return None
    return f"{_one_decimal(point)}" + ("" if ci is None else f" {ci_text(ci)}")


def _one_decimal(v: float) -> str:
    """One decimal without a sign on zero (-0.04 prints 0.0, as the tables print it)."""
    r = round(float(v), 1)
    return f"{0.0 if r == 0 else r:.1f}"


def ci_text(ci: list[float] | None) -> str | None:
    """``"[lo, hi]"`` with one decimal, or None (shown as n/a)."""
    return None if ci is None else f"[{_one_decimal(ci[0])}, {_one_decimal(ci[1])}]"


#: Figures checked for a wrong-way move with severity (plus every map class).
FLAG_METRICS = ("vehicle_iou", "map_miou")


def _frame_iou(block: Mapping[str, Any], metric: str) -> float:
    """One frame's IoU of ``metric`` (``vehicle_iou``, ``map_miou`` or a class name); NaN if undefined."""
    if metric == "vehicle_iou":
        u = float(block["vehicle_unions"][0])
        return 100.0 * float(block["vehicle_intersections"][0]) / u if u > 0 else float("nan")
    tp, fp, fn = (np.asarray(block[k], np.float64) for k in ("map_tp", "map_fp", "map_fn"))
    with np.errstate(invalid="ignore", divide="ignore"):
        cls = np.where(tp + fp + fn > 0, 100.0 * tp / (tp + fp + fn), np.nan)
    if metric == "map_miou":
        return float(np.nanmean(cls)) if np.isfinite(cls).any() else float("nan")
    return float(cls[MAP_CLASSES.index(metric)])


def severity_flags(
    frames_by_run: Mapping[str, Sequence[tuple[str, str, Mapping[str, Any]]]],
    corruption_of: Mapping[str, tuple[str, int]],
    n_boot: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    top_frames: int = 3,
) -> list[dict[str, Any]]:
    """Figures that *rise* from one severity of a corruption to the next beyond their paired
    interval (the 95 % CI of the rise excludes 0), with the frames that rise most.

    Why: a corruption that gets harder should not make a figure better; when one does, it is
    either a real effect worth a sentence or an artefact of a few frames (a class that the
    corruption makes the model stop predicting everywhere, so its false positives vanish).
    ``frames_by_run``: run key -> (scene, frame_id, ``sums["all"]``) per frame.
    """
    by_corruption: dict[str, list[tuple[int, str]]] = {}
    for key, (name, sev) in corruption_of.items():
        if frames_by_run.get(key):
            by_corruption.setdefault(name, []).append((sev, key))
    flags: list[dict[str, Any]] = []
    for name, runs in sorted(by_corruption.items()):
        runs.sort()
        scenes = sorted({s for s, _, _ in frames_by_run[runs[0][1]]})
        if len(scenes) < 2:
            continue
        idx = resample_indices(len(scenes), n_boot, seed)
        reps = {k: replicates(scene_counts([(s, b) for s, _, b in frames_by_run[k]], scenes), idx) for _, k in runs}
        for (s_lo, k_lo), (s_hi, k_hi) in zip(runs, runs[1:]):
            for metric in (*FLAG_METRICS, *MAP_CLASSES):
                if metric in FLAG_METRICS:
                    lo_rep, hi_rep = reps[k_lo][metric], reps[k_hi][metric]
                else:
                    j = MAP_CLASSES.index(metric)
                    lo_rep, hi_rep = reps[k_lo]["map_iou"][:, j], reps[k_hi]["map_iou"][:, j]
                ci = percentile_ci(hi_rep - lo_rep)
                if ci is None or ci[0] <= 0.0:
                    continue
                before = {fid: _frame_iou(b, metric) for _, fid, b in frames_by_run[k_lo]}
                rises = sorted(
                    ((_frame_iou(b, metric) - before.get(fid, np.nan), fid) for _, fid, b in frames_by_run[k_hi]),
                    key=lambda t: -t[0] if np.isfinite(t[0]) else np.inf,
                )
                flags.append({
                    "corruption": name, "metric": metric, "from": f"{name}@{s_lo}", "to": f"{name}@{s_hi}",
                    "rise_ci": ci,
                    "frames": [{"frame_id": fid, "rise": float(d)} for d, fid in rises[:top_frames] if np.isfinite(d) and d > 0],
                })  # fmt: skip
    return flags


def flag_text(model: str, f: Mapping[str, Any]) -> str:
    """One line naming a wrong-way figure, its paired interval and the frames behind it."""
    frames = ", ".join(f"{x['frame_id']} (+{x['rise']:.1f})" for x in f["frames"]) or "no single frame"
    return (
        f"{model} {f['metric']} rises from {f['from']} to {f['to']} by {ci_text(f['rise_ci'])} points "
        f"(95 % paired interval); most from frames {frames}"
    )
