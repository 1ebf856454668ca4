"""Regenerate docs/results.md and its figures (docs/results/*.png) from seeded runs.

Run from the repository root:

    .venv/bin/python docs/make_results.py            # runs what is missing, then writes the page
    .venv/bin/python docs/make_results.py --page-only # only rebuild page and figures from runs/results

What it runs (the same as typing these; a study that finished in ``runs/results`` is skipped, a
killed one continues with ``--resume``). The two studies run side by side, one process each (both
cores busy), with their output in ``runs/results/study-MODEL.log``:

    python -m bevcar.study --model tiny             --corruption night --severity 1,3,5 --frames 24 \
        --seeds 8 --scenarios highway,stopped_vehicle,cut_in --out runs/results/study-tiny
    python -m bevcar.study --model tiny-camera-only --corruption night --severity 1,3,5 --frames 24 \
        --seeds 8 --scenarios highway,stopped_vehicle,cut_in --out runs/results/study-tiny-camera-only
    python -m reports build runs/results/study-*/open_loop runs/results/study-*/closed_loop \
        --out runs/results/report --no-qualitative

Why side by side: each study is a single process (one core), so two of them keep both cores busy
without a Ray cluster.

Each study evaluates the shipped weights open loop (clean and night at severities 1, 3, 5 on 24
simulator frames of urban_grid, highway and unprotected_turn), fits one measured surrogate profile
per run, and drives 8 seeds x 3 scenarios per cell through those profiles. Everything is seeded
(frames, corruptions, episodes, bootstrap intervals), so a rerun gives the same numbers. The page
and the three figures are then written from the runs' summary.json files: nothing on the page is
typed by hand except the explanations around the numbers.

What ``--frames`` and ``--scenarios`` leave open (keyframes per episode, rendered conditions)
follows the robustness job's defaults at the time of the run; the page states what was evaluated
(from the runs' ``summary.json``), so a rerun after those defaults change shows the new frames.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from metrics.stats import rank_correlation  # noqa: E402
from sim.closedloop.surrogate import PAPER_TARGETS  # noqa: E402

RUNS = ROOT / "runs" / "results"
PAGE = ROOT / "docs" / "results.md"
FIGS = ROOT / "docs" / "results"
MODELS = ("tiny", "tiny-camera-only")
LABEL = {"tiny": "camera + radar (tiny)", "tiny-camera-only": "camera only (tiny-camera-only)"}
SEVERITIES = (1, 3, 5)
RUN_KEYS = ("clean",) + tuple(f"night@{s}" for s in SEVERITIES)
STUDY_ARGS = ["--corruption", "night", "--severity", "1,3,5", "--frames", "24", "--seeds", "8",
              "--scenarios", "highway,stopped_vehicle,cut_in"]  # fmt: skip
TIMING = RUNS / "make_results.json"
PNG_META: dict[str, Any] = {"Software": None}
RINGS = ("0-20m", "20-35m", "35-50m")


def study_dir(model: str) -> Path:
    return RUNS / f"study-{model}"


def run(cmd: list[str]) -> None:
    print("$ " + " ".join(["python", *cmd[1:]]), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)


def run_studies() -> None:
    """Run the missing studies side by side, then the combined report; record the wall time."""
    t0, procs = time.perf_counter(), {}
    RUNS.mkdir(parents=True, exist_ok=True)
    for model in MODELS:
        out = study_dir(model)
        done = out / "study.json"
        if done.is_file() and json.loads(done.read_text()).get("complete"):
            print(f"[make_results] {model}: study finished earlier; skipped", flush=True)
            continue
        resume = ["--resume"] if done.is_file() else []
        cmd = [sys.executable, "-m", "bevcar.study", "--model", model, *STUDY_ARGS, "--out", str(out), *resume]
        log = RUNS / f"study-{model}.log"
        print("$ " + " ".join(["python", *cmd[1:]]) + f"  > {log.relative_to(ROOT)}", flush=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}  # one core each: the two studies share the machine's two
        procs[model] = subprocess.Popen(cmd, cwd=ROOT, stdout=log.open("ab"), stderr=subprocess.STDOUT, env=env)
    failed = [m for m, proc in procs.items() if proc.wait() != 0]
    if failed:
        raise SystemExit(f"make_results: the study of {', '.join(failed)} failed; see runs/results/study-MODEL.log, then rerun")
    dirs = [str(study_dir(m) / s) for s in ("open_loop", "closed_loop") for m in MODELS]
    run([sys.executable, "-m", "reports", "build", *dirs, "--out", str(RUNS / "report"), "--no-qualitative"])
    if procs:
        TIMING.write_text(json.dumps({"wall_s": round(time.perf_counter() - t0, 1), "studies_run": sorted(procs)}, indent=1))


def study_walls() -> dict[str, float]:
    """Per study, the sum of its stages' wall times (stages finished by earlier invocations included)."""
    out = {}
    for model in MODELS:
        stages = json.loads((study_dir(model) / "study.json").read_text())["stages"]
        out[model] = sum(float(s["wall_s"]) for s in stages.values())
        out[f"{model}:closed_loop"] = float(stages["closed_loop"]["wall_s"])
    return out


