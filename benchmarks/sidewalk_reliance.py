"""Does a checkpoint find roads, or only roads with sidewalks? Drivable IoU on the same networks
with and without their sidewalks.

Why: SUMO's DRT city has many streets without sidewalks (service roads, rural roads), and a model
trained only on networks whose every street has sidewalks missed them even beside the ego. This
check holds the layout fixed and removes only the sidewalks (and with them the crossings), so a
drop is the model's reliance on sidewalks, not a harder layout. It also scores the held-out
``suburb`` networks, which mix both street types.

``python benchmarks/sidewalk_reliance.py --checkpoint bevcar/weights/tiny.pt --frames 16`` prints a
Markdown table: drivable IoU / precision / recall in % by distance ring, per set.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from bevcontract import MAP_CLASSES, ring_masks
from bevcar.network.checkpoint import load_checkpoint
from bevcar.predictor import predict
from metrics.iou import MAP_THRESHOLD, RING_NAMES
from scenarios import Scenario
from scenarios.build import NetworkSpec
from scenarios.procedural import HELD_OUT_SEED_OFFSET, TOKEN_KINDS, parse_name, procedural_scenario
from scenarios.spec import register_scenario_prefix
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

DRIVABLE = MAP_CLASSES.index("drivable_area")
#: netgenerate options that put sidewalks (and crossings, which need them) on a network.
SIDEWALK_OPTIONS: frozenset[str] = frozenset({"sidewalks.guess", "default.sidewalk-width", "crossings.guess", "default.crossing-width"})
PREFIX = "no-sidewalks"


def without_sidewalks(name: str) -> Scenario:
    """``no-sidewalks:KIND:SEED``: the held-out procedural scenario with its sidewalk options dropped."""
    kind, seed = parse_name("procedural:" + name.split(":", 1)[1])
    scn = procedural_scenario(kind, seed)
    opts = tuple((k, v) for k, v in scn.network.options if k not in SIDEWALK_OPTIONS)
    net = NetworkSpec(scn.network.kind, options=opts, additional=scn.network.additional)
    return dataclasses.replace(scn, name=name, network=net)


register_scenario_prefix(PREFIX, without_sidewalks)


def ring_counts(model: torch.nn.Module, names: tuple[str, ...], frames: int, seed: int) -> np.ndarray:
    """(1 + rings, 3) true-positive, false-positive, false-negative drivable cells (all, then by ring)."""
    spec = SimStreamSpec(names, frames, seed, model.config.image_hw, stride=3, frames_per_episode=max(1, frames // len(names)))
    rings = ring_masks()
    out = np.zeros((1 + len(RING_NAMES), 3), dtype=np.int64)
    for frame, target in sim_frames(spec):
        pred = predict(model, [frame])[0, DRIVABLE] >= MAP_THRESHOLD  # (Z, X) at 0.5 m
        true = target.map[DRIVABLE].astype(bool)
        for r, m in enumerate([np.ones_like(true), *(rings[n] for n in RING_NAMES)]):
            out[r] += [(pred & true & m).sum(), (pred & ~true & m).sum(), (~pred & true & m).sum()]
    return out


def _cell(tp: int, fp: int, fn: int) -> str:
    """IoU / precision / recall in % of one count row."""
    return f"{100 * tp / max(tp + fp + fn, 1):.1f} / {100 * tp / max(tp + fp, 1):.0f} / {100 * tp / max(tp + fn, 1):.0f}"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="bevcar/weights/tiny.pt", help="one or more, comma-separated")
    p.add_argument("--frames", type=int, default=16, help="frames per set")
    p.add_argument("--seed", type=int, default=EVAL_SEED_OFFSET + 7, help="first episode seed")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    held = HELD_OUT_SEED_OFFSET + 1
    sets = {
        "as generated": tuple(f"procedural:{k}:{held}" for k in TOKEN_KINDS),
        "sidewalks removed": tuple(f"{PREFIX}:{k}:{held}" for k in TOKEN_KINDS),
        "suburb (mixed)": (f"procedural:suburb:{held}", f"procedural:suburb:{held + 1}"),
    }
    print("| checkpoint | networks | all | " + " | ".join(RING_NAMES) + " |")
    print("|---|---|---|" + "---|" * len(RING_NAMES))
    for ckpt in args.checkpoint.split(","):
        model, _ = load_checkpoint(ckpt)
        for label, names in sets.items():
            c = ring_counts(model, names, args.frames, args.seed)
            print(f"| {ckpt} | {label} | " + " | ".join(_cell(*row) for row in c) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
