"""Qualitative BEV panels: regenerate one frame of a robustness run and run both models on it.

Why regenerate: robustness runs store IoU counts, not predictions. Their inputs are deterministic
(:func:`bevcar.frames.eval_frames` of the run's ``run.json``, the stream the job evaluated), so the
frame can be rebuilt and the models re-run. This is the one module of the report that needs torch;
:mod:`reports.build` imports it only when the panels are asked for. Colours: :mod:`reports.bev`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from bevcar.contract import MAP_CLASSES, REF_CAMERA_INDEX, VEHICLE_CHANNEL
from bevcar.contract.errors import BoundaryError
from bevcar.frames import EvalFrames, eval_frames
from bevcar.network.checkpoint import load_model
from bevcar.network.config import PRESETS
from bevcar.predictor import predict
from bevcar.provenance import same_weights
from corruptions import get_corruption
from metrics.iou import MAP_THRESHOLD, VEHICLE_THRESHOLD
from reports.bev import bev_rgb, error_map
from reports.loaders import RobustnessRun


def _pick_models(run: RobustnessRun) -> tuple[str, str] | str:
    """(model with radar, camera-only baseline) or the reason why the run has no such pair."""
    fused = [m for m in run.models if m in PRESETS and PRESETS[m].use_radar]
    cam = [m for m in run.models if m in PRESETS and not PRESETS[m].use_radar]
    if not fused or not cam:
        return "the run has no camera+radar / camera-only model pair to compare"
    return min(fused), min(cam)


def qualitative_panels(
    run: RobustnessRun, path: Path, *, frame_index: int = 0
) -> tuple[Path | None, str]:
    """Write the BEV panel figure of one frame (clean and the worst corruption); (path, note).

    Returns (None, reason) when the frame or the models cannot be regenerated: nuScenes data not
    at hand, a checkpoint that is gone, or no camera / camera+radar pair in the run.
    """
    args = run.args
    pair = _pick_models(run)
    if isinstance(pair, str):
        return None, f"qualitative panels skipped: {pair}"
    if args.get("checkpoint"):
        return (
            None,
            "qualitative panels skipped: the run used --checkpoint for one model only (no pair)",
        )
    if args.get("data", "sim") != "sim" and not (
        args.get("dataroot") and Path(args["dataroot"]).is_dir()
    ):
        return None, "qualitative panels skipped: the run's nuScenes dataroot is not available here"
    model_name, base_name = pair
    source = EvalFrames.from_run_args(args, frames=frame_index + 1)
    seed = int(args.get("seed", 0))
    for name in (model_name, base_name):  # never re-run other weights than the run's own
        why = same_weights(run.weights.get(name), name, None, seed)
        if why is not None:
            return None, f"qualitative panels skipped: {why}"
    corruptions = list(args.get("corruptions", []))
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    try:
        models = {n: load_model(n, None, "cpu", seed=seed)[0] for n in (model_name, base_name)}
        hw = max(m.config.image_hw for m in models.values())
        frame = target = None
        for i, (f, t) in enumerate(eval_frames(source, hw)):
            if i == frame_index:
                frame, target = f, t
                break
    except BoundaryError as err:  # a scenario, dataset or checkpoint that is gone or changed
        return None, f"qualitative panels skipped: {err}"
    if frame is None or target is None:
        return None, f"qualitative panels skipped: the run's stream has no frame {frame_index}"
    conditions: list[tuple[str, Any]] = [("clean", frame)]
    if corruptions:
        name, sev = corruptions[0], max(args.get("severities", [1]))
        conditions.append((f"{name}@{sev}", get_corruption(name)(frame, sev, seed=seed, history=())))
    gt_veh = np.asarray(target.vehicle) > 0
    valid = np.asarray(target.valid) > 0
    drivable = np.asarray(target.map[MAP_CLASSES.index("drivable_area")])
    cols = [
        "front camera",
        "ground truth",
        f"baseline: {base_name}",
        f"model: {model_name}",
        "error map",
    ]
    fig, axes = plt.subplots(
        len(conditions), len(cols), figsize=(3.0 * len(cols), 3.1 * len(conditions)), squeeze=False
    )
    for r, (cname, f) in enumerate(conditions):
        probs = {n: predict(m, [f])[0] for n, m in models.items()}
        veh = {n: p[VEHICLE_CHANNEL] > VEHICLE_THRESHOLD for n, p in probs.items()}
        drv = {n: p[MAP_CLASSES.index("drivable_area")] >= MAP_THRESHOLD for n, p in probs.items()}
        panels = [
            bev_rgb(gt_veh, drivable),
            bev_rgb(veh[base_name], drv[base_name]),
            bev_rgb(veh[model_name], drv[model_name]),
            error_map(veh[model_name], veh[base_name], gt_veh, valid),
        ]
        axes[r][0].imshow(np.asarray(f.images[REF_CAMERA_INDEX]))
        for c, img in enumerate(panels, 1):
            axes[r][c].imshow(
                img, origin="lower", interpolation="nearest"
            )  # row 0 is behind: forward up
        for c, ax in enumerate(axes[r]):
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
        axes[r][0].set_ylabel(cname)
    fig.suptitle(
        f"{frame.frame_id} — error map (vehicle): green = model fixes baseline error, "
        "blue = model adds error, red = both wrong",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return (
        path,
        (
            f"qualitative panels: frame {frame_index} ({frame.frame_id}) re-run with {model_name} "
            f"and {base_name}"
        ),
    )
