"""``--preset robobev`` reproduces RoboBEV's corruptions as RoboBEV runs them.

RoboBEV corrupts the native 1600 x 900 image and the network sees a resize of it; we corrupt the
network-size image. For every preset entry and level, the SSIM against the clean network-size
image must be within 0.02 of RoboBEV's as run: the reference corruption (written from RoboBEV's
and ImageNet-C's definitions in benchmarks/robobev_fidelity.py, within 1 grey level of
imagecorruptions 1.1.2 on the same random stream) applied at native size, then box-averaged to
the network size. Images: the demo render and a natural photo (matplotlib's Grace Hopper), both
up-sampled to native size. Where the outcome is random, draws are paired when they can be (the
motion-blur angle ours used; the fog fractal's coarse octaves, which use the same uniforms as
ours), else averaged.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest

from bevcontract import CAMERA_NAMES, SensorFrame
from corruptions import get_corruption
from corruptions.base import NATIVE_HW, make_rng
from corruptions.camera import FOG_NATIVE_MAP_PX
from corruptions.camera_failures import camera_crash_robobev_draws
from corruptions.demo_frame import demo_frame
from test_corruptions_helpers import copy_frame, frames_equal, random_frame
from corruptions.registry import (
    PRESETS,
    ROBOBEV_LEVELS,
    ROBOBEV_PRESET,
    benchmark_variants,
    list_corruptions,
)

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "robobev_fidelity.py"

SSIM_TOL = 0.02  # the fidelity required per level
NET_HW = (448, 896)  # BEVCar's network input
CAMS = (0, 1)  # the slots holding the two test images; the other four are filler


@pytest.fixture(scope="module")
def rf() -> ModuleType:
    spec = importlib.util.spec_from_file_location("robobev_fidelity", _PATH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["robobev_fidelity"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def natives(rf: ModuleType) -> list[np.ndarray]:
    """Native-size test images: the demo render's CAM_FRONT and the photo (both up-sampled)."""
    render = demo_frame(*NET_HW).images[CAMERA_NAMES.index("CAM_FRONT")]
    up = cv2.resize(render, (NATIVE_HW[1], NATIVE_HW[0]), interpolation=cv2.INTER_CUBIC)
    return [up, rf.hopper_native()]


@pytest.fixture(scope="module")
def frame(rf: ModuleType, natives: list[np.ndarray]) -> SensorFrame:
    """Network-size frame with the resized test images in slots 0 and 1 (and again in 2, 3)."""
    clean = [rf.to_network(x, NET_HW) for x in natives]
    return rf.network_frame(clean + clean, NET_HW)


def _levels(bench: str, rf: ModuleType) -> list[tuple[str, int, int]]:
    name, sevs = ROBOBEV_PRESET[bench]
    return list(zip(ROBOBEV_LEVELS, sevs, rf.ROBOBEV_ARGS[bench], strict=True))


def _check(
    rf: ModuleType,
    bench: str,
    frame: SensorFrame,
    ours: list[np.ndarray],
    refs: list[list[np.ndarray]],
    lvl: str,
) -> None:
    """ours: network-size outputs (6 cameras each); refs[j]: reference outputs for camera j."""
    for j in CAMS:
        clean = frame.images[j]
        s_ours = float(np.mean([rf.ssim(o[j], clean) for o in ours]))
        s_ref = float(np.mean([rf.ssim(r, clean) for r in refs[j]]))
        assert abs(s_ours - s_ref) < SSIM_TOL, (bench, lvl, j, s_ours, s_ref)


def test_preset_names_the_faithful_entries_at_robobev_levels(rf: ModuleType) -> None:
    assert PRESETS["robobev"] is ROBOBEV_PRESET
    assert set(rf.ROBOBEV_ARGS) == set(ROBOBEV_PRESET)
    assert ROBOBEV_PRESET["Camera Crash"][0] == "camera_crash_robobev"
    assert ROBOBEV_PRESET["Low Light"] == ("low_light_robobev", (3, 4, 5))  # RoboBEV's [severity]
    assert ROBOBEV_PRESET["Color Quant"] == ("color_quant_robobev", (3, 4, 5))  # 5 - s bits
    assert ROBOBEV_PRESET["Snow"] == ("snow_imagenet_c", (1, 2, 3))
    assert ROBOBEV_PRESET["Fog"] == ("fog_plasma", (2, 4, 5))
    assert ROBOBEV_PRESET["Motion Blur"] == ("motion_blur_imagenet_c", (2, 4, 5))


@pytest.mark.parametrize("bench", ["Color Quant", "Brightness", "Low Light", "Snow"])
def test_per_image_corruption_matches_robobev_as_run(
    rf: ModuleType, natives: list[np.ndarray], frame: SensorFrame, bench: str
) -> None:
    """Unpaired: one draw each (these outcomes vary < 0.005 SSIM from draw to draw)."""
    c = get_corruption(ROBOBEV_PRESET[bench][0])
    for lvl, sev, arg in _levels(bench, rf):
        ours = [c(frame, sev, seed=0).images]
        ref = rf.OWN_REFS[bench]
        refs = [
            [rf.robobev_as_run(ref, natives[j], arg, np.random.default_rng(j), NET_HW)]
            for j in CAMS
        ]
        _check(rf, bench, frame, ours, refs, lvl)


def test_motion_blur_matches_robobev_as_run_at_the_same_angle(
    rf: ModuleType, natives: list[np.ndarray], frame: SensorFrame
) -> None:
    c = get_corruption(ROBOBEV_PRESET["Motion Blur"][0])
    for lvl, sev, arg in _levels("Motion Blur", rf):
        out = c(frame, sev, seed=1)
        angles = out.meta["corruptions"][-1]["angle_deg"]
        assert all(-45 <= a <= 45 for a in angles) and len(set(angles)) == 6  # one per camera
        refs = [
            [rf.to_network(rf.ref_motion_blur_at(natives[j], arg, angles[j]), NET_HW)]
            for j in CAMS
        ]
        _check(rf, "Motion Blur", frame, [out.images], refs, lvl)


