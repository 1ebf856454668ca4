"""Shared fixtures: small synthetic frames made from the shipped nuScenes rig."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from bevcontract import RADAR_FIELDS, RADAR_NAMES, RadarPoints, SensorFrame, rig_cameras, rig_radars

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


def synthetic_frame(hw: tuple[int, int] = (112, 224), seed: int = 0, n_radar: int = 200) -> SensorFrame:
    """A deterministic frame with random images and radar points around the ego."""
    rng = np.random.default_rng(seed)
    K, E = rig_cameras(width=hw[1], height=hw[0])
    pts = np.zeros((n_radar, len(RADAR_FIELDS)), np.float32)
    pts[:, 0] = rng.uniform(-45, 45, n_radar)
    pts[:, 1] = rng.uniform(-45, 45, n_radar)
    pts[:, 2] = rng.uniform(0.2, 1.5, n_radar)
    pts[:, 5] = rng.uniform(-5, 25, n_radar)
    pts[:, 6:8] = rng.normal(0, 3, (n_radar, 2))
    return SensorFrame(
        images=rng.integers(0, 256, (6, hw[0], hw[1], 3), dtype=np.uint8),
        pix_T_cam=K,
        ego_T_cam=E,
        radar=RadarPoints(pts, rng.integers(0, 5, n_radar).astype(np.int8), np.zeros(n_radar, np.int8)),
        ego_T_radar=rig_radars(),
        world_T_ego=np.eye(4),
        timestamp_us=0,
        frame_id=f"synthetic-{seed}",
    )


@pytest.fixture
def frame() -> SensorFrame:
    return synthetic_frame()


assert len(RADAR_NAMES) == 5
