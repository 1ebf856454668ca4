"""Train BEVCar: ``python -m bevcar.train --config tiny --data sim --steps 2000 --out runs/train-tiny``.

The official recipe: BCE (vehicle) + focal (map) losses with learned task weights, AdamW
(lr 3e-4, weight decay 1e-7), OneCycleLR (5 % warm-up, linear annealing, total = steps + 100),
gradient accumulation, gradient-norm clipping at 5, checkpoints every ``--save-every`` steps and
``--resume`` from the latest one (model, optimizer, scheduler, step and data position).

Data: ``--data sim`` streams frames from the scenarios with training seeds (below the evaluation
seed offset, so training and evaluation scenes never share a seed) and cheap domain
randomisation; ``--data nuscenes --dataroot D --version V`` reads the nuScenes train split.

Shipping: ``python -m bevcar.train --out runs/train-tiny --export bevcar/weights/tiny.pt`` writes
the run's latest weights as a float16, weights-only checkpoint with the training metadata (no
optimizer state), the form the package ships.

Multi-GPU: ``torchrun --nproc-per-node G -m bevcar.train --config bevcar-dinov2 --data nuscenes
--dataroot D --device cuda``: each rank takes every G-th sample, gradients are averaged by
DistributedDataParallel, BatchNorms are synchronised, and rank 0 writes the checkpoints.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from bevcontract import OUTPUT_CHANNELS
from bevcontract.errors import UsageError, run_cli
from bevcar.network.config import PRESETS
from bevcar.network.loss_weights import FOCAL_ALPHA, FOCAL_GAMMA, POS_WEIGHT, SIM_MAP_ALPHA, SIM_MAP_GAMMA


PROG = "python -m bevcar.train"
TRAIN_SCENARIOS = ("urban_grid", "highway", "onramp_merge", "unprotected_turn", "stopped_vehicle", "stop_and_go")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="tiny", choices=sorted(PRESETS))
    p.add_argument("--data", default="sim", choices=["sim", "nuscenes"])
    p.add_argument("--dataroot")
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--split", default="train", help="nuScenes split to train on (train; 'all' for a simulated export)")
    p.add_argument(
        "--scenarios", default=",".join(TRAIN_SCENARIOS),
        help="sim training scenarios, visited one episode each in turn; the token 'procedural' is the next "
        "generated network (kinds interleaved) and 'procedural:KIND' the next one of one kind (e.g. "
        "procedural,procedural:town,urban_grid: a generated, a town and a hand-written episode in turn)",
    )
    p.add_argument("--procedural-networks", type=int, default=60, help="size of the generated training-network pool (seeds 0..N-1 per kind)")
    p.add_argument("--conditions", default="day:0.7,rain:0.15,night:0.15", help="rendered conditions and shares, drawn per episode")
    p.add_argument(
        "--map-focal-alpha", default=str(FOCAL_ALPHA),
        help=f"focal alpha of the map classes: one value (official {FOCAL_ALPHA}), 7 comma-separated, or 'sim' {SIM_MAP_ALPHA}",
    )
    p.add_argument(
        "--map-focal-gamma", default=str(FOCAL_GAMMA),
        help=f"focal gamma of the map classes: one value (official {FOCAL_GAMMA}), 7 comma-separated, or 'sim' {SIM_MAP_GAMMA}",
    )
    p.add_argument(
        "--image-hw", metavar="H,W",
        help="network input size, e.g. 160,320 (default: the preset's); no weight depends on it, so --init may come from another size",
    )
    p.add_argument("--init", metavar="CKPT", help="start from these weights (a .pt file, or a preset name for its shipped weights) instead of the random init")
    p.add_argument("--steps", type=int, default=2000, help="optimizer steps")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--grad-acc", type=int, default=5)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--weight-decay", type=float, default=1e-7)
    p.add_argument("--vehicle-pos-weight", type=float, default=POS_WEIGHT, help=f"BCE weight of vehicle cells (official {POS_WEIGHT})")
    p.add_argument("--seed", type=int, default=125)
    p.add_argument("--out", default="runs/train")
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--stop-at", type=int, default=0, help="end this invocation at this step (time-sliced jobs)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="CPU threads (0: torch default)")
    p.add_argument("--export", metavar="DST", help="write --out's latest weights as a float16 shipped checkpoint and exit")
    p.add_argument(
        "--calibrate", type=int, default=0, metavar="N",
        help="with --export: fit per-class logit offsets to the official thresholds on the next N training-stream frames",
    )
    return p.parse_args(argv)


def _run(argv: Sequence[str] | None) -> int:
    args = parse_args(argv)
    # imported once the arguments parsed: torch and the devkit cost seconds that --help need not pay
    from bevcar.training import calibrate_export, check_args, export_shipped, train  # noqa: PLC0415

    check_args(args)
    if args.export:
        meta = export_shipped(Path(args.out), Path(args.export))
        print(f"wrote {args.export}: {meta['note']}")
        if args.calibrate:
            meta = calibrate_export(Path(args.export), args.calibrate, args.threads)
            cal = meta["calibration"]
            for c in OUTPUT_CHANNELS:
                print(f"  {c}: logit offset {meta['logit_offsets'][c]:+.2f}, training-stream IoU "
                      f"{100 * cal['iou_before'][c]:.1f} -> {100 * cal['iou_after'][c]:.1f}")
        return 0
    if args.data == "nuscenes" and not args.dataroot:
        raise UsageError("--data nuscenes needs --dataroot (the folder holding the version folder)")
    last = train(args)
    print(json.dumps(last))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; bad input (options, checkpoints, datasets) prints one line and exits 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    raise SystemExit(main())