# ----------------------------------------------------------------------------------------- data


def load() -> dict[str, Any]:
    data: dict[str, Any] = {"open": {}, "closed": {}, "study": {}}
    for model in MODELS:
        d = study_dir(model)
        data["study"][model] = json.loads((d / "study.json").read_text())
        summ = json.loads((d / "open_loop" / "summary.json").read_text())
        data["open"][model] = summ["results"][model]
        data.setdefault("evaluated", summ.get("evaluated"))
        data.setdefault("weights", {})[model] = summ.get("weights")
        for row in json.loads((d / "closed_loop" / "summary.json").read_text()):
            key = "oracle" if row["perception"] == "oracle" else (model, row["cell"].removeprefix(f"{model}-"))
            data["closed"][key] = row
    return data


def fmt(v: Any, d: int = 1) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{d}f}"


def ci(v: Any, c: Any, d: int = 1) -> str:
    if v is None:
        return "n/a"
    if not c or any(x is None for x in c):
        return fmt(v, d)
    return f"{fmt(v, d)} [{fmt(c[0], d)}, {fmt(c[1], d)}]"


def open_iv(res: dict[str, Any], metric: str) -> Any:
    return (res.get("intervals") or {}).get(metric)


# -------------------------------------------------------------------------------------- figures


def _save(fig: Any, name: str) -> str:
    FIGS.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGS / name, dpi=80, metadata=PNG_META)
    plt.close(fig)
    return f"results/{name}"


def _line(ax: Any, xs: list[int], ys: list[Any], cis: list[Any], model: str) -> None:
    y = np.array([np.nan if v is None else v for v in ys], float)
    lo = np.array([0.0 if (c is None or c[0] is None or v is None) else max(0.0, v - c[0]) for v, c in zip(ys, cis, strict=True)])
    hi = np.array([0.0 if (c is None or c[1] is None or v is None) else max(0.0, c[1] - v) for v, c in zip(ys, cis, strict=True)])
    style = {"linestyle": "--", "marker": "s"} if "camera-only" in model else {"linestyle": "-", "marker": "o"}
    ax.errorbar(xs, y, yerr=[lo, hi], capsize=3, label=LABEL[model], **style)


def fig_dose_response(data: dict[str, Any]) -> str:
    xs = [0, *SEVERITIES]
    panels = [("vehicle IoU (%), open loop", "vehicle_iou"), ("map mIoU (%), open loop", "map_miou"),
              ("driving score, closed loop", "driving_score")]  # fmt: skip
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    for ax, (title, key) in zip(axes, panels, strict=True):
        for model in MODELS:
            if key == "driving_score":
                rows = [data["closed"][(model, k)] for k in RUN_KEYS]
                ys, cis = [r["driving_score"] for r in rows], [r.get("driving_score_ci") for r in rows]
            else:
                res = [data["open"][model][k] for k in RUN_KEYS]
                ys, cis = [r.get(key) for r in res], [open_iv(r, key) for r in res]
            _line(ax, xs, ys, cis, model)
        ax.set_title(title, fontsize=10)
        ax.set_xticks(xs)
        ax.set_xlabel("night severity (0 = clean)")
        ax.set_ylim(bottom=0, top=105 if key == "driving_score" else None)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return _save(fig, "dose_response.png")


