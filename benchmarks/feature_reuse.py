"""Speed-up of reusing image features across radar-only corruptions (as bevcar.robustness does).

For one frame and K radar-only corruptions, compare (a) K full forwards with (b) one image
encoding plus K ``forward_from_features`` calls, in the same process and run; prints both
medians and their ratio, and checks the outputs are identical.

    .venv/bin/python benchmarks/feature_reuse.py --config bevcar-dinov2 --corruptions 4
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from forward import bench_frame  # noqa: E402  (sibling benchmark script)

# Run as a script, this folder comes first on sys.path and its corruptions.py (the corruption
# benchmark) would shadow the corruptions package.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import torch

from bevcar.network.config import get_config
from bevcar.predictor import batch_to_tensors
from bevcar.network.model import BEVCar
from bevcar.data.pipeline import collate

RADAR_ONLY = ("radar_dropout", "radar_position_noise", "radar_ghosts", "radar_outage", "radar_rcs_noise", "radar_range_loss")


def main() -> None:
    from corruptions import apply

    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="bevcar-dinov2")
    ap.add_argument("--corruptions", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = BEVCar(get_config(args.config)).eval()
    clean = bench_frame()
    frames = [apply(clean, RADAR_ONLY[i % len(RADAR_ONLY)], 3, seed=0) for i in range(args.corruptions)]
    batches = [batch_to_tensors(collate([f], model.config.image_hw, model.grid)) for f in frames]
    with torch.no_grad():
        model(*batches[0])  # warm the per-rig geometry cache for both paths
        full_t, reuse_t = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            full = [model(*b) for b in batches]
            full_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            feats = model.encode_images(batches[0][0])
            reuse = [model.forward_from_features(feats, b[1], b[2], b[3]) for b in batches]
            reuse_t.append(time.perf_counter() - t0)
    same = all(torch.equal(a, b) for a, b in zip(full, reuse))
    f, r = statistics.median(full_t), statistics.median(reuse_t)
    print(f"{args.config}: {args.corruptions} radar-only corruptions, 1 frame")
    print(f"  recompute every forward : {f:8.2f} s")
    print(f"  reuse image features    : {r:8.2f} s")
    print(f"  speed-up                : {f / r:8.2f} x   (outputs identical: {same})")


if __name__ == "__main__":
    main()
