"""Ground-truth BEV targets from a WorldState, rasterised the way BEVCar's nuScenes GT is made.

* Map layers (``fetch_nusc_map2`` / devkit ``get_map_mask``): a 100 m x 100 m patch centred on
  the reference camera and rotated by the heading of the camera's x axis on the ground, so
  rows grow with camera-forward and columns with camera-right. Polygon vertices are rounded to
  pixels and filled one polygon at a time (cv2 would XOR overlapping polygons filled in one
  call); dividers are ``cv2.polylines`` with truncated vertices, 2 px (1 m) thick.
* Vehicles (``get_seg_bev``): every box goes to the reference camera frame in 3-D, the top face
  is taken, its (x_mem, z_mem) corners are truncated to int and filled with ``cv2.fillPoly``.
  By default the top face is used in its true cyclic order; ``official_corner_order=True``
  reproduces BEVCar's sort-by-camera-y order (which can give "bow-tie" quadrilaterals).
* Visibility: the fraction of sample points on each box (a 3 x 2 footprint grid at two heights)
  seen by at least one camera (inside its image, line of sight not blocked by another box in a
  2.5-D ray test; radars optional), binned like nuScenes (1: 0-40 %, 2: 40-60 %, 3: 60-80 %,
  4: 80-100 %). ``valid`` is 0 over boxes of level 1.

Only geometry near the ego is transformed (per-polygon bounding boxes are indexed once per map).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    DEFAULT_GRID,
    MAP_CLASSES,
    BEVGrid,
    BEVTarget,
    invert_rigid,
    rig_cameras,
    rig_radars,
)
from sim.world.state import StaticMap, VehicleBox, WorldState

_LINE_CLASSES = ("road_divider", "lane_divider")
#: nuScenes visibility bin edges (fraction visible): level = 1 + number of edges <= fraction.
VISIBILITY_EDGES: tuple[float, float, float] = (0.4, 0.6, 0.8)
#: Sample grid on each box for visibility: (along length, across width, heights as fraction).
_SAMPLES_LW: tuple[int, int] = (3, 2)
_SAMPLE_HEIGHTS: tuple[float, ...] = (0.3, 0.85)
_IMAGE_WH: tuple[int, int] = (1600, 900)


@dataclass
class _Layer:
    """One map class flattened for fast culling: all vertices, per-item lengths and bounding boxes."""

    verts: NDArray[np.float64]  # (N, 2)
    lengths: NDArray[np.int64]  # (M,)
    bbox: NDArray[np.float64]  # (M, 4) xmin, ymin, xmax, ymax


def _layer(items: tuple[NDArray[np.float64], ...]) -> _Layer:
    if not items:
        return _Layer(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 4)))
    verts = np.concatenate([np.asarray(p, dtype=np.float64)[:, :2] for p in items])
    lengths = np.array([len(p) for p in items], dtype=np.int64)
    bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in items])
    return _Layer(verts, lengths, bbox)


# StaticMap holds arrays (unhashable), so index it by identity and keep the object alive with it.
_INDEX: dict[int, tuple[StaticMap, dict[str, _Layer]]] = {}
_INDEX_MAX = 8


def _map_index(smap: StaticMap) -> dict[str, _Layer]:
    hit = _INDEX.get(id(smap))
    if hit is not None and hit[0] is smap:
        return hit[1]
    layers = {name: _layer(getattr(smap, name)) for name in MAP_CLASSES}
    if len(_INDEX) >= _INDEX_MAX:
        _INDEX.pop(next(iter(_INDEX)))
    _INDEX[id(smap)] = (smap, layers)
    return layers


def _patch_frame(
    world_T_ref: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(centre (2,), right (2,), forward (2,)) of the map patch: camera position and x-axis heading."""
    centre = world_T_ref[:2, 3]
    right = world_T_ref[:2, 0].copy()
    n = float(np.hypot(*right))
    right = right / n if n > 1e-9 else np.array([1.0, 0.0])
    forward = np.array([-right[1], right[0]])
    return centre, right, forward