def fig_fusion_at_night(data: dict[str, Any]) -> str:
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    width = 0.38
    groups = [("clean", "clean"), ("night@3", "night@3"), ("night@5", "night@5")]
    # vehicle IoU per ring, clean vs night@3
    ax = axes[0]
    labels = [f"{g} {r}" for g, _ in groups[:2] for r in RINGS]
    for i, model in enumerate(MODELS):
        vals = [data["open"][model][k]["vehicle_iou_rings"].get(r) for _, k in groups[:2] for r in RINGS]
        ax.bar(np.arange(len(labels)) + (i - 0.5) * width, [0 if v is None else v for v in vals], width,
               label=LABEL[model], hatch="//" if "camera-only" in model else None)  # fmt: skip
    ax.set_xticks(np.arange(len(labels)), labels, rotation=35, ha="right", fontsize=8)
    ax.set_title("vehicle IoU (%) by distance ring, open loop", fontsize=10)
    ax.legend(fontsize=8)
    for ax, key, title in ((axes[1], "collisions_per_1000km", "collisions / 1000 km, closed loop"),
                           (axes[2], "missed_per_km", "missed obstacles / km, closed loop")):  # fmt: skip
        for i, model in enumerate(MODELS):
            rows = [data["closed"][(model, k)] for _, k in groups]
            vals = [r[key] for r in rows]
            err = [[max(0.0, v - (r.get(f"{key}_ci") or [v, v])[0]) for v, r in zip(vals, rows, strict=True)],
                   [max(0.0, (r.get(f"{key}_ci") or [v, v])[1] - v) for v, r in zip(vals, rows, strict=True)]]  # fmt: skip
            ax.bar(np.arange(len(groups)) + (i - 0.5) * width, vals, width, yerr=err, capsize=3, label=LABEL[model],
                   hatch="//" if "camera-only" in model else None)  # fmt: skip
        ax.set_xticks(np.arange(len(groups)), [g for g, _ in groups])
        ax.set_title(title, fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, "fusion_at_night.png")


def cell_points(data: dict[str, Any]) -> list[dict[str, Any]]:
    pts = []
    for model in MODELS:
        for k in RUN_KEYS:
            o, c = data["open"][model][k], data["closed"][(model, k)]
            pts.append({"model": model, "run": k, "vehicle_iou": o.get("vehicle_iou"), "veh_far": o["vehicle_iou_rings"].get("35-50m"),
                        "map_miou": o.get("map_miou"), "driving_score": c["driving_score"],
                        "collisions_per_1000km": c["collisions_per_1000km"], "missed_per_km": c["missed_per_km"],
                        "phantom_per_km": c["phantom_per_km"], "success": c["success"]})  # fmt: skip
    return pts


OPEN_KEYS = (("vehicle_iou", "vehicle IoU"), ("veh_far", "vehicle IoU 35-50 m"), ("map_miou", "map mIoU"))
DRIVE_KEYS = (("driving_score", "driving score"), ("collisions_per_1000km", "collisions / 1000 km"),
              ("missed_per_km", "missed obstacles / km"), ("phantom_per_km", "phantom braking / km"))  # fmt: skip


