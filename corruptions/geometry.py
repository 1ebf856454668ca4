"""Per-pixel geometry from the rig calibration: ground-plane pseudo-depth for fog and rain veil."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from numpy.typing import NDArray

#: Depth assigned to rays that never hit the ground (sky, above the horizon), metres.
SKY_DEPTH_M: float = 300.0

_CACHE: OrderedDict[bytes, NDArray[np.float32]] = OrderedDict()
_CACHE_SIZE = 16


def ground_depth_m(
    pix_T_cam: NDArray[np.floating], ego_T_cam: NDArray[np.floating], hw: tuple[int, int]
) -> NDArray[np.float32]:
    """(H, W) distance in metres along each pixel's ray to the ego z = 0 ground plane.

    Rays at or above the horizon get SKY_DEPTH_M; all depths are clipped to it. The ego origin is on
    the ground (contract), so z = 0 is the road surface. Cached per calibration and size because the
    rig is fixed over a drive; the returned array is read-only.
    """
    h, w = hw
    k = np.ascontiguousarray(pix_T_cam, dtype=np.float64)
    e = np.ascontiguousarray(ego_T_cam, dtype=np.float64)
    key = k.tobytes() + e.tobytes() + np.array([h, w], np.int64).tobytes()
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    k_inv = np.linalg.inv(k)
    rot = e[:3, :3] @ k_inv  # pixel (u, v, 1) -> ego-frame ray direction
    u = np.arange(w, dtype=np.float64) + 0.5
    v = np.arange(h, dtype=np.float64) + 0.5
    # ray = rot @ [u, v, 1]; only z and the norm are needed, computed separably
    dz = rot[2, 0] * u[None, :] + rot[2, 1] * v[:, None] + rot[2, 2]
    dx = rot[0, 0] * u[None, :] + rot[0, 1] * v[:, None] + rot[0, 2]
    dy = rot[1, 0] * u[None, :] + rot[1, 1] * v[:, None] + rot[1, 2]
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    height = e[2, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-9, -height / dz, np.inf)
    depth = np.minimum(t * norm, SKY_DEPTH_M)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, SKY_DEPTH_M).astype(np.float32)
    depth.setflags(write=False)
    _CACHE[key] = depth
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return depth


def frame_depths_m(
    pix_T_cam: NDArray[np.floating], ego_T_cam: NDArray[np.floating], hw: tuple[int, int]
) -> NDArray[np.float32]:
    """(6, H, W) ground pseudo-depth of every camera of a frame."""
    return np.stack([ground_depth_m(pix_T_cam[i], ego_T_cam[i], hw) for i in range(len(pix_T_cam))])
