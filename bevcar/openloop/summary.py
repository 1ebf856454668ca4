"""The scores of an open-loop run, rebuilt from its records: per-(model, run) IoU, what was
evaluated, the scene-bootstrap intervals and the robustness figures (relative drop, mRR, mCE).

Why always from the records: they hold raw IoU counts, so a resumed, sharded or merged run ends
with exactly the numbers of one uninterrupted process.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

from bevcar.openloop.config import CLEAN, JOB, EvalArgs, run_provenance
from bevcar.openloop.folder import read_records
from corruptions.registry import ROBOBEV_LEVELS
from metrics.intervals import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, INTERVAL_NOTE, mce_interval, open_loop_intervals, severity_flags
from metrics.iou import IoUAccumulator
from metrics.robustness import mce, mean_relative_drop, mrr, relative_drop

#: How summaries and tables name a corruption preset's benchmark.
PRESET_TITLES = {"robobev": "RoboBEV"}


def evaluated_block(recs: Sequence[dict[str, Any]], data: str) -> dict[str, Any]:
    """Exactly which frames the records cover: per scenario (sim) or scene (nuScenes), the frame
    count, episode seeds and conditions, and the conditions overall."""
    frames: dict[int, dict[str, Any]] = {}
    for r in recs:
        frames.setdefault(int(r["frame_index"]), r)
    group_key = "scenario" if data == "sim" else "scene"
    groups: dict[str, dict[str, Any]] = {}
    for idx in sorted(frames):
        r = frames[idx]
        g = groups.setdefault(str(r.get(group_key, r.get("scene", "?"))), {"frames": 0, "conditions": Counter()})
        g["frames"] += 1
        g["conditions"][r.get("condition", "day")] += 1
        if "episode_seed" in r:
            g.setdefault("episode_seeds", set()).add(int(r["episode_seed"]))
    out_groups = {
        name: {**g, "conditions": dict(g["conditions"]), **({"episode_seeds": sorted(g["episode_seeds"])} if "episode_seeds" in g else {})}
        for name, g in groups.items()
    }  # fmt: skip
    conditions = Counter(str(r.get("condition", "day")) for r in frames.values())
    return {
        "frames": len(frames),
        "conditions": dict(conditions),
        ("scenarios" if data == "sim" else "scenes"): out_groups,
        "frame_ids": [frames[i].get("frame_id") for i in sorted(frames)],
    }


def summarise(args: EvalArgs) -> dict[str, Any]:
    """Merge all records into per-(model, run) results and robustness figures."""
    recs = read_records(args.out)
    groups: dict[tuple[str, str], dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in recs:
        groups[(r["model"], r["run"])][r["frame_index"]] = r
    results: dict[str, dict[str, Any]] = {}
    complete = True
    for m in args.names:
        results[m] = {}
        for run in args.runs:
            recs_mr = groups.get((m, run.key), {})
            if len(recs_mr) < args.frames:
                complete = False
            acc = None
            for idx in sorted(recs_mr):
                part = IoUAccumulator.from_result({"sums": recs_mr[idx]["sums"]})
                acc = part if acc is None else acc.merge(part)
            if acc is not None:
                res = acc.result()
                res.pop("sums", None)
                res["n_frames"] = acc.n_frames
                results[m][run.key] = res
    summary: dict[str, Any] = {
        "job": JOB, "args": args.identity(), "weights": run_provenance(args),
        "evaluated": evaluated_block(recs, args.data), "complete": complete, "results": results,
    }  # fmt: skip
    summary["robustness"] = {m: robustness_block(results[m], args) for m in args.names}
    add_intervals(summary, groups, args)
    if args.preset:
        summary["preset"] = {
            "name": args.preset, "benchmark": PRESET_TITLES.get(args.preset, args.preset),
            "levels": list(ROBOBEV_LEVELS), "runs": {r.label: r.key for r in args.runs if r.label},
        }  # fmt: skip
    return summary


def add_intervals(summary: dict[str, Any], groups: Mapping[tuple[str, str], Mapping[int, dict[str, Any]]], args: EvalArgs) -> None:
    """Scene-bootstrap intervals (metrics.intervals) into each result (``intervals``) and the mRR
    figures (``mRR_ci``); the printed drops get their paired intervals."""
    corruption_of = {r.key: (r.corruption, r.severity) for r in args.runs if r.corruption != CLEAN}
    for m in args.names:
        frames = {
            r.key: [(str(rec.get("scene", "scene")), rec["sums"]["all"]) for _, rec in sorted(groups.get((m, r.key), {}).items())]
            for r in args.runs
        }  # fmt: skip
        per_run, mrr_ci = open_loop_intervals(frames, CLEAN, corruption_of)
        triples = {
            key: [(str(rec.get("scene", "scene")), str(rec.get("frame_id", i)), rec["sums"]["all"]) for i, rec in sorted(g.items())]
            for key, g in ((r.key, groups.get((m, r.key), {})) for r in args.runs)
        }  # fmt: skip
        summary.setdefault("sanity", {})[m] = severity_flags(triples, corruption_of)
        for key, block in per_run.items():
            if key in summary["results"][m]:
                summary["results"][m][key]["intervals"] = block
        for metric, ci in mrr_ci.items():
            if metric in summary["robustness"].get(m, {}):
                summary["robustness"][m][metric]["mRR_ci"] = ci
        base_frames = _baseline_frames(args)
        if base_frames:
            for metric, ci in mce_interval(frames, base_frames, corruption_of).items():
                if "mCE" in summary["robustness"].get(m, {}).get(metric, {}):
                    summary["robustness"][m][metric]["mCE_ci"] = ci
    summary["intervals"] = INTERVAL_NOTE.format(n=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED)


def _baseline_frames(args: EvalArgs) -> dict[str, list[tuple[str, dict[str, Any]]]]:
    """(scene, counts) per frame of the --baseline run's first model, by run key, from the
    records beside its summary.json; empty without them (the mCE then has no interval)."""
    if args.baseline is None:
        return {}
    model = next(iter(json.loads(args.baseline.read_text())["results"]))  # as load_baseline takes it
    recs = read_records(args.baseline.parent)
    by_run: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in recs:
        if str(r["model"]) == model:
            by_run[str(r["run"])][int(r["frame_index"])] = r
    return {key: [(str(r.get("scene", "scene")), r["sums"]["all"]) for _, r in sorted(g.items())] for key, g in by_run.items()}


def _run_scores(res: dict[str, Any], args: EvalArgs, metric: str) -> dict[str, dict[int, float]]:
    """{corruption: {severity: score}} of this run's corruption runs that have results."""
    scores: dict[str, dict[int, float]] = {}
    for r in args.runs:
        if r.corruption != CLEAN and r.key in res and res[r.key].get(metric) is not None:
            scores.setdefault(r.corruption, {})[r.severity] = res[r.key][metric]
    return scores


def robustness_block(res: dict[str, Any], args: EvalArgs) -> dict[str, Any]:
    """Relative drop, RR / mRR (and mCE against --baseline) for vehicle IoU and map mIoU."""
    if CLEAN not in res:
        return {}
    out: dict[str, Any] = {}
    for metric in ("vehicle_iou", "map_miou"):
        scores = _run_scores(res, args, metric)
        clean = res[CLEAN][metric]
        if not scores or not clean:
            continue
        block: dict[str, Any] = {
            "clean": clean,
            "relative_drop": relative_drop(scores, clean),
            "mean_relative_drop": mean_relative_drop(scores, clean),
            "mRR": mrr(scores, clean),
        }
        if args.baseline_results is not None:
            bres = args.baseline_results  # every key was checked by load_baseline
            bscores = {c: {s: bres[f"{c}@{s}"][metric] for s in v} for c, v in scores.items()}
            block["mCE"] = mce(scores, bscores)
        out[metric] = block
    return out

