"""Benchmark the SUMO world: step time with ~300 vehicles and GT rasterisation time per frame.

Run: ``python benchmarks/sim_world.py [--vehicles 300] [--steps 300]``. Prints medians (and p90)
of wall time (and, for the step, process CPU time, which a busy shared machine inflates less):
* ``sumo step``: ``SumoWorld.step()`` end to end (libsumo step + reading every vehicle into
  VehicleBoxes + ego collision checks), target <= 5 ms at 300 vehicles;
* ``libsumo.simulationStep`` alone, for reference;
* ``gt``: ``rasterize_target`` per frame (7 map layers + vehicles + visibility), in total and split.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np


def fmt(x: list[float]) -> str:
    """Median and 90th percentile of timings in ms."""
    return f"median {np.median(x):6.2f} ms  p90 {np.percentile(x, 90):6.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--vehicles", type=int, default=300, help="target number of vehicles in the network"
    )
    parser.add_argument("--steps", type=int, default=300, help="measured steps")
    parser.add_argument("--gt-frames", type=int, default=100, help="measured GT frames")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import libsumo

    from bevcontract import REF_CAMERA_INDEX, rig_cameras
    from scenarios import DemandSpec, load_scenario
    from sim.world.sumo import SumoWorld

    base = load_scenario("urban_grid")
    scn = base.with_(
        name="bench_urban_grid",
        duration_s=3600.0,
        demand=DemandSpec(
            period_s=0.35,
            initial_vehicles=args.vehicles,
            fringe_factor=2.0,
            vehicle_mix=base.demand.vehicle_mix,
        ),
        ego=base.ego.__class__(random_route_m=3000.0),
    )
    ego_T_ref = rig_cameras()[1][REF_CAMERA_INDEX]
    with SumoWorld(scn) as world:
        state = world.reset(args.seed)
        while len(state.vehicles) < args.vehicles and state.time_s < 120.0:
            state = world.step()
        print(f"warm-up: {state.time_s:.1f} s simulated, {len(state.vehicles)} vehicles")
        step_ms, step_cpu_ms, raw_ms, counts, states = [], [], [], [], []
        for i in range(args.steps):
            t0, c0 = time.perf_counter(), time.process_time()
            state = world.step()
            step_ms.append((time.perf_counter() - t0) * 1e3)
            step_cpu_ms.append((time.process_time() - c0) * 1e3)
            counts.append(len(state.vehicles))
            if i % max(1, args.steps // args.gt_frames) == 0:
                states.append(state)
        # Raw libsumo step for reference (same simulation, no state reading).
        for _ in range(50):
            t0 = time.perf_counter()
            libsumo.simulationStep()
            raw_ms.append((time.perf_counter() - t0) * 1e3)
        if not world.done:
            world.step()

    print(
        f"vehicles during measurement: median {int(np.median(counts))} (min {min(counts)}, max {max(counts)})"
    )
    print(f"sumo step (SumoWorld.step, {len(step_ms)} steps): {fmt(step_ms)}")
    print(f"  same, process CPU time (robust to a busy machine): {fmt(step_cpu_ms)}")
    print(f"libsumo.simulationStep alone:            {fmt(raw_ms)}")
    _bench_gt("urban_grid, 300 vehicles", states, ego_T_ref)
    # A dense motorway jam puts many more vehicles (and occluders) inside the 100 m x 100 m grid.
    with SumoWorld(load_scenario("stop_and_go")) as world:
        state = world.reset(args.seed)
        dense = []
        for i in range(400):
            state = world.step()
            if i % 4 == 0:
                dense.append(state)
    _bench_gt("stop_and_go jam", dense, ego_T_ref)


def _bench_gt(label: str, states: list[Any], ego_T_ref: np.ndarray) -> None:
    """Time rasterize_target (and its map / visibility parts) over ``states``."""
    from sim.sensors.gt import rasterize_map, rasterize_target, vehicle_visibility

    gt_ms, map_ms, vis_ms, in_grid = [], [], [], []
    for s in states:
        world_T_ref = s.ego.world_T_ego @ ego_T_ref
        t0 = time.perf_counter()
        rasterize_target(s, ego_T_ref)
        gt_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        rasterize_map(s.static_map, world_T_ref)
        map_ms.append((time.perf_counter() - t0) * 1e3)
        centre = world_T_ref[:2, 3]
        near = [v for v in s.vehicles if np.hypot(*(np.asarray(v.centre_xy_m) - centre)) < 75.0]
        t0 = time.perf_counter()
        vehicle_visibility(s, near)
        vis_ms.append((time.perf_counter() - t0) * 1e3)
        in_grid.append(len(near))
    n_near = int(np.median(in_grid))
    print(f"gt rasterize_target, {label} ({len(gt_ms)} frames, median {n_near} vehicles near):")
    print(f"  total:       {fmt(gt_ms)}")
    print(f"  map layers:  {fmt(map_ms)}")
    print(f"  visibility:  {fmt(vis_ms)}")


if __name__ == "__main__":
    main()
