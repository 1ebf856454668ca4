"""Where a checkpoint loses drivable area: IoU, precision and recall by distance ring.

Why: the dataset-level drivable IoU of a 100 m grid is dominated by the far rings, which hold
most of the cells; a ring breakdown tells a near-field failure (a model that cannot read the
road) from a far-field one (roads beside the ego's road, a few pixel rows in the side cameras).
Rings are the official vehicle rings (``bevcontract.ring_masks``), frames are evaluation
stream frames (seeds from ``EVAL_SEED_OFFSET``) of the SUMO-shipped held-out networks, with the
``--net`` traffic density.

``python benchmarks/drivable_rings.py --checkpoint bevcar/weights/tiny.pt --frames 6`` prints a
Markdown table (IoU / precision / recall in %, target cells in brackets) per network.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence

import numpy as np
import sumo
import torch

from bevcontract import MAP_CLASSES, BEVTarget, SensorFrame, ring_masks
from bevcar.network.checkpoint import load_checkpoint
from bevcar.predictor import predict
from metrics.iou import MAP_THRESHOLD, RING_NAMES
from scenarios import HELD_OUT_SUMO_NETS
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

#: The held-out SUMO-shipped networks (as in benchmarks/heldout_eval.py).
NETS: tuple[str, ...] = HELD_OUT_SUMO_NETS
DRIVABLE = MAP_CLASSES.index("drivable_area")


def net_frames(net: str, frames: int, seed: int, image_hw: tuple[int, int]) -> list[tuple[SensorFrame, BEVTarget]]:
    """``frames`` evaluation frames (2 per episode) of ``net``, a path inside the SUMO package."""
    spec = SimStreamSpec((os.path.join(sumo.SUMO_HOME, net),), frames, seed, image_hw, stride=3, frames_per_episode=2)
    return list(sim_frames(spec))


def ring_counts(model: torch.nn.Module, pairs: Sequence[tuple[SensorFrame, BEVTarget]]) -> np.ndarray:
    """(rings, 3) summed true-positive, false-positive and false-negative drivable cells of
    ``model`` on the (frame, target) pairs."""
    rings = ring_masks()
    out = np.zeros((len(RING_NAMES), 3), dtype=np.int64)
    for frame, target in pairs:
        pred = predict(model, [frame])[0, DRIVABLE] >= MAP_THRESHOLD  # (Z, X) at 0.5 m
        true = target.map[DRIVABLE].astype(bool)
        for r, name in enumerate(RING_NAMES):
            m = rings[name]
            out[r] += [(pred & true & m).sum(), (pred & ~true & m).sum(), (~pred & true & m).sum()]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="bevcar/weights/tiny.pt")
    p.add_argument("--frames", type=int, default=6, help="frames per network (2 per episode)")
    p.add_argument("--seed", type=int, default=EVAL_SEED_OFFSET + 7, help="first episode seed")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.checkpoint)
    print("| network | " + " | ".join(RING_NAMES) + " |\n|---|" + "---|" * len(RING_NAMES))
    for net in NETS:
        c = ring_counts(model, net_frames(net, args.frames, args.seed, model.config.image_hw))
        cells = [
            f"{100 * tp / max(tp + fp + fn, 1):.0f} / {100 * tp / max(tp + fp, 1):.0f} / {100 * tp / max(tp + fn, 1):.0f} ({tp + fn})"
            for tp, fp, fn in c
        ]
        print(f"| {net.split('/')[2]} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
