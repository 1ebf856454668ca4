"""The best vehicle IoU a network on the 1 m grid of ``tiny`` can reach (``bev_downsample=2``).

Why: ``tiny`` predicts on 1 m cells and upsamples its logits bilinearly to the 0.5 m contract
grid; a car is 1.8 m wide, so before blaming training one must know what the coarse grid allows.
The ceiling here area-averages the 0.5 m vehicle target to 1 m, upsamples it bilinearly (as the
network's head does), thresholds at 0.5 and scores it against the target inside the valid mask,
over evaluation-stream frames of the SUMO-shipped held-out networks.

``python benchmarks/vehicle_grid_ceiling.py --frames 16`` prints the dataset-level IoU in %.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence

import numpy as np
import sumo
import torch

from scenarios import HELD_OUT_SUMO_NETS
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

#: The held-out SUMO-shipped networks (as in benchmarks/heldout_eval.py).
NETS: tuple[str, ...] = HELD_OUT_SUMO_NETS


def ceiling_counts(target_vehicle: np.ndarray, valid: np.ndarray) -> tuple[int, int]:
    """(intersection, union) of the 1 m-grid reconstruction of one (Z, X) vehicle mask."""
    z, x = target_vehicle.shape
    area = target_vehicle.reshape(z // 2, 2, x // 2, 2).mean(axis=(1, 3)).astype(np.float32)  # (Z/2, X/2)
    up = torch.nn.functional.interpolate(torch.from_numpy(area)[None, None], scale_factor=2, mode="bilinear", align_corners=False)
    rec = up[0, 0].numpy() > 0.5  # (Z, X)
    return int((rec & target_vehicle & valid).sum()), int(((rec | target_vehicle) & valid).sum())


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--seed", type=int, default=EVAL_SEED_OFFSET + 7)
    args = p.parse_args(argv)
    spec = SimStreamSpec(tuple(os.path.join(sumo.SUMO_HOME, n) for n in NETS), args.frames, args.seed, (112, 224), stride=3, frames_per_episode=4)
    inter = union = 0
    for _, t in sim_frames(spec):
        zx = t.map.shape[1:]
        i, u = ceiling_counts(t.vehicle.reshape(zx).astype(bool), t.valid.reshape(zx).astype(bool))
        inter, union = inter + i, union + u
    print(f"vehicle IoU ceiling of the 1 m grid over {args.frames} frames: {100 * inter / max(union, 1):.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
