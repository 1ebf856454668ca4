"""From contract frames to the network's input batch (numpy only; no torch import).

Reproduces the official evaluation pipeline step by step, in float32 where it is float32:
images resized with PIL nearest-neighbour to the network size (unequal x/y scales), intrinsics
scaled by the float32 factors with no half-pixel shift, the reference camera (CAM_FRONT) swapped
into slot 0, ``cam0_T_camXs = inv(ego_T_cam0) @ ego_T_camX``, and the radar points padded to 3500,
moved to the reference camera, turned into voxel coordinates and packed into VoxelNet buffers.

One deliberate difference: the official loader shuffles the radar points with an unseeded
``randperm`` before filling voxels; we keep array order so runs are reproducible. The two agree
whenever no voxel receives more than 10 points (then the shuffle only permutes slots).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from bevcontract import (
    DEFAULT_GRID,
    MODEL_CAMERA_ORDER,
    RADAR_FIELD_INDEX,
    RADAR_MAX_POINTS,
    BEVGrid,
    BEVTarget,
    ContractError,
    SensorFrame,
)

#: Points per voxel kept by the VoxelNet buffers.
VOXEL_POINTS: int = 10


@dataclass
class NetworkBatch:
    """The network's input batch, numpy arrays (see ``bevcar.network.model.BEVCar.forward``).

    Attributes:
        rgb: (B, 6, 3, H, W) float32 in [-0.5, 0.5], model camera order (reference first).
        pix_T_cams: (B, 6, 4, 4) float32 intrinsics at (H, W).
        cam0_T_camXs: (B, 6, 4, 4) float32 camera -> reference-camera transforms.
        voxel_features: (B, 3500, 10, 7) float32 [z_mem, y_mem, x_mem, rcs, vx, vy, 1] per point.
        voxel_coords: (B, 3500, 3) float32 integer-valued (z, y, x) voxel indices.
        num_voxels: (B,) float32 occupied voxel slots.
        frame_ids: the frames' ids.
    """

    rgb: NDArray[np.float32]
    pix_T_cams: NDArray[np.float32]
    cam0_T_camXs: NDArray[np.float32]
    voxel_features: NDArray[np.float32]
    voxel_coords: NDArray[np.float32]
    num_voxels: NDArray[np.float32]
    frame_ids: list[str]


def resize_images(
    images: NDArray[np.uint8], pix_T_cam: NDArray[np.floating], out_hw: tuple[int, int]
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Resize (S, H, W, 3) images to ``out_hw`` with PIL nearest and scale the intrinsics.

    Returns the resized images and (S, 3, 3) float32 intrinsics: fx, cx times float32(W'/W) and
    fy, cy times float32(H'/H), each a float32 multiply, as ``scale_intrinsics`` does officially.
    """
    S, H, W, _ = images.shape
    Ho, Wo = out_hw
    K = pix_T_cam.astype(np.float32).copy()
    if (H, W) == (Ho, Wo):
        return images, K
    sx, sy = np.float32(Wo / W), np.float32(Ho / H)
    out = np.stack([np.asarray(Image.fromarray(img).resize((Wo, Ho), Image.NEAREST)) for img in images])
    K[:, 0, 0] *= sx
    K[:, 0, 2] *= sx
    K[:, 1, 1] *= sy
    K[:, 1, 2] *= sy
    return out, K


def camera_inputs(
    frame: SensorFrame, image_hw: tuple[int, int]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """rgb (6, 3, H, W) in [-0.5, 0.5], pix_T_cams (6, 4, 4), cam0_T_camXs (6, 4, 4), model order."""
    images, K = resize_images(frame.images, frame.pix_T_cam, image_hw)
    order = list(MODEL_CAMERA_ORDER)
    rgb = images[order].transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0) - np.float32(0.5)
    pix = np.zeros((6, 4, 4), np.float32)
    pix[:, :3, :3] = K[order]
    pix[:, 3, 3] = 1.0
    ego_T_cams = frame.ego_T_cam[order].astype(np.float32)
    cam0_T_camXs = np.matmul(rigid_inverse_f32(ego_T_cams[0])[None], ego_T_cams)
    return np.ascontiguousarray(rgb), pix, cam0_T_camXs.astype(np.float32)


