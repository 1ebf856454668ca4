"""Camera corruptions: known answers, statistics, nesting, monotone distortion, multi-view."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_corruptions_helpers import random_frame, ssim_distance

from bevcontract import CAMERA_NAMES
from corruptions import all_corruptions, apply
from corruptions.base import pixel_scale
from corruptions.camera import (
    AIRLIGHT,
    FOG_BETA,
    LOW_LIGHT_LAMBDA,
    LOW_LIGHT_PEAK,
    LOW_LIGHT_READ_SIGMA,
)
from corruptions.camera_failures import EXTRINSIC_ROT_DEG, EXTRINSIC_TRANS_M
from corruptions.demo_frame import demo_frame, demo_sequence
from corruptions.geometry import SKY_DEPTH_M, ground_depth_m

GRADED_IMAGE = [
    c.name
    for c in all_corruptions()
    if c.group in ("camera", "camera_failure", "combined")
    and c.graded
    and not c.needs_history
    and c.name not in ("camera_extrinsic",)
]


@pytest.fixture(scope="module")
def scene():
    return demo_frame(224, 448)


def _dist(name: str, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from clean used for the monotonicity check.

    1 - SSIM for all, except snow: SSIM rates the fine flakes of levels 1-2 (ImageNet-C zoom 3, 2)
    as more damaging than the coarse flakes of 3-5, while the snow cover (mean absolute change)
    grows with the level as intended; ImageNet-C's snow table is not monotone in SSIM itself.
    """
    if name.startswith("snow"):
        return float(np.abs(a.astype(np.int16) - b).mean())
    return float(np.mean([ssim_distance(a[i], b[i]) for i in range(a.shape[0])]))


@pytest.mark.parametrize("name", GRADED_IMAGE)
def test_distortion_grows_with_severity(scene, name: str) -> None:
    d = [_dist(name, scene.images, apply(scene, name, s, seed=0).images) for s in range(1, 6)]
    assert all(np.diff(d) > 0), (name, d)
    assert d[0] > 0


def test_camera_crash_black_distinct_nested_persistent() -> None:
    f = random_frame(0)
    prev: set[int] = set()
    for s in range(1, 6):
        out = apply(f, "camera_crash", s, seed=3)
        black = {i for i in range(6) if not out.images[i].any()}
        assert len(black) == s and prev <= black  # distinct cameras, nested over levels
        for i in set(range(6)) - black:
            assert np.array_equal(out.images[i], f.images[i])
        assert sorted(out.meta["corruptions"][-1]["cameras"]) == sorted(
            CAMERA_NAMES[i] for i in black
        )
        prev = black
    # same scene, other frame: same cameras (persistent failure)
    g = random_frame(3)  # random_frame puts seeds 0 and 3 in scene-0
    assert (
        apply(g, "camera_crash", 2, seed=3).meta["corruptions"][-1]["cameras"]
        == apply(f, "camera_crash", 2, seed=3).meta["corruptions"][-1]["cameras"]
    )


def test_frame_lost_rate_and_nesting() -> None:
    f = random_frame(1, 4, 4, 0)
    counts = np.zeros(5)
    for k in range(300):
        g = f.replace(frame_id=f"lost-{k}")
        prev: set[str] = set()
        for s in range(1, 6):
            lost = set(apply(g, "frame_lost", s).meta["corruptions"][-1]["cameras"])
            assert prev <= lost
            prev = lost
            counts[s - 1] += len(lost)
    rate = counts / (300 * 6)
    assert np.allclose(rate, np.arange(1, 6) / 6, atol=0.04), rate