def rasterize_map(
    smap: StaticMap, world_T_ref: NDArray[np.float64], grid: BEVGrid = DEFAULT_GRID
) -> NDArray[np.uint8]:
    """(7, Z, X) uint8 map masks in MAP_CLASSES order for the reference camera pose ``world_T_ref``."""
    out = np.zeros((len(MAP_CLASSES), grid.Z, grid.X), dtype=np.uint8)
    centre, right, forward = _patch_frame(np.asarray(world_T_ref, dtype=np.float64))
    size = grid.voxel_size_m
    lo_x, lo_z = grid.min_m[0], grid.min_m[2]
    hi_x, hi_z = grid.max_m[0], grid.max_m[2]
    reach = math.hypot(max(abs(lo_x), abs(hi_x)), max(abs(lo_z), abs(hi_z))) + 1.0
    rot = np.stack([right, forward], axis=1)  # world offset @ rot -> (right_m, forward_m)
    for ch, name in enumerate(MAP_CLASSES):
        layer = _map_index(smap)[name]
        if not len(layer.lengths):
            continue
        b = layer.bbox
        sel = (
            (b[:, 0] <= centre[0] + reach)
            & (b[:, 2] >= centre[0] - reach)
            & (b[:, 1] <= centre[1] + reach)
            & (b[:, 3] >= centre[1] - reach)
        )
        if not sel.any():
            continue
        vmask = np.repeat(sel, layer.lengths)
        local = (layer.verts[vmask] - centre) @ rot
        # Devkit pixel coordinates: (metres - lower bound) / cell, i.e. mem + 0.5.
        pix = np.empty_like(local)
        pix[:, 0] = (local[:, 0] - lo_x) / size[0]
        pix[:, 1] = (local[:, 1] - lo_z) / size[2]
        # Lines: truncated vertices, as the devkit's mask_for_lines; polygons: rounded. Converted
        # for all items at once, then cut into per-item views.
        line = name in _LINE_CLASSES
        pix_i = pix.astype(np.int32) if line else np.round(pix).astype(np.int32)
        ends = np.cumsum(layer.lengths[sel]).tolist()
        pieces = [pix_i[a:b] for a, b in zip([0, *ends[:-1]], ends)]
        canvas = out[ch]
        if line:
            cv2.polylines(canvas, pieces, False, 1, thickness=2)
        else:
            for p in pieces:
                cv2.fillPoly(canvas, [p], 1)
    return out


def _box_corners_3d(boxes: list[VehicleBox]) -> NDArray[np.float64]:
    """(V, 8, 3) world corners: top face FL, FR, RR, RL then the bottom face in the same order."""
    ctr = np.array([b.centre_xy_m for b in boxes], dtype=np.float64)
    yaw = np.array([b.heading_rad for b in boxes])
    hl = np.array([b.length_m for b in boxes]) / 2.0
    hw = np.array([b.width_m for b in boxes]) / 2.0
    z0 = np.array([b.z_m for b in boxes])
    z1 = z0 + np.array([b.height_m for b in boxes])
    c, s = np.cos(yaw), np.sin(yaw)
    sl = np.array([1.0, 1.0, -1.0, -1.0])
    sw = np.array([1.0, -1.0, -1.0, 1.0])
    x = ctr[:, :1] + c[:, None] * hl[:, None] * sl - s[:, None] * hw[:, None] * sw
    y = ctr[:, 1:] + s[:, None] * hl[:, None] * sl + c[:, None] * hw[:, None] * sw
    top = np.stack([x, y, np.repeat(z1[:, None], 4, 1)], axis=-1)
    bot = np.stack([x, y, np.repeat(z0[:, None], 4, 1)], axis=-1)
    return np.concatenate([top, bot], axis=1)


def _footprints_rowcol(
    corners_ref: NDArray[np.float64], grid: BEVGrid, official: bool
) -> NDArray[np.int32]:
    """(V, 4, 2) int32 (col, row) = (x_mem, z_mem) of each box's top face, truncated."""
    m = grid.mem_T_ref()
    mem = corners_ref @ m[:3, :3].T + m[:3, 3]  # (V, 8, 3) in (x, y, z) mem
    if official:
        order = np.argsort(corners_ref[..., 1], axis=1, kind="stable")[:, :4]  # smallest camera y
        order = order[:, [0, 1, 3, 2]]
        top = mem[np.arange(len(mem))[:, None], order]
    else:
        top = mem[:, :4]
    return np.stack([top[..., 0], top[..., 2]], axis=-1).astype(np.int32)


