"""Shared builders for the corruption tests (random frames, image distances); holds no tests."""

from __future__ import annotations

import cv2
import numpy as np

from bevcontract import (
    RADAR_FIELDS,
    RADAR_NAMES,
    RadarPoints,
    SensorFrame,
    rig_cameras,
    rig_radars,
)


def random_frame(
    seed: int, h: int = 24, w: int = 40, n_points: int = 60, frame_id: str | None = None
) -> SensorFrame:
    """A contract-valid frame with random images and radar points (rig calibration at h x w)."""
    rng = np.random.default_rng(seed)
    k, e = rig_cameras(w, h)
    images = rng.integers(0, 256, (6, h, w, 3), dtype=np.uint8)
    pts = np.zeros((n_points, len(RADAR_FIELDS)), np.float32)
    pts[:, 0] = rng.uniform(-60, 60, n_points)
    pts[:, 1] = rng.uniform(-60, 60, n_points)
    pts[:, 2] = rng.uniform(0, 1, n_points)
    pts[:, 3:18] = rng.normal(0, 3, (n_points, 15))
    pts[:, 18] = rng.uniform(0, 0.4, n_points)
    radar = RadarPoints(
        pts,
        rng.integers(0, len(RADAR_NAMES), n_points).astype(np.int8),
        rng.integers(0, 5, n_points).astype(np.int8),
    )
    return SensorFrame(
        images=images,
        pix_T_cam=k,
        ego_T_cam=e,
        radar=radar,
        ego_T_radar=rig_radars(),
        world_T_ego=np.eye(4),
        timestamp_us=1_000_000 + seed,
        frame_id=frame_id or f"rand-{seed}",
        meta={"scene": f"scene-{seed % 3}"},
    ).validate()


def copy_frame(f: SensorFrame) -> SensorFrame:
    """Deep copy of the arrays (to check that corruptions never modify their input)."""
    return f.copy()


def frames_equal(a: SensorFrame, b: SensorFrame) -> bool:
    """Bit-identical arrays and equal scalars."""
    return (
        np.array_equal(a.images, b.images)
        and np.array_equal(a.pix_T_cam, b.pix_T_cam)
        and np.array_equal(a.ego_T_cam, b.ego_T_cam)
        and np.array_equal(a.radar.points, b.radar.points)
        and np.array_equal(a.radar.sensor, b.radar.sensor)
        and np.array_equal(a.radar.sweep, b.radar.sweep)
        and np.array_equal(a.ego_T_radar, b.ego_T_radar)
        and a.frame_id == b.frame_id
        and a.timestamp_us == b.timestamp_us
    )


def ssim_distance(a: np.ndarray, b: np.ndarray) -> float:
    """1 - mean SSIM (grey, 7x7 Gaussian window, sigma 1.5) between two uint8 RGB images."""
    x = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float64)
    y = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float64)

    def g(z: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(z, (7, 7), 1.5)

    mx, my = g(x), g(y)
    sxx, syy, sxy = g(x * x) - mx**2, g(y * y) - my**2, g(x * y) - mx * my
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return float(1.0 - s.mean())
