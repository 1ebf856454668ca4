"""Forward latency and peak memory of every BEVCar config (batch 1, no grad).

Each config runs in its own subprocess so its peak RSS (CPU) or peak allocated memory (CUDA) is
its own. Prints cold (first call: builds the per-rig geometry cache) and the median of warm calls.

    .venv/bin/python benchmarks/forward.py [--configs tiny,bevcar-resnet101] [--repeats 3] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

TARGETS_S = {"bevcar-dinov2": 25.0, "bevcar-resnet101": 10.0, "camera-only": 22.0, "tiny": 0.3, "tiny-camera-only": 0.3}
OFFICIAL_S = {"bevcar-dinov2": 66.0, "bevcar-resnet101": 31.0, "camera-only": 63.0}


def bench_frame():  # noqa: ANN201
    """A native 1600x900 frame with random images and 800 radar points (shared by the benchmarks)."""
    import numpy as np

    from bevcar.contract import RADAR_FIELDS, RadarPoints, SensorFrame, rig_cameras, rig_radars

    rng = np.random.default_rng(0)
    K, E = rig_cameras(1600, 900)
    n = 800
    pts = np.zeros((n, len(RADAR_FIELDS)), np.float32)
    pts[:, :2] = rng.uniform(-45, 45, (n, 2))
    pts[:, 2] = rng.uniform(0.2, 1.5, n)
    pts[:, 5] = rng.uniform(-5, 25, n)
    return SensorFrame(
        images=rng.integers(0, 256, (6, 900, 1600, 3), dtype=np.uint8), pix_T_cam=K, ego_T_cam=E,
        radar=RadarPoints(pts, rng.integers(0, 5, n).astype(np.int8), np.zeros(n, np.int8)),
        ego_T_radar=rig_radars(), world_T_ego=np.eye(4), timestamp_us=0, frame_id="bench",
        meta={"scene": "bench"},
    )  # fmt: skip


def worker(name: str, repeats: int, device: str, threads: int) -> dict:
    import torch

    from bevcar.network.config import get_config
    from bevcar.predictor import batch_to_tensors
    from bevcar.network.model import BEVCar
    from bevcar.data.pipeline import collate

    torch.set_num_threads(threads)
    cfg = get_config(name)
    model = BEVCar(cfg).eval().to(device)
    frame = bench_frame()
    batch = collate([frame], cfg.image_hw, model.grid, radar=cfg.use_radar)
    rgb, pix, cam0, radar = batch_to_tensors(batch, device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    times = []
    with torch.no_grad():
        for _ in range(repeats + 1):
            sync()
            t0 = time.perf_counter()
            model(rgb, pix, cam0, radar)
            sync()
            times.append(time.perf_counter() - t0)
    if device.startswith("cuda"):
        peak_gb = torch.cuda.max_memory_allocated() / 2**30
    else:
        peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {"config": name, "cold_s": times[0], "warm_median_s": statistics.median(times[1:]), "peak_gb": peak_gb}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="tiny,bevcar-resnet101,camera-only,bevcar-dinov2")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.repeats, args.device, args.threads)))
        return 0
    print(f"{'config':18s} {'cold s':>8s} {'warm median s':>14s} {'peak GB':>8s} {'target s':>9s} {'official s':>10s}")
    for name in args.configs.split(","):
        cmd = [sys.executable, __file__, "--worker", name, "--repeats", str(args.repeats),
               "--device", args.device, "--threads", str(args.threads)]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{name:18s} failed: {out.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{name:18s} {r['cold_s']:8.2f} {r['warm_median_s']:14.3f} {r['peak_gb']:8.2f} "
            f"{TARGETS_S.get(name, float('nan')):9.2f} {OFFICIAL_S.get(name, float('nan')):10.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
