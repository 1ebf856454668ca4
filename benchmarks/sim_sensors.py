"""Benchmark of the synthetic sensors: frames/s of six cameras + five radars on one core.

Targets: >= 10 frames/s at 448x896 (network) and >= 40 frames/s at 112x224
(tiny), cameras and radars together. Prints medians over ``--repeats`` frames of the demo world
made busier with extra traffic; pin to one core for the official figure, e.g.
``taskset -c 0 python benchmarks/sim_sensors.py``.

Usage::

    python benchmarks/sim_sensors.py [--repeats 30] [--sizes network,tiny] [--vehicles 30]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np

from sim.sensors.demo import DEMO_ROAD_HEADING_RAD, advance_world, demo_road_to_world, demo_world
from sim.sensors.rig import IMAGE_SIZES, SensorRig, SensorRigConfig
from sim.world.state import VehicleBox, WorldState


def busy_world(n_extra: int, seed: int = 0) -> WorldState:
    """The demo world plus ``n_extra`` cars spread over +-100 m of the four lanes."""
    w = demo_world()
    rng = np.random.default_rng(seed)
    extra = []
    for i in range(n_extra):
        lane = rng.integers(0, 4)
        t = (-5.25, -1.75, 1.75, 5.25)[lane]
        fwd = t < 0
        s = rng.uniform(-100, 100)
        h = DEMO_ROAD_HEADING_RAD + (0.0 if fwd else np.pi)
        xy = demo_road_to_world(s, t)
        sp = rng.uniform(5, 14)
        col = tuple(int(c) for c in rng.integers(20, 235, 3))
        extra.append(
            VehicleBox(
                f"x{i}",
                (float(xy[0]), float(xy[1])),
                0.0,
                float(h),
                4.5,
                1.85,
                1.5,
                (sp * np.cos(h), sp * np.sin(h)),
                "vehicle.car",
                col,
            )
        )
    return replace(w, vehicles=w.vehicles + tuple(extra))


def bench(size: str, repeats: int, n_vehicles: int) -> dict[str, float]:
    """Median seconds per frame for cameras, radar and the whole SensorRig.render."""
    h, wd = IMAGE_SIZES[size]
    rig = SensorRig(SensorRigConfig(width=wd, height=h))
    world = busy_world(n_vehicles)
    rig.render(world, "warmup", np.random.default_rng(0))  # texture + caches
    t_cam, t_radar, t_all = [], [], []
    for k in range(repeats):
        wk = advance_world(world, 0.1 * k)  # the ego moves: pose-dependent work is redone
        rng = np.random.default_rng(k)
        a = time.perf_counter()
        rig.cameras.render(wk)
        b = time.perf_counter()
        rig.radar.simulate(wk, rng)
        c = time.perf_counter()
        frame = rig.render(wk, f"b{k}", np.random.default_rng(k))
        d = time.perf_counter()
        t_cam.append(b - a)
        t_radar.append(c - b)
        t_all.append(d - c)
    return {
        "camera_s": float(np.median(t_cam)),
        "radar_s": float(np.median(t_radar)),
        "frame_s": float(np.median(t_all)),
        "radar_points": float(len(frame.radar)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument(
        "--sizes", default="network,tiny", help=f"comma-separated of {sorted(IMAGE_SIZES)}"
    )
    ap.add_argument("--vehicles", type=int, default=30, help="extra cars on top of the demo's 8")
    args = ap.parse_args()
    targets = {"network": 10.0, "tiny": 40.0, "native": 0.0}
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    print(
        f"sim sensors benchmark: {args.repeats} frames per size, {8 + args.vehicles} vehicles, {cores} usable core(s)"
    )
    for size in args.sizes.split(","):
        if size not in IMAGE_SIZES:
            raise SystemExit(f"unknown size {size!r}; use {sorted(IMAGE_SIZES)}")
        r = bench(size, args.repeats, args.vehicles)
        h, w = IMAGE_SIZES[size]
        fps = 1.0 / r["frame_s"]
        target = targets[size]
        verdict = (
            "no target"
            if target <= 0
            else f"target {target:.0f}, " + ("ok" if fps >= target else "BELOW TARGET")
        )
        print(
            f"{size:8s} {h}x{w}: cameras {1e3 * r['camera_s']:6.1f} ms  radar {1e3 * r['radar_s']:5.1f} ms  "
            f"frame {1e3 * r['frame_s']:6.1f} ms  -> {fps:6.1f} frames/s ({verdict}); "
            f"{r['radar_points']:.0f} radar points"
        )


if __name__ == "__main__":
    main()
