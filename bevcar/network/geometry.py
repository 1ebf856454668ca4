"""Torch geometry of the BEV grid: voxel centres, camera projection and ray lifting.

All of it follows the official (Simple-BEV) utilities operation by operation, because the
released weights depend on their exact conventions: ``ref_T_mem`` from a float32 matrix inverse,
projection as ``(x * fx) / max(z, 1e-4) + cx``, and the ray lifting's ``2 u / (W - 1) - 1``
normalisation used with ``align_corners=False``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from bevcontract import BEVGrid


def mem_T_ref(grid: BEVGrid, device: torch.device) -> torch.Tensor:
    """(4, 4) float32: reference-camera metres -> continuous voxel indices (translate, then scale)."""
    size = grid.voxel_size_m
    lo = grid.min_m
    center_T_ref = torch.eye(4, device=device)
    scale = torch.eye(4, device=device)
    for i in range(3):
        center_T_ref[i, 3] = float(-lo[i] - size[i] / 2.0)
        scale[i, i] = float(1.0 / size[i])
    return scale @ center_T_ref


def voxel_centres_ref(grid: BEVGrid, device: torch.device) -> torch.Tensor:
    """(Z*Y*X, 3) float32 reference-frame (x, y, z) of every voxel centre, index z*Y*X + y*X + x."""
    Z, Y, X = grid.Z, grid.Y, grid.X
    gz, gy, gx = torch.meshgrid(
        torch.linspace(0, Z - 1, Z, device=device),
        torch.linspace(0, Y - 1, Y, device=device),
        torch.linspace(0, X - 1, X, device=device),
        indexing="ij",
    )
    xyz_mem = torch.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], dim=1)
    ref_T_mem = torch.inverse(mem_T_ref(grid, device))
    return apply_4x4(ref_T_mem[None], xyz_mem[None])[0]


def apply_4x4(a_T_b: torch.Tensor, xyz_b: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) x (B, N, 3) -> (B, N, 3), through a homogeneous batched matmul (official op order)."""
    ones = torch.ones_like(xyz_b[..., :1])
    xyz1 = torch.cat([xyz_b, ones], dim=-1)
    return torch.bmm(a_T_b, xyz1.transpose(1, 2)).transpose(1, 2)[..., :3]


def safe_inverse(a_T_b: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) rigid inverse [R^T, -R^T t], keeping the input's bottom row."""
    r, t = a_T_b[:, :3, :3], a_T_b[:, :3, 3:]
    inv = a_T_b.clone()
    r_t = r.transpose(1, 2)
    inv[:, :3, :3] = r_t
    inv[:, :3, 3:] = -torch.matmul(r_t, t)
    return inv


def camera2pixels(xyz_cam: torch.Tensor, pix_T_cam: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) camera points -> (B, N, 2) pixels; depth clamped to >= 1e-4 (no depth test)."""
    fx, fy = pix_T_cam[:, 0, 0, None], pix_T_cam[:, 1, 1, None]
    cx, cy = pix_T_cam[:, 0, 2, None], pix_T_cam[:, 1, 2, None]
    x, y, z = xyz_cam.unbind(-1)
    z = torch.clamp(z, min=1e-4)
    return torch.stack([(x * fx) / z + cx, (y * fy) / z + cy], dim=-1)


def scale_intrinsics(pix_T_cam: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Scale fx, cx by sx and fy, cy by sy (no half-pixel shift), as the official code does."""
    out = pix_T_cam.clone()
    out[:, 0, 0] = pix_T_cam[:, 0, 0] * sx
    out[:, 0, 2] = pix_T_cam[:, 0, 2] * sx
    out[:, 1, 1] = pix_T_cam[:, 1, 1] * sy
    out[:, 1, 2] = pix_T_cam[:, 1, 2] * sy
    return out


def lifting_references(
    xyz_ref: torch.Tensor,
    camXs_T_cam0: torch.Tensor,
    pix_T_cams: torch.Tensor,
    grid: BEVGrid,
    image_hw: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference points of the lifting cross-attention and their camera masks.

    Args:
        xyz_ref: (Z*Y*X, 3) voxel centres in the reference frame.
        camXs_T_cam0: (B*S, 4, 4) reference -> camera transforms (cameras packed in the batch).
        pix_T_cams: (B*S, 4, 4) intrinsics at the network input size.
        image_hw: (H, W) of the network input.

    Returns:
        reference_points_cam (S, B, Z*X, Y, 2) as (u / W, v / H), and bev_mask (S, B, Z*X, Y),
        true where the anchor lies strictly inside the image.
    """
    BS = camXs_T_cam0.shape[0]
    Z, Y, X = grid.Z, grid.Y, grid.X
    H, W = image_hw
    xyz_cam = apply_4x4(camXs_T_cam0, xyz_ref[None].expand(BS, -1, -1))
    xy = camera2pixels(xyz_cam, pix_T_cams)  # (BS, Z*Y*X, 2)
    xy = xy / torch.tensor([W, H], dtype=xy.dtype, device=xy.device)
    # (BS, Z, Y, X, 2) -> (BS, Z, X, Y, 2): query n = z * X + x with its Y anchors
    xy = xy.view(BS, Z, Y, X, 2).permute(0, 1, 3, 2, 4).reshape(BS, Z * X, Y, 2)
    return xy, (xy[..., 0] > 0) & (xy[..., 0] < 1) & (xy[..., 1] > 0) & (xy[..., 1] < 1)


def lifting_samples(
    pixB_T_camA: torch.Tensor,
    camB_T_camA: torch.Tensor,
    xyz_camA: torch.Tensor,
    feat_hw: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each voxel centre samples one camera's feature map (the official ray lifting).

    Args:
        pixB_T_camA: (4, 4) reference frame -> feature pixels of camera B.
        camB_T_camA: (4, 4) reference frame -> camera B.
        xyz_camA: (N, 3) voxel centres in the reference frame.
        feat_hw: (Hf, Wf) of the feature map.

    Returns:
        valid voxel indices (Nv,) and their grid_sample coordinates (Nv, 2) in [-1, 1] terms.
        The official code normalises by (W - 1) although it samples with align_corners=False; the
        resulting offset is part of the trained weights, so it is kept.
    """
    Hf, Wf = feat_hw
    z = apply_4x4(camB_T_camA[None], xyz_camA[None])[0, :, 2]
    xyz_pix = apply_4x4(pixB_T_camA[None], xyz_camA[None])[0]
    xy = xyz_pix[:, :2] / torch.clamp(xyz_pix[:, 2:3], min=1e-6)
    x, y = xy[:, 0], xy[:, 1]
    valid = (x > -0.5) & (x < float(Wf - 0.5)) & (y > -0.5) & (y < float(Hf - 0.5)) & (z > 0.0)
    idx = valid.nonzero().squeeze(-1)
    gx = 2.0 * (x[idx] / float(Wf - 1)) - 1.0
    gy = 2.0 * (y[idx] / float(Hf - 1)) - 1.0
    return idx, torch.stack([gx, gy], dim=-1)