@lru_cache(maxsize=4)
def _default_sensors(
    include_radars: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    pix_T_cam, ego_T_cam = rig_cameras(*_IMAGE_WH)
    cam_T_ego = np.stack([invert_rigid(e) for e in ego_T_cam])
    origins = ego_T_cam[:, :3, 3]
    if include_radars:
        origins = np.concatenate([origins, rig_radars()[:, :3, 3]])
    return pix_T_cam, cam_T_ego, origins


def _in_camera_view(
    pts_ego: NDArray[np.float64], pix_T_cam: NDArray[np.float64], cam_T_ego: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """(C, N) whether each ego-frame point projects inside each camera's image."""
    cam = np.einsum("cij,nj->cni", cam_T_ego[:, :3, :3], pts_ego) + cam_T_ego[:, None, :3, 3]
    z = cam[..., 2]
    zs = np.maximum(z, 1e-4)
    u = pix_T_cam[:, None, 0, 0] * cam[..., 0] / zs + pix_T_cam[:, None, 0, 2]
    v = pix_T_cam[:, None, 1, 1] * cam[..., 1] / zs + pix_T_cam[:, None, 1, 2]
    return (z > 0.1) & (u >= 0) & (u < _IMAGE_WH[0]) & (v >= 0) & (v < _IMAGE_WH[1])


def _rays_blocked(
    src: NDArray[np.float64], dst: NDArray[np.float64], occ: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """(P, S, M) whether segments src[s] -> dst[p, m] pass through occluder box p (2.5-D slab test).

    ``src`` (S, 3) and ``dst`` (P, M, 3) are world points; ``occ`` (P, 7) holds each pair's
    occluder as (cx, cy, cos, sin, half_length, half_width, top_z). A ray is blocked when it
    crosses the box footprint below the box top (the ground is the bottom).
    """
    cx, cy, c, s, hl, hw, top = (occ[:, k : k + 1] for k in range(7))  # each (P, 1)
    sdx, sdy = src[None, :, 0] - cx, src[None, :, 1] - cy  # (P, S)
    sx, sy = c * sdx + s * sdy, -s * sdx + c * sdy
    ddx, ddy = dst[..., 0] - cx, dst[..., 1] - cy  # (P, M)
    px, py = c * ddx + s * ddy, -s * ddx + c * ddy
    sx, sy, sz = sx[:, :, None], sy[:, :, None], src[None, :, 2, None]  # (P, S, 1)
    dx, dy, dz = px[:, None, :] - sx, py[:, None, :] - sy, dst[:, None, :, 2] - sz  # (P, S, M)
    hl, hw, top = hl[:, :, None], hw[:, :, None], top[:, :, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx1, tx2 = (-hl - sx) / dx, (hl - sx) / dx
        ty1, ty2 = (-hw - sy) / dy, (hw - sy) / dy
    # A ray parallel to a slab is inside it for all t or for none.
    inx, iny = np.abs(sx) <= hl, np.abs(sy) <= hw
    tx_lo = np.where(dx == 0, np.where(inx, -np.inf, np.inf), np.minimum(tx1, tx2))
    tx_hi = np.where(dx == 0, np.where(inx, np.inf, -np.inf), np.maximum(tx1, tx2))
    ty_lo = np.where(dy == 0, np.where(iny, -np.inf, np.inf), np.minimum(ty1, ty2))
    ty_hi = np.where(dy == 0, np.where(iny, np.inf, -np.inf), np.maximum(ty1, ty2))
    t0 = np.maximum(np.maximum(tx_lo, ty_lo), 0.0)
    t1 = np.minimum(np.minimum(tx_hi, ty_hi), 1.0)
    z_low = sz + dz * np.where(dz < 0, t1, t0)  # lowest ray height inside the footprint
    return (t0 < t1) & (z_low < top)


def _box_params(boxes: list[VehicleBox]) -> NDArray[np.float64]:
    """(N, 7) occluder parameters (cx, cy, cos, sin, half_length, half_width, top_z)."""
    return np.array(
        [
            (
                b.centre_xy_m[0],
                b.centre_xy_m[1],
                math.cos(b.heading_rad),
                math.sin(b.heading_rad),
                b.length_m / 2,
                b.width_m / 2,
                b.z_m + b.height_m,
            )
            for b in boxes
        ],
        dtype=np.float64,
    ).reshape(-1, 7)


def vehicle_visibility(
    world: WorldState,
    boxes: list[VehicleBox] | None = None,
    *,
    include_radars: bool = False,
    occluder_range_m: float = 90.0,
) -> NDArray[np.int64]:
    """nuScenes-style visibility level (1..4) of each box (default: all of ``world.vehicles``).

    A sample point counts as visible when some camera sees it inside its image with a free line of
    sight (other vehicles block it in a 2.5-D ray test; the target itself does not), or, with
    ``include_radars``, when some radar has a free line of sight.
    """
    boxes = list(world.vehicles) if boxes is None else boxes
    if not boxes:
        return np.zeros(0, dtype=np.int64)
    pix_T_cam, cam_T_ego, origins_ego = _default_sensors(include_radars)
    world_T_ego = world.ego.world_T_ego
    ego_T_world = invert_rigid(world_T_ego)
    src = origins_ego @ world_T_ego[:3, :3].T + world_T_ego[:3, 3]  # (S, 3)
    n_cam = cam_T_ego.shape[0]
    ego_xy = world_T_ego[:2, 3]

    # Sample points (T, M, 3): a footprint grid at a few heights on every target box.
    fl, fw = _SAMPLES_LW
    gl, gw, gh = np.meshgrid(
        (np.arange(fl) + 0.5) / fl - 0.5,
        (np.arange(fw) + 0.5) / fw - 0.5,
        np.array(_SAMPLE_HEIGHTS),
        indexing="ij",
    )
    gl, gw, gh = gl.ravel(), gw.ravel(), gh.ravel()
    tp = _box_params(boxes)
    length, width = 2 * tp[:, 4:5], 2 * tp[:, 5:6]
    lx, wy = gl[None] * length, gw[None] * width
    z0 = np.array([b.z_m for b in boxes])[:, None]
    pts = np.stack(
        [
            tp[:, 0:1] + tp[:, 2:3] * lx - tp[:, 3:4] * wy,
            tp[:, 1:2] + tp[:, 3:4] * lx + tp[:, 2:3] * wy,
            z0 + gh[None] * (tp[:, 6:7] - z0),
        ],
        axis=-1,
    )
    n_t, n_m = pts.shape[:2]
    pts_ego = pts.reshape(-1, 3) @ ego_T_world[:3, :3].T + ego_T_world[:3, 3]
    seen = np.ones((n_t, src.shape[0], n_m), dtype=bool)
    seen[:, :n_cam] = (
        _in_camera_view(pts_ego, pix_T_cam, cam_T_ego).reshape(n_cam, n_t, n_m).transpose(1, 0, 2)
    )

    # Occluder candidates per target: nearer than the target and overlapping its bearing sector.
    occl = [
        v
        for v in world.vehicles
        if math.hypot(v.centre_xy_m[0] - ego_xy[0], v.centre_xy_m[1] - ego_xy[1]) < occluder_range_m
    ]
    if occl:
        op = _box_params(occl)
        o_xy, t_xy = op[:, :2] - ego_xy, tp[:, :2] - ego_xy
        o_r, t_r = np.hypot(o_xy[:, 0], o_xy[:, 1]), np.hypot(t_xy[:, 0], t_xy[:, 1])
        o_half, t_half = np.hypot(op[:, 4], op[:, 5]), np.hypot(tp[:, 4], tp[:, 5])
        margin = 2.5  # sensors sit up to ~2.5 m from the rear axle
        o_ang = np.arcsin(np.minimum(1.0, (o_half + margin) / np.maximum(o_r, 1e-3)))
        t_ang = np.arcsin(np.minimum(1.0, (t_half + margin) / np.maximum(t_r, 1e-3)))
        dang = np.abs(
            (
                np.arctan2(o_xy[None, :, 1], o_xy[None, :, 0])
                - np.arctan2(t_xy[:, None, 1], t_xy[:, None, 0])
                + np.pi
            )
            % (2 * np.pi)
            - np.pi
        )
        cand = (o_r[None] < t_r[:, None] + o_half[None]) & (dang < t_ang[:, None] + o_ang[None])
        same = np.zeros(cand.shape, dtype=bool)  # a box never occludes itself
        index = {o.vid: j for j, o in enumerate(occl)}
        for i, b in enumerate(boxes):
            j = index.get(b.vid)
            if j is not None:
                same[i, j] = True
        ti, oi = np.nonzero(cand & ~same)
        if len(ti):
            blocked = _rays_blocked(src, pts[ti], op[oi])  # (P, S, M)
            any_block = np.zeros_like(seen)
            np.logical_or.at(any_block, ti, blocked)
            seen &= ~any_block
    frac = seen.any(axis=1).mean(axis=1)
    return 1 + np.searchsorted(np.array(VISIBILITY_EDGES), frac, side="right")


def rasterize_target(
    world: WorldState,
    ego_T_ref: NDArray[np.floating],
    grid: BEVGrid = DEFAULT_GRID,
    *,
    official_corner_order: bool = False,
    include_radars: bool = False,
    with_visibility: bool = True,
) -> BEVTarget:
    """The BEVCar ground truth of ``world`` in the grid of the reference camera ``ego_T_ref``.

    ``ego_T_ref`` is ``frame.ego_T_cam[REF_CAMERA_INDEX]`` (CAM_FRONT). Vehicles are all
    ``vehicle.*`` boxes except the ego; without ``with_visibility`` every box gets level 4.
    """
    ego_T_ref = np.asarray(ego_T_ref, dtype=np.float64)
    world_T_ref = world.ego.world_T_ego @ ego_T_ref
    map_masks = rasterize_map(world.static_map, world_T_ref, grid)
    vehicle = np.zeros((grid.Z, grid.X), dtype=np.uint8)
    valid = np.ones((grid.Z, grid.X), dtype=np.uint8)
    visibility = np.zeros((grid.Z, grid.X), dtype=np.uint8)

    cam_xy = world_T_ref[:2, 3]
    reach = math.hypot(*(np.maximum(np.abs(grid.min_m), np.abs(grid.max_m))[[0, 2]]))
    boxes = [
        v
        for v in world.vehicles
        if v.category.startswith("vehicle.")
        and math.hypot(v.centre_xy_m[0] - cam_xy[0], v.centre_xy_m[1] - cam_xy[1])
        < reach + max(v.length_m, v.width_m)
    ]
    if boxes:
        corners = _box_corners_3d(boxes)
        ref_T_world = invert_rigid(world_T_ref)
        corners_ref = corners @ ref_T_world[:3, :3].T + ref_T_world[:3, 3]
        polys = _footprints_rowcol(corners_ref, grid, official_corner_order)
        if not with_visibility:
            # every box at level 4: the visibility raster is 4 on the vehicle cells, all valid
            for poly in polys:
                cv2.fillPoly(vehicle, [poly], 1)
            visibility = vehicle * np.uint8(4)
            return BEVTarget(vehicle=vehicle, map=map_masks, valid=valid, visibility=visibility)
        levels = vehicle_visibility(world, boxes, include_radars=include_radars)
        for poly, level in zip(polys, levels):
            cv2.fillPoly(vehicle, [poly], 1)
            cv2.fillPoly(visibility, [poly], int(level))
        for poly, level in zip(polys, levels):
            if level == 1:
                cv2.fillPoly(valid, [poly], 0)
    return BEVTarget(vehicle=vehicle, map=map_masks, valid=valid, visibility=visibility)


@dataclass(frozen=True)
class VehicleBlobs:
    """8-connected components of a (Z, X) vehicle raster: ``n`` labels (0 = background),
    ``labels`` (Z, X) int32 as ``cv2.connectedComponents``, ``flat`` (F,) row-major flat indices
    of the vehicle cells (as ``np.nonzero``) and ``lab`` (F,) their labels."""

    n: int
    labels: NDArray[np.int32]
    flat: NDArray[np.int64]
    lab: NDArray[np.int32]


#: vehicle_blobs: the last raster (a private copy) and its blobs.
_BLOBS_CACHE: dict[str, tuple[NDArray[np.uint8], VehicleBlobs]] = {}


def vehicle_blobs(vehicle: NDArray[np.uint8]) -> VehicleBlobs:
    """The vehicle blobs of ``vehicle`` (Z, X) uint8.

    Why the one-entry cache: each closed-loop step labels the same GT raster twice, in the
    surrogate (which blobs it misses) and in the recorder (which blobs the corridor holds). The
    key is the raster's content (a 40 kB comparison, a fraction of the labelling), so a raster
    changed in place is never answered from the cache.
    """
    hit = _BLOBS_CACHE.get("last")
    if hit is not None and hit[0].shape == vehicle.shape and np.array_equal(hit[0], vehicle):
        return hit[1]
    n, labels = cv2.connectedComponents(vehicle, connectivity=8)
    flat = np.flatnonzero(vehicle != 0)  # a bool mask: np.nonzero of uint8 is ~10x slower
    blobs = VehicleBlobs(int(n), labels, flat, labels.ravel()[flat])
    _BLOBS_CACHE["last"] = (vehicle.copy(), blobs)
    return blobs
