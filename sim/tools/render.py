"""``python -m sim.tools.render``: write one check image per simulation step.

Why: a person must be able to see at a glance whether cameras, radar and ground truth agree. Each
PNG shows the six camera views (CAMERA_NAMES order, top row front, bottom row back), the BEV
target (map classes + vehicles) and the radar points over the BEV with the world's vehicle
footprints outlined. BEV panels are drawn forward-up (grid row 199 at the top), right to the right.

Usage::

    python -m sim.tools.render --scenario urban_grid --steps 20 --out /tmp/render
    python -m sim.tools.render --net my_city.net.xml --steps 20 --out /tmp/render  # any SUMO map
    python -m sim.tools.render --demo --steps 1 --out /tmp/render      # hand-built world, no SUMO
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    CAMERA_NAMES,
    DEFAULT_GRID,
    MAP_CLASSES,
    RADAR_FIELD_INDEX,
    BEVGrid,
    BEVTarget,
    SensorFrame,
    invert_rigid,
    transform_points,
)
from bevcontract.errors import UsageError, check_out_folder, out_path, run_cli
from scenarios import Scenario
from sim.frame_source import checked_scenario, net_scenario
from sim.sensors.camera import RigJitter
from sim.sensors.demo import advance_world, demo_world
from sim.sensors.gt import rasterize_target
from sim.sensors.rig import IMAGE_SIZES, SensorRig, SensorRigConfig
from sim.world.state import EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTRE_M, EGO_WIDTH_M, WorldState
from sim.world.sumo import SumoWorld

PROG = "python -m sim.tools.render"

_TILE_W, _TILE_H = 480, 270  # camera tiles shown at the native 16:9 aspect
_BEV_PX = 540
#: Display colours (RGB) of the map classes, painted in this order, then vehicles.
_MAP_COLOURS: dict[str, tuple[int, int, int]] = {
    "drivable_area": (105, 105, 110),
    "carpark_area": (150, 110, 70),
    "walkway": (190, 175, 140),
    "ped_crossing": (90, 200, 220),
    "stop_line": (230, 60, 60),
    "road_divider": (240, 200, 40),
    "lane_divider": (245, 245, 245),
}
_VEHICLE_COLOUR = (40, 110, 255)
_SWEEP_COLOURS = ((255, 60, 60), (255, 150, 40), (240, 220, 50), (120, 220, 80), (80, 180, 240))


# --- panels ---------------------------------------------------------------------------------------


def _label(
    img: NDArray[np.uint8], text: str, org: tuple[int, int] = (6, 18), scale: float = 0.5
) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def camera_grid(frame: SensorFrame) -> NDArray[np.uint8]:
    """(2 * 270, 3 * 480, 3) the six views (resized to 16:9 for display), labelled."""
    tiles = []
    for i, name in enumerate(CAMERA_NAMES):
        t = cv2.resize(frame.images[i], (_TILE_W, _TILE_H), interpolation=cv2.INTER_AREA)
        _label(t, name)
        tiles.append(t)
    return np.concatenate([np.concatenate(tiles[:3], 1), np.concatenate(tiles[3:], 1)], 0)


def _world_footprints_rowcol(
    world: WorldState, ego_T_ref: NDArray[np.float64], grid: BEVGrid
) -> list[NDArray[np.float64]]:
    """(4, 2) (row, col) footprint of every vehicle of the world in the grid."""
    ego_T_world = invert_rigid(np.asarray(world.ego.world_T_ego, dtype=np.float64))
    out = []
    for v in world.vehicles:
        c = v.corners_xy()
        pts = transform_points(ego_T_world, np.concatenate([c, np.zeros((4, 1))], 1))
        out.append(grid.ego_to_rowcol(pts, ego_T_ref))
    return out


def _to_display(rowcol: NDArray[np.float64], grid: BEVGrid) -> NDArray[np.float64]:
    """(N, 2) grid (row, col) -> (N, 2) display (x, y) pixels, forward up."""
    s = _BEV_PX / grid.X
    x = (rowcol[:, 1] + 0.5) * s
    y = (grid.Z - 0.5 - rowcol[:, 0]) * s
    return np.stack([x, y], 1)


def _ego_outline(
    frame: SensorFrame, grid: BEVGrid, world: WorldState | None
) -> NDArray[np.float64]:
    """Ego footprint (4, 2) in display pixels (box centre EGO_REAR_AXLE_TO_CENTRE_M ahead of the axle)."""
    length, width = (world.ego.length_m, world.ego.width_m) if world is not None else (EGO_LENGTH_M, EGO_WIDTH_M)
    cx = EGO_REAR_AXLE_TO_CENTRE_M
    c = np.array([[cx + length / 2, width / 2, 0], [cx + length / 2, -width / 2, 0],
                  [cx - length / 2, -width / 2, 0], [cx - length / 2, width / 2, 0]])  # fmt: skip
    return _to_display(grid.ego_to_rowcol(c, frame.ego_T_ref()), grid)


def bev_target_panel(target: BEVTarget | None, grid: BEVGrid = DEFAULT_GRID) -> NDArray[np.uint8]:
    """(540, 540, 3) colourised target: map classes, vehicles (blue), low-visibility (hatched)."""
    img = np.full((grid.Z, grid.X, 3), 30, np.uint8)
    if target is not None:
        for name, col in _MAP_COLOURS.items():
            img[target.map[MAP_CLASSES.index(name)] > 0] = col
        img[target.vehicle > 0] = _VEHICLE_COLOUR
        hatch = ((np.add.outer(np.arange(grid.Z), np.arange(grid.X)) // 2) % 2 == 0) & (
            target.valid == 0
        )
        img[hatch] = (255, 0, 255)
    img = cv2.resize(img[::-1], (_BEV_PX, _BEV_PX), interpolation=cv2.INTER_NEAREST)
    _label(img, "BEV target" if target is not None else "BEV target: none given")
    return img


def radar_panel(
    frame: SensorFrame,
    world: WorldState | None,
    target: BEVTarget | None,
    grid: BEVGrid = DEFAULT_GRID,
) -> NDArray[np.uint8]:
    """(540, 540, 3) radar returns over a faint BEV; colour = sweep (red keyframe ... blue oldest),
    ticks = compensated radial velocity (0.25 s), white outlines = the world's vehicle boxes."""
    base = np.full((grid.Z, grid.X, 3), 18, np.uint8)
    if target is not None:
        base[target.map[0] > 0] = (48, 48, 52)
        base[target.vehicle > 0] = (20, 50, 110)
    img = cv2.resize(base[::-1], (_BEV_PX, _BEV_PX), interpolation=cv2.INTER_NEAREST)
    # 10 m range rings around the reference camera
    ctr = _to_display(np.array([[grid.Z / 2 - 0.5, grid.X / 2 - 0.5]]), grid)[0]
    for r_m in (10, 20, 30, 40, 50):
        cv2.circle(
            img,
            (int(ctr[0]), int(ctr[1])),
            int(r_m / float(grid.voxel_size_m[0]) * _BEV_PX / grid.X),
            (45, 45, 45),
            1,
            cv2.LINE_AA,
        )
    ego = np.round(_ego_outline(frame, grid, world) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(img, [ego], (0, 200, 120), cv2.LINE_AA, shift=4)
    pts = frame.radar.points
    if len(pts):
        disp = _to_display(
            grid.ego_to_rowcol(pts[:, :3].astype(np.float64), frame.ego_T_ref()), grid
        )
        # velocity ticks: radar-frame compensated velocity rotated into the ego frame, 0.25 s long
        vel_r = np.stack(
            [
                pts[:, RADAR_FIELD_INDEX["vx_comp"]],
                pts[:, RADAR_FIELD_INDEX["vy_comp"]],
                np.zeros(len(pts)),
            ],
            1,
        ).astype(np.float64)
        R = frame.ego_T_radar[frame.radar.sensor.astype(int), :3, :3]
        vel_ego = np.einsum("nij,nj->ni", R, vel_r)
        tip = _to_display(grid.ego_to_rowcol(pts[:, :3] + 0.25 * vel_ego, frame.ego_T_ref()), grid)
        order = np.argsort(-frame.radar.sweep)  # oldest first, keyframe on top
        for i in order:
            col = _SWEEP_COLOURS[int(frame.radar.sweep[i]) % len(_SWEEP_COLOURS)]
            p = (int(np.rint(disp[i, 0])), int(np.rint(disp[i, 1])))
            q = (int(np.rint(tip[i, 0])), int(np.rint(tip[i, 1])))
            if p != q:
                cv2.line(img, p, q, col, 1, cv2.LINE_AA)
            cv2.circle(img, p, 2, col, -1, cv2.LINE_AA)
    if world is not None:  # outlines on top, so the points can be checked against the boxes
        for fp in _world_footprints_rowcol(world, frame.ego_T_ref(), grid):
            poly = np.round(_to_display(fp, grid) * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [poly], True, (235, 235, 235), 1, cv2.LINE_AA, shift=4)
    _label(img, f"radar: {len(pts)} returns, 5 sweeps (red = keyframe)")
    return img


def compose(
    frame: SensorFrame, target: BEVTarget | None, world: WorldState | None, title: str = ""
) -> NDArray[np.uint8]:
    """The full check image (RGB): cameras | BEV target | radar over BEV, with a title bar."""
    cams = camera_grid(frame)
    right = np.concatenate([bev_target_panel(target), radar_panel(frame, world, target)], 1)
    body = np.concatenate([cams, right], 1)
    bar = np.full((28, body.shape[1], 3), 0, np.uint8)
    _label(bar, title or frame.frame_id, (8, 20), 0.6)
    return np.concatenate([bar, body], 0)


def save_png(path: Path, rgb: NDArray[np.uint8]) -> None:
    """Write an RGB image as PNG (raises OSError naming the path on failure)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}; check that the folder is writable")


# --- CLI ------------------------------------------------------------------------------------------


def _worlds(args: argparse.Namespace, scn: Scenario | None) -> Iterator[WorldState]:
    """World states for the requested steps (demo world without a scenario, else SUMO)."""
    if scn is None:
        w0 = demo_world()
        for k in range(args.steps):
            yield advance_world(w0, 0.5 * k)  # 2 Hz, like nuScenes keyframes
        return
    sim = SumoWorld(scn)
    try:
        world = sim.reset(args.seed)
        for k in range(args.steps):
            if k > 0:
                if getattr(sim, "done", False):
                    print(f"episode ended after {k} steps", flush=True)
                    return
                world = sim.step()
            yield world
    finally:
        sim.close()


def _run(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument(
        "--scenario", help="scenario name (see scenarios.list_scenarios()) or YAML path"
    )
    ap.add_argument(
        "--net",
        metavar="NET.net.xml",
        help="any SUMO network: random background traffic and a random ego route on it",
    )
    ap.add_argument(
        "--demo", action="store_true", help="render the hand-built demo world instead (no SUMO)"
    )
    ap.add_argument("--steps", type=int, default=10, help="number of simulation steps to render")
    ap.add_argument("--every", type=int, default=1, help="write a PNG every K-th step")
    ap.add_argument("--out", required=True, type=out_path, help="output folder for step_XXXX.png")
    ap.add_argument(
        "--seed", type=int, default=0, help="episode seed (SUMO reset, radar noise, jitter)"
    )
    ap.add_argument(
        "--size", default="network", choices=sorted(IMAGE_SIZES), help="rendered image size"
    )
    ap.add_argument("--jitter", action="store_true", help="apply per-episode calibration jitter")
    args = ap.parse_args(argv)
    # every check before anything is written to --out
    chosen = [o for o, v in (("--demo", args.demo), ("--scenario", args.scenario), ("--net", args.net)) if v]
    if len(chosen) > 1:
        raise UsageError(f"give one of --scenario, --net and --demo, not both {' and '.join(chosen)}")
    if not chosen:
        ap.error("give --scenario NAME, --net FILE.net.xml or --demo (the hand-built world)")
    if args.steps < 1:
        raise UsageError(f"--steps must be >= 1, got {args.steps}")
    if args.every < 1:
        raise UsageError(f"--every must be >= 1, got {args.every}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    check_out_folder(args.out)
    scn: Scenario | None = None
    if args.net:
        scn = net_scenario(args.net)
    elif args.scenario:
        scn = checked_scenario(args.scenario)
    cfg = SensorRigConfig.named(args.size, jitter=RigJitter() if args.jitter else None)
    rig = SensorRig(cfg, episode_seed=args.seed)
    name = "demo" if scn is None else scn.name
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create --out {args.out}: {e.strerror}") from None
    for k, world in enumerate(_worlds(args, scn)):
        if k % args.every:
            continue
        frame = rig.render(
            world, f"{name}-{args.seed}-{k:05d}", np.random.default_rng([args.seed, k])
        )
        target = rasterize_target(world, frame.ego_T_ref())
        img = compose(
            frame,
            target,
            world,
            f"{name}  seed {args.seed}  step {k}  t={world.time_s:.1f}s  "
            f"{len(world.vehicles)} vehicles  ego {world.ego.speed_mps:.1f} m/s",
        )
        save_png(args.out / f"step_{k:04d}.png", img)
        print(f"wrote {args.out / f'step_{k:04d}.png'}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim.tools.render``; bad input prints one line and exits 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    sys.exit(main())
