"""Why a map class is (not) segmented: target, camera and model side by side, per class.

For held-out simulator frames it measures, per map class:

* target: the share of 0.5 m cells the class covers, the share of the network's 1 m cells
  (``bev_downsample=2``) it touches, and the best IoU a 1 m logit map can reach after the bilinear
  upsampling to 0.5 m (area-average the target to 1 m, upsample, threshold 0.5): the grid's ceiling;
* camera: the share of image pixels whose ground point is painted with the class (at the rendered
  size, vehicles not drawn) and its contrast: the mean luminance difference between those pixels
  and plain road pixels of the same images;
* model: mean probability on class cells and elsewhere, the share of class cells above the 0.4
  map threshold, and the IoU.

``python benchmarks/thin_classes.py --frames 24 --checkpoint tiny,runs/x/latest.pt --out runs/thin``
prints a Markdown table per checkpoint and writes ``thin_classes.json``.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import sumo
import torch

from bevcontract import MAP_CLASSES, REF_CAMERA_INDEX
from bevcar.network.checkpoint import load_checkpoint, load_model
from bevcar.predictor import predict
from scenarios import load_scenario
from sim.frame_source import EVAL_SEED_OFFSET
from sim.sensors.camera import ground_classes
from sim.sensors.gt import rasterize_target
from sim.sensors.rig import SensorRig, SensorRigConfig
from sim.world.sumo import SumoWorld

#: Map threshold of the official IoU (metrics.iou).
MAP_THRESHOLD = 0.4
DEFAULT_SCENARIOS = (
    "braunschweig_fokr",
    "sumo:tools/game/DRT/osm.net.xml",
    "procedural:grid:50001",
    "procedural:spider:50002",
    "procedural:rand:50003",
)


def _resolve(name: str) -> str:
    """``sumo:REL`` -> the network inside the SUMO package (held-out networks), else unchanged."""
    return os.path.join(sumo.SUMO_HOME, name[5:]) if name.startswith("sumo:") else name


def collect(scenarios: Sequence[str], frames: int, seed: int, image_hw: tuple[int, int]) -> list[dict[str, Any]]:
    """Frames (frame, target, per-camera class bit masks) round-robin over ``scenarios``."""
    per = max(1, -(-frames // len(scenarios)))
    rig = SensorRig(SensorRigConfig(width=image_hw[1], height=image_hw[0]))
    out: list[dict[str, Any]] = []
    for e, name in enumerate(scenarios):
        world = SumoWorld(load_scenario(_resolve(name)))
        try:
            state = world.reset(seed=seed + e)
            for _ in range(20):
                state = world.step()
            for k in range(per):
                if len(out) >= frames or world.done:
                    break
                frame = rig.render(state, f"thin:{name}:{k}", np.random.default_rng([seed + e, k]))
                target = rasterize_target(state, frame.ego_T_cam[REF_CAMERA_INDEX])
                out.append({"frame": frame, "target": target, "labels": ground_classes(rig.cameras, state)})
                for _ in range(5):
                    state = world.step()
        finally:
            world.close()
    return out


def target_and_camera_stats(samples: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per class: target shares (0.5 m, 1 m), the 1 m grid's IoU ceiling, camera pixel share, contrast."""
    T = np.stack([s["target"].map for s in samples]).astype(bool)  # (N, 7, Z, X)
    n, _, Z, X = T.shape
    labels = np.stack([s["labels"] for s in samples])  # (N, 6, H, W)
    images = np.stack([s["frame"].images for s in samples]).astype(np.float32)
    luma = images @ np.array([0.299, 0.587, 0.114], np.float32)
    road = labels == 1  # drivable only, no marking or other class painted
    out: dict[str, dict[str, float]] = {}
    for c, name in enumerate(MAP_CLASSES):
        t = T[:, c]
        blocks = t.reshape(n, Z // 2, 2, X // 2, 2)
        area = torch.from_numpy(blocks.mean(axis=(2, 4)).astype(np.float32))[:, None]
        up = torch.nn.functional.interpolate(area, scale_factor=2, mode="bilinear", align_corners=False)
        up = up[:, 0].numpy() >= 0.5
        union = (up | t).sum()
        on = (labels >> c) & 1 == 1
        out[name] = {
            "target_share_05m": float(t.mean()),
            "target_share_1m": float(blocks.any(axis=(2, 4)).mean()),
            "grid_1m_iou_ceiling": float((up & t).sum() / union) if union else float("nan"),
            "camera_pixel_share": float(on.mean()),
            "camera_contrast_luma": float(abs(luma[on].mean() - luma[road].mean())) if on.any() and c else float("nan"),
        }
    return out


def model_stats(model: torch.nn.Module, samples: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per class: mean p on class cells / elsewhere, share of class cells >= 0.4, IoU."""
    T = np.stack([s["target"].map for s in samples]).astype(bool)
    with torch.no_grad():
        P = np.concatenate([predict(model, [s["frame"]])[:, : len(MAP_CLASSES)] for s in samples])
    out: dict[str, dict[str, float]] = {}
    for c, name in enumerate(MAP_CLASSES):
        t, p = T[:, c], P[:, c]
        pos = p >= MAP_THRESHOLD
        union = (pos | t).sum()
        out[name] = {
            "p_on_class": float(p[t].mean()) if t.any() else float("nan"),
            "p_elsewhere": float(p[~t].mean()),
            "share_above_threshold": float(pos[t].mean()) if t.any() else float("nan"),
            "iou": float((pos & t).sum() / union) if union else float("nan"),
        }
    return out


def _load(ref: str) -> torch.nn.Module:
    if Path(ref).is_file():
        return load_checkpoint(ref)[0]
    return load_model(ref)[0]


def markdown(stats: dict[str, dict[str, float]], models: dict[str, dict[str, dict[str, float]]]) -> str:
    """One table: target and camera columns, then p on / off and IoU per checkpoint."""
    head = "| class | cells 0.5 m % | cells 1 m % | 1 m ceiling IoU | image px % | contrast (luma) |"
    sep = "|---|---|---|---|---|---|"
    for m in models:
        head += f" {m}: p on / off | {m}: >=0.4 % | {m}: IoU |"
        sep += "---|---|---|"
    rows = [head, sep]
    for name in MAP_CLASSES:
        s = stats[name]
        row = (
            f"| {name} | {100 * s['target_share_05m']:.2f} | {100 * s['target_share_1m']:.2f} | "
            f"{s['grid_1m_iou_ceiling']:.2f} | {100 * s['camera_pixel_share']:.2f} | {s['camera_contrast_luma']:.0f} |"
        )
        for m in models.values():
            q = m[name]
            row += f" {q['p_on_class']:.2f} / {q['p_elsewhere']:.2f} | {100 * q['share_above_threshold']:.1f} | {100 * q['iou']:.1f} |"
        rows.append(row)
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS), help="held-out scenarios ('sumo:REL' = a net inside SUMO)")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--seed", type=int, default=EVAL_SEED_OFFSET + 500)
    p.add_argument("--checkpoint", default="tiny", help="shipped preset names or .pt files, comma separated")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="runs/thin-classes")
    args = p.parse_args(argv)
    if args.seed < EVAL_SEED_OFFSET:
        p.error(f"--seed must be >= EVAL_SEED_OFFSET ({EVAL_SEED_OFFSET}): these are held-out frames")
    torch.set_num_threads(args.threads)
    samples = collect(args.scenarios.split(","), args.frames, args.seed, (112, 224))
    stats = target_and_camera_stats(samples)
    models = {ref: model_stats(_load(ref), samples) for ref in args.checkpoint.split(",")}
    table = markdown(stats, models)
    print(f"{len(samples)} frames of {args.scenarios}\n\n{table}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "thin_classes.json").write_text(json.dumps({"frames": len(samples), "scenarios": args.scenarios,
                                                       "target_camera": stats, "models": models}, indent=1))
    (out / "thin_classes.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
