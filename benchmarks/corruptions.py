"""Cost per frame of every registered corruption (default: severity 3, 6 x 448 x 896, demo frame).

    python benchmarks/corruptions.py [--repeats 7] [--severity 3] [--height 448 --width 896]
                                     [--threads 1] [--only rain,fog]

Prints median and minimum wall time in ms over the repeats (after one warm-up call) and the budget
(docs/corruptions.md, "Cost budget"): <= 2 ms for radar, <= 300 ms for the inherently heavy
algorithms (Poisson noise, weather textures, blur kernels, lens layers, composites of them),
<= 100 ms for the rest. OpenCV runs single-threaded by default, like one data-loader worker.
On a shared machine the minimum is the better estimate of the uncontended cost.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bevcontract import RadarPoints
from corruptions import all_corruptions
from corruptions.demo_frame import demo_sequence

#: Corruptions that are inherently heavy (target 300 ms instead of 100 ms; docs/corruptions.md).
HEAVY = {
    "low_light",
    "rain",
    "snow",
    "fog_plasma",
    "motion_blur",
    "ego_motion_blur",
    "lens_dirt",
    "lens_water",
    "night_rain",
    "night_fog",
    "snow_multimodal",
    "rain_multimodal",
}


def target_ms(name: str, group: str) -> float:
    """The per-frame budget for a corruption (docs/corruptions.md, "Cost budget")."""
    if group == "radar":
        return 2.0
    return 300.0 if name in HEAVY else 100.0


def densify(radar: RadarPoints, n: int) -> RadarPoints:
    """``n`` returns made by repeating the cloud with 0.3 m jitter (same sensors and sweeps)."""
    if len(radar) == 0:
        return radar
    idx = np.arange(n) % len(radar)
    pts = radar.points[idx].copy()
    pts[:, :2] += np.random.default_rng(0).normal(0.0, 0.3, (n, 2)).astype(np.float32)
    return RadarPoints(pts, radar.sensor[idx], radar.sweep[idx])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--severity", type=int, default=3)
    ap.add_argument("--height", type=int, default=448)
    ap.add_argument("--width", type=int, default=896)
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (default 1)")
    ap.add_argument("--only", default="", help="comma-separated names")
    ap.add_argument(
        "--radar-points",
        type=int,
        default=2000,
        help="densify the demo radar cloud to this many points (nuScenes-like load; 0 = as built)",
    )
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)
    seq = demo_sequence(4, args.height, args.width)
    frame, history = seq[-1], tuple(reversed(seq[:-1]))
    if args.radar_points:
        frame = frame.replace(radar=densify(frame.radar, args.radar_points))
    only = {n for n in args.only.split(",") if n}
    print(
        f"frame: 6 x {args.height} x {args.width}, {len(frame.radar)} radar points, "
        f"severity {args.severity}, "
        f"cv2 threads {args.threads}, {args.repeats} repeats"
    )
    print(f"{'corruption':24s} {'group':15s} {'median ms':>10s} {'min ms':>8s} {'target':>7s}  ok")
    n_over = 0
    for c in all_corruptions():
        if only and c.name not in only:
            continue
        c(frame, args.severity, seed=0, history=history)  # warm-up (caches, first-call costs)
        times = []
        for r in range(args.repeats):
            t0 = time.perf_counter()
            c(frame, args.severity, seed=r, history=history)
            times.append((time.perf_counter() - t0) * 1e3)
        med, best = statistics.median(times), min(times)
        tgt = target_ms(c.name, c.group)
        ok = med <= tgt
        n_over += not ok
        print(
            f"{c.name:24s} {c.group:15s} {med:10.2f} {best:8.2f} {tgt:7.0f}  "
            f"{'yes' if ok else 'NO'}"
        )
    print(f"{n_over} over target (by median)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