def test_fog_matches_robobev_as_run_with_the_same_coarse_fractal(
    rf: ModuleType, natives: list[np.ndarray], frame: SensorFrame
) -> None:
    """ImageNet-C draws a 2048 x 2048 fractal for the native image; ours is 512 x 512 with the
    same octave shapes, so feeding the reference the generator ours used makes its 9 coarse
    octaves ours (scaled as ImageNet-C scales them), plus 2 finer ones of its own."""
    c = get_corruption("fog_plasma")
    for lvl, sev, arg in _levels("Fog", rf):
        c1 = rf.FOG_TABLE[arg - 1][1]
        ours, refs = [], [[], []]
        for seed in (0, 1):
            ours.append(c(frame, sev, seed=seed).images)
            for j in CAMS:
                rng = make_rng(seed, "fog_plasma", frame.frame_id, CAMERA_NAMES[j])
                plasma = rf.ref_plasma(FOG_NATIVE_MAP_PX, c1, rng)
                refs[j].append(rf.to_network(rf.ref_fog_with(natives[j], arg, plasma), NET_HW))
        _check(rf, "Fog", frame, ours, refs, lvl)


def test_fog_fractal_is_imagenet_cs(rf: ModuleType) -> None:
    """Fed the same random stream, our fractal is ImageNet-C's (octave noise wibble^2, not
    wibble, which made the fog 2.6-7x rougher): same map up to float32 rounding."""
    from corruptions.camera import plasma_fractal

    for decay in (2.0, 1.7, 1.5, 1.4):
        ours = plasma_fractal(512, decay, np.random.default_rng(3))
        ref = rf.ref_plasma(512, decay, np.random.default_rng(3))
        assert np.abs(ours - ref).max() < 1e-6, decay


def test_camera_crash_draws_with_replacement_once_per_run(rf: ModuleType) -> None:
    """RoboBEV: k indices drawn with replacement, one set for the whole run; 6 (1 - (5/6)^k)
    distinct cameras on average, which is what the frame's SSIM follows."""
    c = get_corruption("camera_crash_robobev")
    a, b = demo_frame(16, 32, index=0), demo_frame(16, 32, index=5, seed=3)  # other scene
    for sev in (2, 4, 5):
        lost_a = [i for i in range(6) if not c(a, sev, seed=7).images[i].any()]
        assert lost_a == [i for i in range(6) if not c(b, sev, seed=7).images[i].any()]
        assert lost_a == sorted(set(camera_crash_robobev_draws(7)[:sev]))
    n_runs = 3000
    for lvl, sev, arg in _levels("Camera Crash", rf):
        ours = np.mean([len(set(camera_crash_robobev_draws(s)[:sev])) for s in range(n_runs)])
        expected = 6 * (1 - (5 / 6) ** arg)
        # the frame's mean SSIM is 1 - (distinct / 6) (1 - SSIM(black, clean)), SSIM(black) ~ 0:
        # 0.02 SSIM is 0.12 cameras; 0.05 is ~4 standard errors of the 3000-run mean
        assert abs(ours - expected) < 0.05, (lvl, ours, expected)
    log = c(a, 5, seed=0).meta["corruptions"][-1]
    assert len(log["draws"]) == 5
    assert log["cameras"] == sorted(set(log["draws"]), key=CAMERA_NAMES.index)


def test_frame_lost_rate_is_robobevs(rf: ModuleType) -> None:
    c = get_corruption(ROBOBEV_PRESET["Frame Lost"][0])
    small = demo_frame(16, 32)
    n_runs = 1500
    for lvl, sev, arg in _levels("Frame Lost", rf):
        lost = np.mean(
            [
                sum(not o.any() for o in c(small.replace(frame_id=f"f{r}"), sev, seed=0).images)
                for r in range(n_runs)
            ]
        )
        # the mean frame SSIM moves by (1 / 6) per lost camera: 0.02 SSIM = 0.12 cameras
        assert abs(lost - 6 * arg / 6) < 6 * SSIM_TOL, (lvl, lost)


def test_benchmark_variants_are_outside_the_catalog_and_follow_its_contract() -> None:
    """Reachable by name, not in ``--corruption all``; same frame contract as catalog entries:
    input untouched, shape and dtype kept, deterministic, any size, any OpenCV thread count."""
    variants = benchmark_variants()
    names = {c.name for c in variants}
    assert names == {"camera_crash_robobev", "color_quant_robobev", "motion_blur_imagenet_c",
                     "low_light_robobev", "snow_imagenet_c"}  # fmt: skip
    assert not names & set(list_corruptions())
    for bench, (name, _) in ROBOBEV_PRESET.items():
        assert get_corruption(name).name == name, bench
    before = cv2.getNumThreads()
    try:
        for c in variants:
            assert c.severities == (1, 2, 3, 4, 5) and c.graded and c.description and c.simulates
            for hw, sev in (((9, 13), 5), ((31, 47), 1), ((48, 96), 3)):
                f = random_frame(sev, *hw)
                keep = copy_frame(f)
                cv2.setNumThreads(1)
                out = c(f, sev, seed=4)
                cv2.setNumThreads(4)
                again = c(f, sev, seed=4)
                assert frames_equal(f, keep), c.name
                assert out.images.shape == f.images.shape and out.images.dtype == np.uint8, c.name
                assert frames_equal(out, again), c.name
                assert out.meta["corruptions"][-1]["name"] == c.name
                out.validate()
    finally:
        cv2.setNumThreads(before)
