"""Figures of the report (matplotlib, Agg backend): IoU vs severity, driving score vs IoU.

Why Agg: the report runs headless (CI, remote machines); nothing here opens a window. Every figure
is written as PNG (for the HTML page) with PDF and SVG beside it (for a paper), all without a
timestamp so identical inputs give identical files. A model (or closed-loop row group) keeps one
colour in every figure of a report: :func:`palette` assigns them once from the sorted labels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from reports.loaders import CLEAN, RobustnessRun, Suite, run_key_order, split_run_key
from metrics.stats import linear_fit, rank_correlation
from reports.tables import CELL_DRIVING, CELL_OPEN_LOOP, PERCEPTION_METRICS, episode_outcomes, labelled_models

PNG_META: dict[str, Any] = {"Software": None}
#: Metadata that would make PDF / SVG bytes differ from run to run (creation dates, tool names).
VECTOR_META: dict[str, dict[str, Any]] = {
    "pdf": {"Creator": None, "Producer": None, "CreationDate": None},
    "svg": {"Creator": None, "Date": None},
}
#: Formats written beside every PNG.
VECTOR_FORMATS: tuple[str, ...] = ("pdf", "svg")
#: Okabe-Ito colour-blind-safe colours (black is kept for fit lines and the oracle).
COLOURS: tuple[str, ...] = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#999999")
#: Fewest points a least-squares line is drawn through: below it a line over a handful of
#: episodes reads as a trend it cannot support.
MIN_FIT_POINTS = 5
#: The driving score's range (docs/metrics.md); its axes show all of it.
DS_RANGE: tuple[float, float] = (0.0, 100.0)
METRICS: tuple[tuple[str, str], ...] = (
    ("vehicle_iou", "vehicle IoU (%)"),
    ("map_miou", "map mIoU (%)"),
)


def save_figure(fig: Any, path: Path) -> Path:
    """Write ``path`` (PNG) and its PDF / SVG twins; the PNG's path is returned."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata=PNG_META)
    plt.rcParams["svg.hashsalt"] = "bevcar"  # stable element ids, so equal figures give equal SVGs
    for ext in VECTOR_FORMATS:
        fig.savefig(path.with_suffix(f".{ext}"), metadata=VECTOR_META[ext])
    plt.close(fig)
    return path


def colour_key(label: str) -> str:
    """What a colour belongs to: the model, so an open-loop label ``tiny`` and a closed-loop row
    group ``network (tiny)`` share one."""
    if label.startswith("network (") and label.endswith(")"):
        return label[len("network (") : -1]
    return label


def palette(labels: Sequence[str]) -> dict[str, str]:
    """One colour per model (:func:`colour_key`), assigned in sorted order (cycling after eight),
    keyed by label: every figure drawn with the same palette shows a model in the same colour."""
    keys = sorted({colour_key(label) for label in labels})
    colour_of = {k: COLOURS[i % len(COLOURS)] for i, k in enumerate(keys)}
    return {label: colour_of[colour_key(label)] for label in labels}


def report_palette(runs: Sequence[RobustnessRun], suites: Sequence[Suite]) -> dict[str, str]:
    """The palette of a report: its open-loop model labels and closed-loop row groups together."""
    labels = [label for label, _, _ in labelled_models(runs)] + [d["group"] for d in episode_outcomes(suites)]
    return palette(labels)


def _style(label: str) -> dict[str, Any]:
    """Camera-only dashed, camera+radar solid, so the fusion gap reads at a glance."""
    cam_only = "camera-only" in label or "camera_only" in label
    return {"linestyle": "--" if cam_only else "-", "marker": "s" if cam_only else "o"}


def _interval(res: Mapping[str, Any], metric: str) -> list[float] | None:
    """The run's scene-bootstrap 95 % interval of ``metric`` (metrics.intervals), if it has one."""
    return (res.get("intervals") or {}).get(metric)