def correlations(pts: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for xk, xl in OPEN_KEYS:
        for yk, yl in DRIVE_KEYS:
            pairs = [(p[xk], p[yk]) for p in pts if p[xk] is not None and p[yk] is not None]
            c = rank_correlation([a for a, _ in pairs], [b for _, b in pairs], "spearman")
            out.append({"x": xl, "y": yl, "xk": xk, "yk": yk, "n": c.n, "rho": c.rho, "ci": (c.low, c.high), "p": c.p})
    return out


def fig_correlation(pts: list[dict[str, Any]], corr: list[dict[str, Any]]) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, yk in zip(axes, ("driving_score", "collisions_per_1000km"), strict=True):
        for model in MODELS:
            sel = [p for p in pts if p["model"] == model]
            ax.scatter([p["vehicle_iou"] for p in sel], [p[yk] for p in sel], marker="s" if "camera-only" in model else "o", label=LABEL[model])
            for p in sel:
                sev = "0" if p["run"] == "clean" else p["run"].rpartition("@")[2]
                ax.annotate(sev, (p["vehicle_iou"], p[yk]), fontsize=8, xytext=(4, 3), textcoords="offset points")
        c = next(r for r in corr if r["xk"] == "vehicle_iou" and r["yk"] == yk)
        ax.set_title(f"{c['y']} vs open-loop vehicle IoU\nSpearman rho = {fmt(c['rho'], 2)} over {c['n']} cells", fontsize=10)
        ax.set_xlabel("open-loop vehicle IoU (%)\nlabels: night severity (0 = clean)")
        ax.set_ylabel(c["y"])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _save(fig, "open_vs_closed.png")


# ----------------------------------------------------------------------------------------- page


def page(data: dict[str, Any], figs: dict[str, str], corr: list[dict[str, Any]], pts: list[dict[str, Any]], walls: dict[str, float]) -> str:
    op, cl = data["open"], data["closed"]
    cfg = data["study"]["tiny"]["config"]
    ev = data.get("evaluated") or {}
    L: list[str] = []
    a = L.append
    a("# Results: the shipped `tiny` models under night, open loop and closed loop")
    a("")
    a("<!-- Written by docs/make_results.py from the runs it makes; edit the script, not this page. -->")
    a("")
    a("Every number and figure on this page comes from `python docs/make_results.py` (the commands it runs are")
    a("in its docstring), which evaluates the two CPU models shipped in `bevcar/weights/`: `tiny` (camera +")
    a("radar) and its camera-only counterpart `tiny-camera-only`, both trained on simulator data")
    a("([model card](../bevcar/weights/MODEL_CARD.md)). They are small CPU configurations, not the paper's")
    pb, pc = PAPER_TARGETS["paper:bevcar"], PAPER_TARGETS["paper:camera-only"]
    a("networks, so the values are far below the BEVCar paper's nuScenes figures (vehicle IoU")
    a(f"{pb['overall_vehicle']}, {pb['cond']['night'][0]} at night; camera only {pc['overall_vehicle']}, {pc['cond']['night'][0]} at night;")
    a("[FAQ](faq.md#why-are-the-numbers-so-far-from-the-papers)). The comparisons between the two models and")
    a("across severities, on the same frames and episodes, are what these runs are for.")
    a("")
    a("Settings, per model (`python -m bevcar.study`):")
    a("")
    sc = ev.get("scenarios") or {}
    where = "; ".join(f"{s} {v['frames']} from {len(v.get('episode_seeds', []))} episodes" for s, v in sc.items())
    conds = ", ".join(f"{c} {n}" for c, n in (ev.get("conditions") or {}).items())
    a(f"* **open loop**: {ev.get('frames', cfg['frames'])} simulator frames ({where}; rendered conditions: {conds}), clean and")
    a(f"  `night` at severities {', '.join(map(str, cfg['severities']))}; dataset-level IoU with 95 % scene-bootstrap intervals")
    a("  ([metrics](metrics.md#iou-the-official-rules));")
    a(f"* **closed loop**: the planner driving {', '.join(cfg['scenarios'])} x {cfg['seeds']} seeds")
    a(f"  ({len(cfg['scenarios']) * cfg['seeds']} episodes per cell) through the measured surrogate profile fitted to each")
    a("  open-loop run ([what the surrogate is](faq.md#what-is-the-surrogate)); DS with a 95 % bootstrap interval,")
    a("  event rates with exact Poisson intervals ([metrics](metrics.md#aggregation-and-intervals)).")
    a("")
    whole = f", {walls['all'] / 60:.0f} min for the whole script" if walls.get("all") else ""
    a(f"On a shared 2-core CPU machine the two studies ran side by side, one core each: {walls['tiny'] / 60:.0f} min (`tiny`)")
    a(f"and {walls['tiny-camera-only'] / 60:.0f} min (`tiny-camera-only`) of wall time{whole};")
    a(f"the closed loop took {walls['tiny:closed_loop'] / 60:.0f} and {walls['tiny-camera-only:closed_loop'] / 60:.0f} min of it. The full")
    a("tables and the report are in `runs/results/` after a run (`runs/results/report/index.html`, and each")
    a("study's `report/study.html`).")
    a("")
    # ---- dose-response
    a("## Dose-response: IoU against night severity")
    a("")
    a(f"![IoU and driving score against night severity]({figs['dose']})")
    a("")
    a("| model | run | vehicle IoU [95 % CI] | 0-20 m | 20-35 m | 35-50 m | drivable | map mIoU [95 % CI] | map classes |")
    a("|---|---|---|---|---|---|---|---|---|")
    for model in MODELS:
        for k in RUN_KEYS:
            r = op[model][k]
            rings = r["vehicle_iou_rings"]
            a(f"| {model} | {k} | {ci(r.get('vehicle_iou'), open_iv(r, 'vehicle_iou'))} | {fmt(rings.get('0-20m'))} | "
              f"{fmt(rings.get('20-35m'))} | {fmt(rings.get('35-50m'))} | {fmt(r['map_iou'].get('drivable_area'))} | "
              f"{ci(r.get('map_miou'), open_iv(r, 'map_miou'))} | {r.get('map_n_defined')} |")
    a("")
    t, co = op["tiny"], op["tiny-camera-only"]
    keep = {m: (100 * op[m]["night@5"]["vehicle_iou"] / op[m]["clean"]["vehicle_iou"]) if op[m]["clean"]["vehicle_iou"] else None for m in MODELS}
    mono = all(op[m][a_]["vehicle_iou"] >= op[m][b_]["vehicle_iou"] for m in MODELS for a_, b_ in zip(RUN_KEYS, RUN_KEYS[1:]))
    a(f"Vehicle IoU {'falls with every severity step' if mono else 'changes with severity'} for both models: `tiny` from {fmt(t['clean']['vehicle_iou'])} (clean) to "
      f"{fmt(t['night@5']['vehicle_iou'])} at night@5 ({fmt(keep['tiny'], 0)} % of clean kept), `tiny-camera-only` from "
      f"{fmt(co['clean']['vehicle_iou'])} to {fmt(co['night@5']['vehicle_iou'])} ({fmt(keep['tiny-camera-only'], 0)} % kept). "
      f"Map mIoU (mean over the defined classes, `map classes` of the seven) goes from {fmt(t['clean']['map_miou'])} to "
      f"{fmt(t['night@5']['map_miou'])} (`tiny`) and from {fmt(co['clean']['map_miou'])} to {fmt(co['night@5']['map_miou'])} "
      "(`tiny-camera-only`). The intervals are wide: "
      f"{cfg['frames']} frames from a handful of scenes. Per-class IoUs, the official map mean and the paired drops are in "
      "`runs/results/study-*/open_loop/summary.md`.")
    a("")
    # ---- fusion at night
    a("## Camera only against camera + radar at night")
    a("")
    a(f"![camera only vs camera + radar at night]({figs['fusion']})")
    a("")
    a("| model | run | DS [95 % CI] | success % | collisions / 1000 km [95 % CI] | missed / km [95 % CI] | phantom braking / km [95 % CI] | episodes |")
    a("|---|---|---|---|---|---|---|---|")
    o = cl["oracle"]
    a(f"| oracle (ground truth) | - | {ci(o['driving_score'], o.get('driving_score_ci'))} | {fmt(100 * o['success'], 0)} | "
      f"{ci(o['collisions_per_1000km'], o.get('collisions_per_1000km_ci'), 0)} | {ci(o['missed_per_km'], o.get('missed_per_km_ci'), 2)} | "
      f"{ci(o['phantom_per_km'], o.get('phantom_per_km_ci'), 2)} | {o['ok']} |")
    for model in MODELS:
        for k in RUN_KEYS:
            r = cl[(model, k)]
            a(f"| {model} | {k} | {ci(r['driving_score'], r.get('driving_score_ci'))} | {fmt(100 * r['success'], 0)} | "
              f"{ci(r['collisions_per_1000km'], r.get('collisions_per_1000km_ci'), 0)} | {ci(r['missed_per_km'], r.get('missed_per_km_ci'), 2)} | "
              f"{ci(r['phantom_per_km'], r.get('phantom_per_km_ci'), 2)} | {r['ok']} |")
    a("")
    gain = {k: (t[k]["vehicle_iou"] - co[k]["vehicle_iou"]) for k in RUN_KEYS}
    a("Open loop, the fusion gain (camera + radar minus camera only, vehicle IoU points) is "
      + ", ".join(f"{gain[k]:+.1f} {k}" for k in RUN_KEYS)
      + f". At night@3 the far ring (35-50 m) reads {fmt(t['night@3']['vehicle_iou_rings'].get('35-50m'))} for `tiny` against "
      f"{fmt(co['night@3']['vehicle_iou_rings'].get('35-50m'))} for `tiny-camera-only`. Closed loop at night@3, `tiny` drives "
      f"DS {fmt(cl[('tiny', 'night@3')]['driving_score'])} with {fmt(cl[('tiny', 'night@3')]['collisions_per_1000km'], 0)} collisions per "
      f"1000 km, `tiny-camera-only` DS {fmt(cl[('tiny-camera-only', 'night@3')]['driving_score'])} with "
      f"{fmt(cl[('tiny-camera-only', 'night@3')]['collisions_per_1000km'], 0)}, missing {fmt(cl[('tiny-camera-only', 'night@3')]['missed_per_km'], 2)} "
      f"obstacles per km against {fmt(cl[('tiny', 'night@3')]['missed_per_km'], 2)}. Closed-loop cells drive the measured surrogate "
      "profile of each run, not the network itself; how far a profile stands in for its network is measured in "
      "[perception.md](perception.md#closed-loop-validation-against-the-network).")
    a("")
    # ---- correlation
    a("## Open-loop IoU against driving")
    a("")
    a(f"![driving score and collisions against open-loop vehicle IoU]({figs['corr']})")
    a("")
    n = len(pts)
    a(f"One point per cell ({n} cells: the two models x clean and night@1/3/5; the oracle is left out because its IoU is")
    a("100 by construction). Open-loop values are the robustness runs' dataset-level IoUs, driving values the closed-loop")
    a("cells driven through the profiles fitted to those same runs. Spearman's rho with a 95 % percentile bootstrap")
    a("over cells (1000 resamples, seed 0, `metrics.stats.rank_correlation`):")
    a("")
    a("| open-loop metric | " + " | ".join(y for _, y in DRIVE_KEYS) + " |")
    a("|---|" + "---|" * len(DRIVE_KEYS))
    for xk, xl in OPEN_KEYS:
        cells = [next(c for c in corr if c["xk"] == xk and c["yk"] == yk) for yk, _ in DRIVE_KEYS]
        a(f"| {xl} | " + " | ".join(ci(c["rho"], c["ci"], 2) for c in cells) + " |")
    a("")
    c = next(r for r in corr if r["xk"] == "vehicle_iou" and r["yk"] == "driving_score")
    span = c["ci"][0] is not None and c["ci"][0] <= 0 <= c["ci"][1]
    a(f"Vehicle IoU against driving score: rho = {fmt(c['rho'], 2)} over {c['n']} cells"
      + (", and its interval spans 0: with this many cells and episodes, open-loop IoU does not reliably rank driving."
         if span else ", and its interval excludes 0.")  # fmt: skip
      + f" With {len(pts)} cells a rank correlation is coarse; the larger sweeps in [perception.md](perception.md) (200"
      " episodes per cell) are the stronger evidence on this question.")
    a("")
    within = []
    for model in MODELS:
        sel = [p for p in pts if p["model"] == model]
        w = rank_correlation([p["vehicle_iou"] for p in sel], [p["driving_score"] for p in sel], "spearman")
        best = max(sel, key=lambda p: p["vehicle_iou"])
        worst_ds = min(p["driving_score"] for p in sel)
        note = (f"; its highest-IoU cell ({best['run']}, {fmt(best['vehicle_iou'])}) has its lowest DS ({fmt(best['driving_score'])})"
                if best["driving_score"] == worst_ds and len({p['driving_score'] for p in sel}) > 1 else "")
        within.append(f"`{model}` rho = {fmt(w.rho, 2)}{note}")
    tc = cl[("tiny", "clean")]
    night = [cl[("tiny", k)] for k in RUN_KEYS[1:]]
    cautious = all(r["phantom_per_km"] > tc["phantom_per_km"] and r["missed_per_km"] <= tc["missed_per_km"] for r in night)
    a("Within one model (4 cells each, no interval): " + "; ".join(within) + ". A correlation pooled over both models"
      " mostly measures the gap between them." + (
        " Within `tiny`, a lower IoU under night does not mean worse driving: its night profiles miss no more"
        f" obstacles than the clean one ({', '.join(fmt(r['missed_per_km'], 2) for r in night)} against"
        f" {fmt(tc['missed_per_km'], 2)} per km) and brake for more phantoms"
        f" ({', '.join(fmt(r['phantom_per_km'], 2) for r in night)} against {fmt(tc['phantom_per_km'], 2)} per km),"
        " which the planner answers with caution rather than collisions; the larger grid in"
        " [perception.md](perception.md#closed-loop-validation-against-the-network) shows the same pattern for the"
        " shipped `tiny`." if cautious else ""))  # fmt: skip
    a("")
    a("## Rerun")
    a("")
    a("```bash")
    a(".venv/bin/python docs/make_results.py            # skips studies that finished in runs/results")
    a(".venv/bin/python docs/make_results.py --page-only # rewrite this page and the figures from runs/results")
    a("```")
    a("")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python docs/make_results.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--page-only", action="store_true", help="write the page and figures from runs/results; run nothing")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if not args.page_only:
        run_studies()
    walls = study_walls()
    walls["all"] = json.loads(TIMING.read_text())["wall_s"] if TIMING.is_file() else None
    data = load()
    pts = cell_points(data)
    corr = correlations(pts)
    figs = {"dose": fig_dose_response(data), "fusion": fig_fusion_at_night(data), "corr": fig_correlation(pts, corr)}
    PAGE.write_text(page(data, figs, corr, pts, walls), encoding="utf-8")
    print(f"[make_results] wrote {PAGE} and {', '.join(figs.values())} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