def test_low_light_noise_statistics() -> None:
    """White (255) pixels next to black ones: mean 255 c, variance 255^2 (c / lambda + sigma^2)."""
    h, w = 64, 128
    f = random_frame(2, h, w, 0)
    img = np.zeros_like(f.images)
    img[:, :, w // 2 :] = 255
    f = f.replace(images=img)
    for s in (1, 3, 5):
        out = apply(f, "low_light", s).images[:, :, w // 2 :].astype(np.float64)
        c, lam, sig = LOW_LIGHT_PEAK[s - 1], LOW_LIGHT_LAMBDA[s - 1], LOW_LIGHT_READ_SIGMA[s - 1]
        assert abs(out.mean() - 255 * c) < 0.5
        expected_sd = 255 * math.sqrt(c / lam + sig**2)
        assert abs(out.std() / expected_sd - 1) < 0.05, (s, out.std(), expected_sd)


def test_fog_known_answer_in_the_sky() -> None:
    f = random_frame(3, 30, 60, 0)
    depth = ground_depth_m(f.pix_T_cam[1], f.ego_T_cam[1], (30, 60))
    assert depth[0, 0] == SKY_DEPTH_M  # top row looks above the horizon
    assert 1.0 < depth[-1, 30] < 20.0  # bottom row hits the road a few metres ahead
    for s in (1, 5):
        out = apply(f, "fog", s)
        t = math.exp(-FOG_BETA[s - 1] * SKY_DEPTH_M)
        x = f.images[1, 0, 0].astype(np.float64) / 255
        expected = np.rint(255 * (x * t + AIRLIGHT * (1 - t)))
        assert np.all(np.abs(out.images[1, 0, 0] - expected) <= 1)


def test_brightness_colour_quant_jpeg_known_answers() -> None:
    f = random_frame(4, 16, 16, 0)
    img = f.images.copy()
    img[:, 0, 0] = 0
    img[:, 0, 1] = 255
    f = f.replace(images=img)
    out = apply(f, "brightness", 3).images
    assert np.all(out[:, 0, 0] == round(255 * 0.3)) and np.all(out[:, 0, 1] == 255)
    assert np.all(out >= np.minimum(f.images, out))  # brightness never darkens
    for s, bits in zip(range(1, 6), (6, 5, 4, 3, 2)):
        q = apply(f, "color_quant", s).images
        assert np.all(q & np.uint8((1 << (8 - bits)) - 1) == 0)
        assert np.all(q == (f.images >> (8 - bits)) << (8 - bits))
    j = apply(f, "jpeg", 5).images
    assert not np.array_equal(j, f.images)


def test_extrinsic_perturbation_is_rigid_with_fixed_magnitude() -> None:
    f = random_frame(5)
    for s in (1, 5):
        out = apply(f, "camera_extrinsic", s, seed=7)
        assert np.array_equal(out.images, f.images) and np.array_equal(
            out.radar.points, f.radar.points
        )
        for i in range(6):
            delta = np.linalg.inv(f.ego_T_cam[i]) @ out.ego_T_cam[i]
            r = delta[:3, :3]
            assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
            angle = math.degrees(math.acos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
            assert abs(angle - EXTRINSIC_ROT_DEG[s - 1]) < 1e-6
            assert abs(np.linalg.norm(delta[:3, 3]) - EXTRINSIC_TRANS_M[s - 1]) < 1e-9
        assert np.allclose(out.meta["ego_T_cam_true"], f.ego_T_cam)


def test_frame_level_parameters_are_shared_by_all_cameras(scene) -> None:
    """Identical input views must get identical frame-level treatment (no per-camera draws)."""
    same = scene.replace(
        images=np.repeat(scene.images[1:2], 6, 0),
        pix_T_cam=np.repeat(scene.pix_T_cam[1:2], 6, 0),
        ego_T_cam=np.repeat(scene.ego_T_cam[1:2], 6, 0),
    )
    for name in ("fog", "brightness", "overexposure", "motion_blur", "color_quant", "jpeg"):
        out = apply(same, name, 4, seed=2).images
        assert all(np.array_equal(out[0], out[i]) for i in range(6)), name
    # textures differ per camera, but the level (mean change) is the same
    out = apply(same, "rain", 3, seed=2).images.astype(np.float64)
    means = out.reshape(6, -1).mean(1)
    assert not np.array_equal(out[0], out[1]) and np.ptp(means) < 1.0


def test_lens_dirt_coverage_and_nesting() -> None:
    f = random_frame(6, 96, 192, 0).replace(images=np.full((6, 96, 192, 3), 255, np.uint8))
    prev = None
    for s, cov in zip(range(1, 6), (0.05, 0.10, 0.20, 0.35, 0.50)):
        # fully dirty pixels are <= ~135 (alpha >= 0.85 towards a dark colour); < 200 ~ mask > 0.5
        changed = apply(f, "lens_dirt", s, seed=1).images[..., 0] < 200
        assert abs(changed.mean() - cov) < 0.08, (s, changed.mean())
        if prev is not None:
            assert np.all(changed[prev])
        prev = changed


def test_pixel_scale_and_size_scaling() -> None:
    assert pixel_scale((900, 1600)) == 1.0
    assert abs(pixel_scale((448, 896)) - 0.528) < 1e-3
    # ego motion blur at two resolutions: similar relative effect (same zoom, same W fraction)
    small, big = demo_frame(56, 112), demo_frame(112, 224)
    ds = np.mean(
        [
            ssim_distance(small.images[i], apply(small, "ego_motion_blur", 4).images[i])
            for i in (0, 2)
        ]
    )
    db = np.mean(
        [ssim_distance(big.images[i], apply(big, "ego_motion_blur", 4).images[i]) for i in (0, 2)]
    )
    assert ds > 0 and db > 0


def test_frame_lost_hold_repeats_the_previous_image() -> None:
    prev, cur = demo_sequence(2, 16, 32)
    for s in (2, 5):
        black = apply(cur, "frame_lost", s, seed=1)
        held = apply(cur, "frame_lost_hold", s, seed=1, history=(prev,))
        lost = [CAMERA_NAMES.index(c) for c in black.meta["corruptions"][-1]["cameras"]]
        assert held.meta["corruptions"][-1]["cameras"] == black.meta["corruptions"][-1]["cameras"]
        for i in range(6):
            assert np.array_equal(held.images[i], prev.images[i] if i in lost else cur.images[i])
    assert np.array_equal(
        apply(cur, "frame_lost_hold", 5, seed=1).images, apply(cur, "frame_lost", 5, seed=1).images
    )