def iou_vs_severity(runs: Sequence[RobustnessRun], path: Path, colours: Mapping[str, str] | None = None) -> Path | None:
    """One column per corruption, rows vehicle IoU and map mIoU; severity 0 is the clean score.

    Every model of the runs is drawn, so camera-only and camera+radar sit side by side when both
    were evaluated; ``colours`` (label -> colour, :func:`palette`) keeps a model's colour the same
    as in the report's other figures. None when no run has a corruption.
    """
    labelled = labelled_models(runs)
    colours = dict(colours or palette([label for label, _, _ in labelled]))
    corruptions = sorted({c for r in runs for c in r.corruptions})
    if not corruptions:
        return None
    ncol = len(corruptions)
    fig, axes = plt.subplots(2, ncol, figsize=(3.2 * ncol + 0.8, 5.6), squeeze=False, sharey="row")
    for j, corr in enumerate(corruptions):
        for i, (metric, ylabel) in enumerate(METRICS):
            ax = axes[i][j]
            for label, run, model in labelled:
                res = run.results[model]
                pts = []  # (severity, value, interval or None)
                if CLEAN in res and res[CLEAN].get(metric) is not None:
                    pts.append((0, res[CLEAN][metric], _interval(res[CLEAN], metric)))
                for key in sorted(res, key=run_key_order):
                    name, sev = split_run_key(key)
                    if name == corr and res[key].get(metric) is not None:
                        pts.append((sev, res[key][metric], _interval(res[key], metric)))
                if pts:
                    xs = np.array([p[0] for p in pts], float)
                    ys = np.array([p[1] for p in pts], float)
                    lo = np.array([y - (p[2][0] if p[2] else y) for p, y in zip(pts, ys, strict=True)])
                    hi = np.array([(p[2][1] if p[2] else y) - y for p, y in zip(pts, ys, strict=True)])
                    ax.errorbar(xs, ys, yerr=[np.maximum(lo, 0), np.maximum(hi, 0)], capsize=3, label=label,
                                color=colours.get(label), **_style(label))
            ax.set_ylim(bottom=0)  # IoU axes start at zero: a drop is read against the whole scale
            ax.set_xticks(range(6))
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(corr)
            else:
                ax.set_xlabel("severity (0 = clean)")
            if j == 0:
                ax.set_ylabel(ylabel)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), frameon=False)
    fig.suptitle("IoU vs corruption severity")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return save_figure(fig, path)