def rigid_inverse_f32(a_T_b: NDArray[np.floating]) -> NDArray[np.float32]:
    """float32 [R^T, -R^T t] (the official ``safe_inverse``)."""
    m = a_T_b.astype(np.float32)
    out = np.eye(4, dtype=np.float32)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -(m[:3, :3].T @ m[:3, 3])
    return out


def pad_radar(points: NDArray[np.float32], max_points: int = RADAR_MAX_POINTS) -> NDArray[np.float32]:
    """(N, 19) -> (19, max_points) float32, zero-padded (padding sits at the ego origin)."""
    if points.shape[0] > max_points:
        raise ContractError(
            f"{points.shape[0]} radar points exceed BEVCar's buffer of {max_points} "
            "(700 per sweep x 5 sweeps); drop clutter or sweeps before collating"
        )
    out = np.zeros((points.shape[1], max_points), np.float32)
    out[:, : points.shape[0]] = points.T
    return out


def radar_to_mem(
    padded: NDArray[np.float32], ego_T_ref: NDArray[np.floating], grid: BEVGrid = DEFAULT_GRID
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Padded (19, P) ego-frame radar -> (xyz_ref (P, 3), xyz_mem (P, 3)) float32 (x, y, z order)."""
    ref_T_ego = rigid_inverse_f32(ego_T_ref)
    xyz1 = np.concatenate([padded[:3], np.ones((1, padded.shape[1]), np.float32)], axis=0)
    xyz_ref = (ref_T_ego @ xyz1).T[:, :3]
    mem_T_ref = grid.mem_T_ref().astype(np.float32)
    xyz1 = np.concatenate([xyz_ref, np.ones((xyz_ref.shape[0], 1), np.float32)], axis=1)
    xyz_mem = (mem_T_ref @ xyz1.T).T[:, :3]
    return np.ascontiguousarray(xyz_ref, np.float32), np.ascontiguousarray(xyz_mem, np.float32)


def voxelize_radar(
    xyz_mem: NDArray[np.float32],
    feats: NDArray[np.float32],
    grid: BEVGrid = DEFAULT_GRID,
    ref_origin_mem: NDArray[np.float32] | None = None,
    max_voxels: int = RADAR_MAX_POINTS,
) -> tuple[NDArray[np.float32], NDArray[np.float32], int]:
    """VoxelNet buffers from voxel-space points, with the official masking rules.

    Args:
        xyz_mem: (P, 3) continuous voxel coordinates (x, y, z) of the padded point list; the last
            row is taken to be padding, as the official code assumes.
        feats: (P, 3) per-point features (rcs, vx, vy).
        ref_origin_mem: (3,) voxel coordinates of the reference-camera origin (points within 0.1
            voxel of it are dropped).

    Returns:
        features (K, 10, 7), coords (K, 3) as float (z, y, x), number of occupied voxels.
    """
    Z, Y, X = grid.Z, grid.Y, grid.X
    x, y, z = xyz_mem[:, 0], xyz_mem[:, 1], xyz_mem[:, 2]
    inb = (x > -0.5) & (x < X - 0.5) & (y > -0.5) & (y < Y - 0.5) & (z > -0.5) & (z < Z - 0.5) & (z != 0)
    if ref_origin_mem is None:
        ref_origin_mem = (grid.mem_T_ref()[:3, 3]).astype(np.float32)
    far = np.linalg.norm(xyz_mem - ref_origin_mem[None], axis=1) >= 0.1
    last = xyz_mem[-1]
    # Official padding rule: drop points whose x_mem equals the last (padding) row's, then zero
    # any coordinate component that equals the last row's component.
    keep = inb & far & (x != last[0])
    coords = np.where(xyz_mem == last[None], np.float32(0), xyz_mem)
    pts = np.concatenate([coords[:, ::-1], feats, np.ones((len(x), 1), np.float32)], axis=1)
    pts = pts * keep[:, None].astype(np.float32)
    key = np.rint(pts[:, :3]).astype(np.int64)  # np.rint rounds half to even, as torch.round
    key[:, 0] = np.clip(key[:, 0], 0, Z - 1)
    key[:, 1] = np.clip(key[:, 1], 0, Y - 1)
    key[:, 2] = np.clip(key[:, 2], 0, X - 1)

    features = np.zeros((max_voxels, VOXEL_POINTS, 7), np.float32)
    out_coords = np.zeros((max_voxels, 3), np.float32)
    lin = (key[:, 0] * Y + key[:, 1]) * X + key[:, 2]
    slot_of: dict[int, int] = {}
    fill = np.zeros(max_voxels, np.int64)
    for i in np.flatnonzero(lin != 0):
        k = int(lin[i])
        slot = slot_of.get(k)
        if slot is None:
            if len(slot_of) >= max_voxels:
                continue
            slot = len(slot_of)
            slot_of[k] = slot
            out_coords[slot] = key[i]
        if fill[slot] < VOXEL_POINTS:
            features[slot, fill[slot]] = pts[i]
            fill[slot] += 1
    return features, out_coords, len(slot_of)


def radar_inputs(
    frame: SensorFrame, grid: BEVGrid = DEFAULT_GRID
) -> tuple[NDArray[np.float32], NDArray[np.float32], int]:
    """VoxelNet buffers of one frame (features (3500, 10, 7), coords (3500, 3), count)."""
    padded = pad_radar(frame.radar.points.astype(np.float32))
    _, xyz_mem = radar_to_mem(padded, frame.ego_T_ref(), grid)
    i0 = RADAR_FIELD_INDEX["rcs"]
    feats = np.ascontiguousarray(padded[i0 : i0 + 3].T)  # rcs, vx, vy
    return voxelize_radar(xyz_mem, feats, grid)


def collate(
    frames: list[SensorFrame], image_hw: tuple[int, int], grid: BEVGrid = DEFAULT_GRID, radar: bool = True
) -> NetworkBatch:
    """Stack frames into the network's input batch (images resized to ``image_hw``)."""
    if not frames:
        raise ContractError("collate needs at least one frame")
    cams = [camera_inputs(f.validate(), image_hw) for f in frames]
    if radar:
        rad = [radar_inputs(f, grid) for f in frames]
        vf = np.stack([r[0] for r in rad])
        vc = np.stack([r[1] for r in rad])
        nv = np.array([r[2] for r in rad], np.float32)
    else:
        vf = np.zeros((len(frames), 0, VOXEL_POINTS, 7), np.float32)
        vc = np.zeros((len(frames), 0, 3), np.float32)
        nv = np.zeros(len(frames), np.float32)
    return NetworkBatch(
        rgb=np.stack([c[0] for c in cams]),
        pix_T_cams=np.stack([c[1] for c in cams]),
        cam0_T_camXs=np.stack([c[2] for c in cams]),
        voxel_features=vf,
        voxel_coords=vc,
        num_voxels=nv,
        frame_ids=[f.frame_id for f in frames],
    )


def collate_targets(targets: list[BEVTarget]) -> dict[str, NDArray[np.float32]]:
    """Stack BEV targets: ``map`` (B, 7, Z, X), ``vehicle`` (B, 1, Z, X), ``valid`` (B, 1, Z, X)."""
    return {
        "map": np.stack([t.map for t in targets]).astype(np.float32),
        "vehicle": np.stack([t.vehicle for t in targets])[:, None].astype(np.float32),
        "valid": np.stack([t.valid for t in targets])[:, None].astype(np.float32),
    }
