"""Qualitative BEV panels: regenerate one frame of a robustness run and re-run its models on it.

Why regenerate: robustness runs store IoU counts, not predictions. Their inputs are deterministic
(:func:`bevcar.eval_frames.eval_frames` of the run's ``run.json``, the stream the job evaluated), so the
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

from bevcontract import MAP_CLASSES, REF_CAMERA_INDEX, VEHICLE_CHANNEL
from bevcontract.errors import BoundaryError
from bevcar.eval_frames import DEFAULT_RENDER_HW, EvalFrames, eval_frames
from bevcar.models import registry
from bevcar.network.config import PRESETS
from corruptions import get_corruption
from metrics.iou import MAP_THRESHOLD, VEHICLE_THRESHOLD
from reports.bev import bev_rgb, error_map
from reports.loaders import RobustnessRun


def _pick_models(run: RobustnessRun) -> tuple[str, str] | str:
    """(model, baseline): a camera+radar preset against a camera-only one when the run holds
    such a pair, else the run's first two models (any plug-ins), else why not."""
    fused = [m for m in run.models if m in PRESETS and PRESETS[m].use_radar]
    cam = [m for m in run.models if m in PRESETS and not PRESETS[m].use_radar]
    if fused and cam:
        return min(fused), min(cam)
    if len(run.models) >= 2:
        return run.models[0], run.models[1]
    return "the run has one model; the panels compare two (run the job with --model A,B)"


def _reload(run: RobustnessRun, name: str, seed: int) -> registry.CheckedModel | str:
    """The model the run recorded under ``name``, loaded again, or why it cannot be: never another
    model than the run's own (spec, version, arguments, weights and source sha256 compared)."""
    prov = run.weights.get(name)
    if not prov:
        return f"the run does not record which model {name!r} was"
    spec = str(prov.get("spec") or name)  # runs written before plug-ins name presets only
    if "kind" not in prov:
        prov = {**prov, "spec": spec, "kind": "preset", "name": name}
    model = registry.load(spec, prov.get("factory_args") or {}, seed=seed)
    why = registry.same_model(prov, model)
    if why is not None:
        model.close()
        return why
    return model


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
    corruptions = list(args.get("corruptions", []))
    try:
        models: dict[str, registry.CheckedModel] = {}
        for name in (model_name, base_name):
            loaded = _reload(run, name, seed)
            if isinstance(loaded, str):
                return None, f"qualitative panels skipped: {loaded}"
            models[name] = loaded
        sizes = [tuple(m.needs.image_hw) for m in models.values() if m.needs.image_hw]
        hw = max(sizes) if sizes else DEFAULT_RENDER_HW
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
        probs = {n: np.nan_to_num(m.predict([f])[0], nan=0.0) for n, m in models.items()}  # not predicted: drawn empty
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
    for m in models.values():
        m.close()
    return (
        path,
        (
            f"qualitative panels: frame {frame_index} ({frame.frame_id}) re-run with {model_name} "
            f"and {base_name}"
        ),
    )
