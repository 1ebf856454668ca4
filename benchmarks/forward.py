"""Forward latency and peak memory of every BEVCar config (batch 1, no grad), on both deformable
attention paths, plus forward+backward time per training sample for the small configs.

Each (config, path) runs in its own subprocess so its peak RSS (CPU) or peak allocated memory
(CUDA) is its own and ``BEVCAR_MSDA`` is set before the first attention. Prints cold (first
call: builds the per-rig geometry cache) and the median of warm calls, the reference / kernel
ratio, and the 1-minute load average before and after each run (the timings on a shared
machine are only comparable at similar load). It also prints the median process CPU seconds per
call: with ``--threads 1`` that is close to the wall time the same call takes on an idle core,
and it is far less sensitive to other processes than the wall time (a loaded 2-core machine
stretches the wall time several-fold but the CPU time only by cache and frequency effects).

    .venv/bin/python benchmarks/forward.py [--configs tiny,bevcar-resnet101] [--repeats 3]
        [--paths kernel,reference] [--train-configs tiny] [--threads 2] [--device cpu] [--batch 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

TARGETS_S = {"bevcar-dinov2": 20.0, "bevcar-resnet101": 10.0, "camera-only": 18.0, "tiny": 0.12, "tiny-camera-only": 0.12}
TRAIN_TARGETS_S = {"tiny": 0.5, "tiny-camera-only": 0.5}
OFFICIAL_S = {"bevcar-dinov2": 66.0, "bevcar-resnet101": 31.0, "camera-only": 63.0}
PEAK_LIMIT_GB = 4.0


def bench_frame():  # noqa: ANN201
    """A native 1600x900 frame with random images and 800 radar points (shared by the benchmarks)."""
    import numpy as np

    from bevcontract import RADAR_FIELDS, RadarPoints, SensorFrame, rig_cameras, rig_radars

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


def worker(name: str, repeats: int, device: str, threads: int, train: bool, batch_size: int = 1) -> dict:
    import numpy as np
    import torch

    from bevcontract import BEVTarget
    from bevcar.data.pipeline import collate, collate_targets
    from bevcar.network.config import get_config
    from bevcar.network.losses import bevcar_loss
    from bevcar.network.model import BEVCar
    from bevcar.predictor import batch_to_tensors

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = get_config(name)
    model = BEVCar(cfg).to(device)
    model.train(train)
    frame = bench_frame()
    batch = collate([frame] * batch_size, cfg.image_hw, model.grid, radar=cfg.use_radar)
    rgb, pix, cam0, radar = batch_to_tensors(batch, device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    veh = np.zeros((200, 200), np.uint8)
    veh[110:118, 95:100] = 1
    target = collate_targets([BEVTarget(veh, np.zeros((7, 200, 200), np.uint8), np.ones_like(veh))] * batch_size)
    tgt = {k: torch.from_numpy(v).to(device) for k, v in target.items()}

    def step() -> None:
        if train:
            loss, _ = bevcar_loss(model(rgb, pix, cam0, radar), tgt, model.ce_weight, model.fc_map_weight)
            model.zero_grad(set_to_none=True)
            loss.backward()
        else:
            with torch.no_grad():
                model(rgb, pix, cam0, radar)

    times, cpu = [], []
    for _ in range(repeats + 1):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        sync()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    if device.startswith("cuda"):
        peak_gb = torch.cuda.max_memory_allocated() / 2**30
    else:
        peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    per_sample = 1.0 / rgb.shape[0]
    return {"config": name, "cold_s": times[0] * per_sample, "warm_median_s": statistics.median(times[1:]) * per_sample,
            "cpu_median_s": statistics.median(cpu[1:]) * per_sample, "peak_gb": peak_gb}  # fmt: skip


def _run_worker(name: str, path: str, args: argparse.Namespace, train: bool) -> tuple[dict | None, str, float, float]:
    cmd = [sys.executable, __file__, "--worker", name, "--repeats", str(args.repeats),
           "--device", args.device, "--threads", str(args.threads), "--batch", str(args.batch)] + (["--train"] if train else [])  # fmt: skip
    env = {**os.environ, "BEVCAR_MSDA": path}
    load0 = os.getloadavg()[0]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    load1 = os.getloadavg()[0]
    if out.returncode != 0:
        return None, (out.stderr.strip().splitlines() or ["?"])[-1], load0, load1
    return json.loads(out.stdout.strip().splitlines()[-1]), "", load0, load1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="tiny,bevcar-resnet101,camera-only,bevcar-dinov2")
    ap.add_argument("--train-configs", default="tiny", help="configs also timed forward+backward ('' for none)")
    ap.add_argument("--paths", default="kernel,reference", help="BEVCAR_MSDA values to compare")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1, help="copies of the frame per call; times are per sample")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--train", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.repeats, args.device, args.threads, args.train, args.batch)))
        return 0
    paths = [p for p in args.paths.split(",") if p]
    print(f"threads {args.threads}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}, "
          f"repeats {args.repeats}, device {args.device}")  # fmt: skip
    print(f"{'config':18s} {'mode':7s} {'path':9s} {'cold s':>8s} {'median s':>9s} {'ratio':>6s} {'cpu s':>7s} {'peak GB':>8s} "
          f"{'target s':>9s} {'official s':>10s} {'load':>10s}")  # fmt: skip
    jobs = [(n, False) for n in args.configs.split(",") if n]
    jobs += [(n, True) for n in args.train_configs.split(",") if n]
    for name, train in jobs:
        medians: dict[str, float] = {}
        for path in paths:
            r, err, load0, load1 = _run_worker(name, path, args, train)
            mode = "train" if train else "infer"
            if r is None:
                print(f"{name:18s} {mode:7s} {path:9s} failed: {err}")
                continue
            medians[path] = r["warm_median_s"]
            ratio = medians[path] / medians[paths[0]] if paths[0] in medians else float("nan")
            target = (TRAIN_TARGETS_S if train else TARGETS_S).get(name, float("nan"))
            flag = "  PEAK>4GB" if r["peak_gb"] >= PEAK_LIMIT_GB else ""
            print(
                f"{name:18s} {mode:7s} {path:9s} {r['cold_s']:8.2f} {r['warm_median_s']:9.3f} {ratio:6.2f} "
                f"{r['cpu_median_s']:7.3f} {r['peak_gb']:8.2f} {target:9.2f} {OFFICIAL_S.get(name, float('nan')) if not train else float('nan'):10.1f} "
                f"{load0:4.1f}->{load1:4.1f}{flag}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