def driving_vs_iou(suites: Sequence[Suite], path: Path, colours: Mapping[str, str] | None = None) -> Path | None:
    """Driving score against each per-episode IoU: one point per episode that ran (oracle episodes
    left out), coloured by row group, with Spearman rho and, from MIN_FIT_POINTS episodes on, the
    least-squares line drawn only over the IoU range of the data.

    The driving-score axis shows its whole 0-100 range and the legend sits below the panels, so
    neither hides a point. None when no episode has both a driving score and an IoU.
    """
    data = episode_outcomes(suites)
    panels = []
    for key, title in PERCEPTION_METRICS:
        pairs = [
            (d[key], d["driving_score"], d["group"])
            for d in data
            if d[key] is not None and d["driving_score"] is not None
        ]
        if pairs:
            panels.append((title, pairs))
    if not panels:
        return None
    colours = dict(colours or palette([p[2] for _, pairs in panels for p in pairs]))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 4.2), squeeze=False)
    for ax, (title, pairs) in zip(axes[0], panels, strict=True):
        x = np.array([p[0] for p in pairs])
        y = np.array([p[1] for p in pairs])
        groups = [p[2] for p in pairs]
        for g in sorted(set(groups)):
            sel = np.array([gg == g for gg in groups])
            ax.scatter(x[sel], y[sel], s=18, alpha=0.8, label=g, color=colours.get(g))
        fit = linear_fit(x, y) if len(x) >= MIN_FIT_POINTS else None
        sp = rank_correlation(x, y, "spearman")
        if fit is not None:
            xs = np.linspace(float(x.min()), float(x.max()), 20)
            ax.plot(xs, np.clip(fit[0] * xs + fit[1], *DS_RANGE), color="black", linewidth=1.2,
                    label=f"least squares: {fit[0]:.2f}x + {fit[1]:.1f}")
        rho = "n/a" if sp.rho is None else f"{sp.rho:.2f}"
        ax.set_title(f"{title} (Spearman ρ = {rho}, n = {sp.n})", fontsize=9)
        ax.set_xlabel(f"{title} (%, per episode)")
        ax.set_xlim(left=0)
        ax.set_ylim(DS_RANGE[0], DS_RANGE[1] + 3)  # a point at DS 100 is not cut by the frame
        ax.set_ylabel("driving score")
        ax.grid(alpha=0.3)
    handles: dict[str, Any] = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(3, len(handles)), fontsize=7, frameon=False)
    rows_of_legend = -(-len(handles) // 3)
    fig.tight_layout(rect=(0, min(0.35, 0.06 * rows_of_legend + 0.02), 1, 1))
    return save_figure(fig, path)


def driving_vs_iou_cells(
    rows: Sequence[Any],
    path: Path,
    x_key: str = "iou_vehicle",
    y_keys: Sequence[str] = ("driving_score", "collisions_per_1000km", "missed_per_km", "phantom_per_km"),
) -> Path | None:
    """Per sweep cell: each driving metric against its mean IoU, with 95 % CI bars and a
    least-squares line over the measured cells' IoU range (its equation printed under the axes).

    The oracle cell is drawn (star, IoU 100 by construction) but kept out of the fit and of
    Spearman rho. None when fewer than two non-oracle cells have the IoU.
    """
    titles = dict(CELL_OPEN_LOOP) | dict(CELL_DRIVING)
    cells = [r for r in rows if r.get(x_key) is not None and np.isfinite(float(r[x_key]))]
    measured = [r for r in cells if r.get("perception") != "oracle"]
    if len(measured) < 2:
        return None
    fig, axes = plt.subplots(1, len(y_keys), figsize=(4.2 * len(y_keys), 3.8), squeeze=False)
    for ax, yk in zip(axes[0], y_keys, strict=True):
        pts = [(float(r[x_key]), float(r[yk]), r.get(f"{yk}_ci"), r) for r in cells if r.get(yk) is not None and np.isfinite(float(r[yk]))]
        for x, y, ci, r in pts:
            lo, hi = (ci if ci and all(c is not None for c in ci) else (y, y))
            oracle = r.get("perception") == "oracle"
            ax.errorbar([x], [y], yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="*" if oracle else "o",
                        ms=9 if oracle else 5, capsize=3, color="black" if oracle else None)
            ax.annotate(str(r.get("cell", "")), (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        fx = [p[0] for p in pts if p[3].get("perception") != "oracle"]
        fy = [p[1] for p in pts if p[3].get("perception") != "oracle"]
        fit = linear_fit(fx, fy)
        sp = rank_correlation(fx, fy, "spearman")
        if fit is not None:
            xs = np.linspace(min(fx), max(fx), 20)
            fit_y = fit[0] * xs + fit[1]
            if yk == "driving_score":
                fit_y = np.clip(fit_y, *DS_RANGE)
            ax.plot(xs, fit_y, color="black", linewidth=1.0)
            # the equation goes under the axes, never over the points
            ax.text(0.0, -0.28, f"least squares over the {len(fx)} measured cells: {fit[0]:.3g}x + {fit[1]:.3g}",
                    transform=ax.transAxes, fontsize=7, va="top")
        rho = "n/a" if sp.rho is None else f"{sp.rho:.2f}"
        ax.set_title(f"{titles.get(yk, yk)} (Spearman ρ = {rho}, {sp.n} cells)", fontsize=9)
        ax.set_xlabel(f"{titles.get(x_key, x_key)} (%, mean of per-episode means)")
        ax.set_ylabel(titles.get(yk, yk))
        ax.set_xlim(left=0)
        if yk == "driving_score":
            ax.set_ylim(DS_RANGE[0], DS_RANGE[1] + 3)
        else:
            ax.set_ylim(bottom=0)  # rates are counts per distance: the axis starts at zero
        ax.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return save_figure(fig, path)
