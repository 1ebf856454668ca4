"""Numpy frames in, BEV probabilities out: the glue between the data contract and the network."""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray

from bevcontract import SensorFrame
from bevcar.network.model import BEVCar
from bevcar.data.pipeline import NetworkBatch, collate


def batch_to_tensors(
    batch: NetworkBatch, device: str | torch.device = "cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None]:
    """(rgb, pix_T_cams, cam0_T_camXs, radar buffers or None) as tensors on ``device``."""
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device)  # noqa: E731
    radar = None
    if batch.voxel_features.shape[1] > 0:
        radar = (t(batch.voxel_features), t(batch.voxel_coords), t(batch.num_voxels))
    return t(batch.rgb), t(batch.pix_T_cams), t(batch.cam0_T_camXs), radar


@torch.no_grad()
def predict(model: BEVCar, frames: list[SensorFrame], device: str | torch.device = "cpu") -> NDArray[np.float32]:
    """Sigmoid probabilities (B, 8, Z, X) in OUTPUT_CHANNELS order for contract frames."""
    batch = collate(frames, model.config.image_hw, model.grid, radar=model.config.use_radar)
    rgb, pix, cam0, radar = batch_to_tensors(batch, device)
    return torch.sigmoid(model(rgb, pix, cam0, radar)).cpu().numpy()
