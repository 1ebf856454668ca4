"""Camera photometric corruptions (docs/corruptions.md, "Catalog"), written on numpy + OpenCV.

All functions take and return uint8 RGB images (6, H, W, 3) in CAMERA_NAMES order, compute in
float32 in [0, 1] and round-then-clip back to uint8. Frame-level parameters (rain slant, snow fall
angle, motion-blur angle, exposure) are drawn once per frame from the ``"frame"`` stream and shared
by all six cameras; textures (streaks, flakes, noise) come from per-camera streams
(see corruptions.base for the seeding policy). Pixel sizes in the tables are native 1600x900 pixels
and are multiplied by :func:`corruptions.base.pixel_scale` for other resolutions.

Parameter tables follow ImageNet-C (Hendrycks & Dietterich, ICLR 2019; the ``imagecorruptions``
package, Apache-2.0) and RoboBEV (Xie et al., arXiv 2304.06719) where those exist, as listed in
docs/corruptions.md; the code is our own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import special, stats

from bevcontract import CAMERA_NAMES, SensorFrame

from .base import (
    NATIVE_HW,
    Context,
    expand3,
    level,
    make_rng,
    pixel_scale,
    record,
    to_float,
    to_uint8,
)
from .geometry import frame_depths_m

Images = NDArray[np.uint8]

# --- shared kernels -----------------------------------------------------------------------------


def line_kernel(
    length_px: float, sigma_px: float, angle_deg: float
) -> tuple[NDArray[np.float32], tuple[int, int]]:
    """One-sided motion-blur kernel: Gaussian weights exp(-t^2 / 2 sigma^2), t = 0..length.

    Same kernel shape as ImageNet-C's ``motion_blur`` (weights along one side of a line of
    2 r + 1 taps). Returns (kernel, anchor) for cv2.filter2D; the anchor is the t = 0 tap.
    """
    n = max(round(length_px), 1)
    t = np.arange(n, dtype=np.float64)
    w = np.exp(-(t**2) / (2.0 * max(sigma_px, 1e-3) ** 2))
    a = math.radians(angle_deg)
    dx = np.rint(t * math.cos(a)).astype(int)
    dy = np.rint(-t * math.sin(a)).astype(int)
    x0, y0 = dx.min(), dy.min()
    k = np.zeros((dy.max() - y0 + 1, dx.max() - x0 + 1), np.float64)
    np.add.at(k, (dy - y0, dx - x0), w)
    k /= k.sum()
    return k.astype(np.float32), (int(-x0), int(-y0))


def _blur_gauss(x: NDArray[np.float32], sigma_px: float) -> NDArray[np.float32]:
    """Gaussian blur; for large sigma it is done at reduced resolution (same look, far cheaper)."""
    if sigma_px < 0.3:
        return x
    if sigma_px <= 6.0:
        return cv2.GaussianBlur(x, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    f = int(sigma_px // 3)
    h, w = x.shape[:2]
    small = cv2.resize(x, (max(w // f, 1), max(h // f, 1)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / f, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _cam_rng(ctx: Context, name: str, frame: SensorFrame, cam: int) -> np.random.Generator:
    return make_rng(ctx.seed, name, frame.frame_id, CAMERA_NAMES[cam])


def _cam_rngs(ctx: Context, name: str, frame: SensorFrame) -> list[np.random.Generator]:
    """One generator per camera (``_cam_rng``), in CAMERA_NAMES order."""
    return [_cam_rng(ctx, name, frame, i) for i in range(frame.images.shape[0])]


def _per_camera(
    frame: SensorFrame, severity: int, ctx: Context, name: str, images_fn: Callable[..., NDArray[np.uint8]]
) -> SensorFrame:
    """``frame`` with ``images_fn(images, severity, rngs)`` applied (one generator per camera), logged."""
    imgs = images_fn(frame.images, severity, _cam_rngs(ctx, name, frame))
    return frame.replace(images=imgs, meta=record(frame, name, severity, ctx.seed))


def _frame_rng(ctx: Context, name: str, frame: SensorFrame) -> np.random.Generator:
    return make_rng(ctx.seed, name, frame.frame_id, "frame")


# --- native resolution, as RoboBEV runs its corruptions ------------------------------------------

#: How a native 1600 x 900 image is taken to a smaller network input when we emulate "corrupt at
#: native resolution, then resize" (the ``*_robobev`` / ``*_imagenet_c`` variants): a box average
#: over the native pixels each output pixel covers (cv2.INTER_AREA). Camera BEV pipelines resize
#: with averaging filters, which is what averages native-resolution noise down; a NEAREST resize
#: (BEVCar's own loader) keeps per-pixel noise as it is, so the catalog's versions apply there.
NATIVE_DOWNSAMPLE = cv2.INTER_AREA


def from_native(x: NDArray[np.float32], hw: tuple[int, int]) -> NDArray[np.float32]:
    """A native-resolution layer resized to ``hw`` the way the network input is (see above)."""
    h, w = hw
    if x.shape[:2] == (h, w):
        return x
    shrink = h * w < x.shape[0] * x.shape[1]
    return cv2.resize(x, (w, h), interpolation=NATIVE_DOWNSAMPLE if shrink else cv2.INTER_LINEAR)


def to_native(image: Images) -> Images:
    """Stand-in for the native 1600 x 900 image behind a network-size one (bicubic up-sampling).

    Images at or above native size are returned as they are.
    """
    h, w = image.shape[:2]
    if h * w >= NATIVE_HW[0] * NATIVE_HW[1]:
        return image
    return cv2.resize(image, (NATIVE_HW[1], NATIVE_HW[0]), interpolation=cv2.INTER_CUBIC)


# --- P1 low light -------------------------------------------------------------------------------

LOW_LIGHT_PEAK = (0.60, 0.50, 0.40, 0.30, 0.20)  # c, RoboBEV LowLight, indexed s-1
LOW_LIGHT_LAMBDA = (600.0, 250.0, 120.0, 50.0, 30.0)  # photons at full scale, 10 x [60 .. 3]
LOW_LIGHT_READ_SIGMA = (0.008, 0.012, 0.018, 0.026, 0.038)  # 0.1 x ImageNet-C gaussian sigmas
_U_BITS = 12  # low-light quantile table resolution: 4096 uniform bins per input level


@lru_cache(maxsize=1)
def _normal_table() -> NDArray[np.float32]:
    """65536 standard-normal quantiles at (i + 0.5) / 65536: a uint16 index draws N(0, 1)."""
    return special.ndtri((np.arange(65536) + 0.5) / 65536.0).astype(np.float32)


@lru_cache(maxsize=16)
def _low_light_table(severity: int, lo: int, hi: int, truncate: bool = False) -> NDArray[np.uint8]:
    """(256 * 4096,) uint8 quantile table of the low-light output for each input level.

    For input level L the output is round(255 clip(K / lambda + sigma N)) with
    K ~ Poisson(lambda y_L), y_L = ((L - lo) / (hi - lo))^2 c. Its exact distribution over the 256
    output values (Poisson pmf x Gaussian bin probabilities) is inverted at 4096 uniform quantiles,
    so one 12-bit uniform per pixel and one look-up give the shot + read noise sample (exact up to
    the 1/4096 quantisation of the uniform). Cached per (level, frame range): ~0.1-0.3 s to build.
    ``truncate`` gives floor instead of round (RoboBEV casts with ``np.uint8``).
    """
    c = level(LOW_LIGHT_PEAK, severity)
    lam = level(LOW_LIGHT_LAMBDA, severity)
    sigma = level(LOW_LIGHT_READ_SIGMA, severity)
    a, b = lo / 255.0, max(hi, lo + 1) / 255.0
    y = np.clip((np.arange(256) / 255.0 - a) / (b - a), 0.0, 1.0) ** 2 * c
    # upper bin edges of outputs 0..254
    upper = (np.arange(255) + (1.0 if truncate else 0.5)) / 255.0
    u = (np.arange(1 << _U_BITS) + 0.5) / (1 << _U_BITS)
    table = np.empty((256, 1 << _U_BITS), np.uint8)
    for i in range(256):
        m = lam * y[i]
        sd = math.sqrt(m)
        k = np.arange(max(0, int(m - 8 * sd - 5)), int(m + 8 * sd + 6))
        pmf = stats.poisson.pmf(k, m) if m > 0 else (k == 0).astype(np.float64)
        cdf = pmf @ special.ndtr((upper[None, :] - k[:, None] / lam) / sigma)
        cdf = np.append(cdf / pmf.sum(), 1.0)
        table[i] = np.minimum(np.searchsorted(cdf, u, side="left"), 255)
    table.setflags(write=False)
    return table.reshape(-1)


def low_light_images(
    images: Images, severity: int, rngs: list[np.random.Generator], per_image_range: bool = False
) -> Images:
    """Gamma-2 tone curve then Poisson shot noise and Gaussian read noise (RoboBEV LowLight).

    y = ((x - a) / (b - a))^2 * c; y <- Poisson(lambda y) / lambda; y <- y + N(0, sigma^2);
    out = round(255 clip(y)). a, b are the min / max over the six images of the frame
    (frame-consistent exposure); ``per_image_range`` reproduces RoboBEV's per-image normalisation.
    Parameters are indexed with severity - 1 (RoboBEV indexes ``[severity]``; their easy/mid/hard
    = our 3/4/5). Sampling uses the exact output distribution per input level
    (:func:`_low_light_table`), ~20x faster than ``Generator.poisson`` plus a normal draw.
    """
    out = np.empty_like(images)
    frame_table = (
        None
        if per_image_range
        else _low_light_table(severity, int(images.min()), int(images.max()))
    )
    for i in range(images.shape[0]):
        table = (
            _low_light_table(severity, int(images[i].min()), int(images[i].max()))
            if per_image_range
            else frame_table
        )
        n = images[i].size
        u = np.frombuffer(rngs[i].bytes(2 * n), np.uint16) >> np.uint16(16 - _U_BITS)
        idx = images[i].reshape(-1).astype(np.int32) << _U_BITS
        idx |= u
        out[i] = table[idx].reshape(images[i].shape)
    return out


def low_light(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Night / low light with sensor noise (P1)."""
    return _per_camera(frame, severity, ctx, "low_light", low_light_images)


@lru_cache(maxsize=16)
def _low_light_tone(severity: int, lo: int, hi: int) -> NDArray[np.float32]:
    """(256,) float32 noise-free tone curve ((L - lo) / (hi - lo))^2 c per input level L."""
    c = level(LOW_LIGHT_PEAK, severity)
    a, b = lo / 255.0, max(hi, lo + 1) / 255.0
    return (np.clip((np.arange(256) / 255.0 - a) / (b - a), 0.0, 1.0) ** 2 * c).astype(np.float32)


def low_light_robobev_images(
    images: Images, severity: int, rngs: list[np.random.Generator]
) -> Images:
    """RoboBEV's LowLight as RoboBEV runs it: on the native 1600 x 900 image, then resized.

    Same tone curve and Poisson-Gaussian tables as :func:`low_light_images`, with RoboBEV's
    choices: the range (a, b) of each image on its own, and truncation to uint8 at native size.
    The noise is drawn at native resolution (on a bicubic up-sampled stand-in of the image) and
    box-averaged to the image size (:data:`NATIVE_DOWNSAMPLE`), as the network-input resize
    averages it; the tone curve itself is applied at the image's own size, so edges stay as sharp
    as in the input. At 448 x 896 the averaging divides the noise variance by ~5: with the noise
    applied at network size (``low_light``) the image is 0.06-0.10 SSIM worse than RoboBEV's.
    """
    out = np.empty_like(images)
    hw = images.shape[1:3]
    for i in range(images.shape[0]):
        lo, hi = int(images[i].min()), int(images[i].max())
        tone = _low_light_tone(severity, lo, hi)
        native = to_native(images[i])
        table = _low_light_table(severity, lo, hi, truncate=True)
        n = native.size
        idx = np.frombuffer(rngs[i].bytes(2 * n), np.uint16) >> np.uint16(16 - _U_BITS)
        idx = idx.astype(np.int32)
        idx |= native.reshape(-1).astype(np.int32) << _U_BITS
        noisy = table[idx].reshape(native.shape)
        # the noise (and truncation) of every native pixel, averaged down to the image size
        noise = cv2.LUT(noisy, np.arange(256, dtype=np.float32) / np.float32(255.0))
        noise -= cv2.LUT(native, tone)
        y = from_native(noise, hw)
        y += cv2.LUT(images[i], tone)
        out[i] = to_uint8(y)
    return out


def low_light_robobev(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Night / low light as RoboBEV / nuScenes-C produces it (P1, benchmark variant)."""
    return _per_camera(frame, severity, ctx, "low_light_robobev", low_light_robobev_images)


# --- P2 rain ------------------------------------------------------------------------------------

RAIN_DENSITY = (1.0, 2.0, 4.0, 7.0, 10.0)  # streaks per 10^4 px
RAIN_LENGTH_PX = (20, 30, 40, 50, 60)  # native px
RAIN_WIDTH_PX = (1, 1, 2, 2, 3)  # native px
RAIN_OPACITY = (0.15, 0.20, 0.25, 0.30, 0.35)
RAIN_VEIL_BETA = (0.002, 0.004, 0.007, 0.010, 0.015)  # 1/m
RAIN_DARKEN = (0.95, 0.90, 0.85, 0.80, 0.70)
RAIN_WET_BLUR_PX = (0.0, 0.5, 1.0, 1.5, 2.0)  # native px
AIRLIGHT = 0.8


def _streak_layer(
    hw: tuple[int, int], severity: int, slant_deg: float, rng: np.random.Generator
) -> NDArray[np.float32]:
    """(H, W) float32 streak alpha in [0, 1]: anti-aliased lines, then a 0.7 px Gaussian.

    Streak attributes are drawn for the level-5 count and the first n(s) are drawn, so the streaks
    of level s are a subset of those of level s + 1 (common random numbers).
    """
    h, w = hw
    ps = pixel_scale(hw)
    n_max = round(RAIN_DENSITY[-1] * h * w / 1e4)
    n = round(level(RAIN_DENSITY, severity) * h * w / 1e4)
    xy = rng.random((n_max, 2)) * np.array([w, h])
    ang = np.radians(slant_deg + rng.normal(0.0, 3.0, n_max))
    inten = rng.uniform(0.6, 1.0, n_max)
    length = level(RAIN_LENGTH_PX, severity) * ps
    thick = max(1, round(level(RAIN_WIDTH_PX, severity) * ps))
    layer = np.zeros((h, w), np.uint8)
    dx, dy = length * np.sin(ang), length * np.cos(ang)
    shift = 4  # sub-pixel precision bits for cv2.line
    p0 = np.rint(xy * (1 << shift)).astype(np.int64)
    p1 = np.rint((xy + np.stack([dx, dy], axis=1)) * (1 << shift)).astype(np.int64)
    col = np.rint(inten * 255).astype(int)
    for j in range(n):
        cv2.line(
            layer,
            (int(p0[j, 0]), int(p0[j, 1])),
            (int(p1[j, 0]), int(p1[j, 1])),
            int(col[j]),
            thick,
            cv2.LINE_AA,
            shift,
        )
    s = to_float(layer)
    return cv2.GaussianBlur(s, (0, 0), max(0.7 * ps, 0.4))


def rain_images(
    images: Images,
    depths_m: NDArray[np.float32],
    severity: int,
    frame_rng: np.random.Generator,
    rngs: list[np.random.Generator],
) -> Images:
    """Rain (P2, ours): streaks, veil (Koschmieder on ground pseudo-depth), darkening, wet blur.

    Frame-level slant U(-15, 15) deg shared by all cameras; per camera streak layer S.
    y = (x t + A (1 - t)) k, blurred by sigma_b, then y (1 - a S) + 0.9 a S.
    """
    hw = images.shape[1:3]
    ps = pixel_scale(hw)
    slant = float(frame_rng.uniform(-15.0, 15.0))
    beta = level(RAIN_VEIL_BETA, severity)
    k = np.float32(level(RAIN_DARKEN, severity))
    a = np.float32(level(RAIN_OPACITY, severity))
    sb = level(RAIN_WET_BLUR_PX, severity) * ps
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        t = np.exp(np.float32(-beta) * depths_m[i])
        y = to_float(images[i])
        y *= expand3(t * k)
        y += expand3((1.0 - t) * np.float32(AIRLIGHT) * k)
        y = _blur_gauss(y, sb)
        s = a * _streak_layer(hw, severity, slant, rngs[i])
        y *= expand3(1.0 - s)
        y += expand3(np.float32(0.9) * s)
        out[i] = to_uint8(y)
    return out


def rain(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Rain streaks, veil and wet-lens blur (P2)."""
    name = "rain"
    depths = frame_depths_m(frame.pix_T_cam, frame.ego_T_cam, frame.image_hw)
    rngs = _cam_rngs(ctx, name, frame)
    imgs = rain_images(frame.images, depths, severity, _frame_rng(ctx, name, frame), rngs)
    return frame.replace(images=imgs, meta=record(frame, name, severity, ctx.seed))


# --- P3 fog -------------------------------------------------------------------------------------

FOG_MOR_M = (600.0, 300.0, 150.0, 75.0, 40.0)  # meteorological optical range
FOG_BETA = tuple(2.996 / m for m in FOG_MOR_M)  # ~ (0.005, 0.010, 0.020, 0.040, 0.075) 1/m


def fog_depth_images(images: Images, depths_m: NDArray[np.float32], severity: int) -> Images:
    """Koschmieder fog I = J t + A (1 - t), t = exp(-beta d), beta = 2.996 / MOR (P3b).

    d is the ground-plane pseudo-depth from each camera's calibration; levels 1-3 match the
    Foggy Cityscapes attenuation coefficients (Sakaridis et al., IJCV 2018), 4-5 dense fog.
    """
    beta = level(FOG_BETA, severity)
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        t = np.exp(np.float32(-beta) * depths_m[i])
        y = to_float(images[i])
        y *= expand3(t)
        y += expand3((1.0 - t) * np.float32(AIRLIGHT))
        out[i] = to_uint8(y)
    return out


def fog_depth(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Depth-dependent fog (P3b), deterministic."""
    depths = frame_depths_m(frame.pix_T_cam, frame.ego_T_cam, frame.image_hw)
    imgs = fog_depth_images(frame.images, depths, severity)
    return frame.replace(images=imgs, meta=record(frame, "fog", severity, ctx.seed))


FOG_PLASMA = ((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4))  # ImageNet-C (c0, c1)


def plasma_fractal(
    mapsize: int, wibble_decay: float, rng: np.random.Generator
) -> NDArray[np.float32]:
    """(mapsize, mapsize) diamond-square fractal in [0, 1]; mapsize a power of two.

    Our vectorised implementation of the algorithm of ImageNet-C's fog: each pass sets the square
    centres to the mean of their 4 corners, then the diamond points to the mean of their 4
    neighbours, each plus noise ``wibble * U(-wibble, wibble)``, halving the step and dividing
    ``wibble`` (100 at the start) by ``wibble_decay``. The noise amplitude is wibble squared, as in
    ImageNet-C, so an octave is ``wibble_decay ** 2`` weaker than the one before it; with amplitude
    ``wibble`` the fog would be 2.6-7x rougher than ImageNet-C's.
    """
    m = np.zeros((mapsize, mapsize), np.float64)
    step = mapsize
    wibble = 100.0
    while step >= 2:
        half = step // 2
        # squares: centres get the mean of the 4 corners (toroidal wrap)
        corners = m[0:mapsize:step, 0:mapsize:step]
        mean = (
            corners
            + np.roll(corners, -1, 0)
            + np.roll(corners, -1, 1)
            + np.roll(np.roll(corners, -1, 0), -1, 1)
        ) / 4
        noise = wibble * rng.uniform(-wibble, wibble, mean.shape)
        m[half:mapsize:step, half:mapsize:step] = mean + noise
        # diamonds: edge midpoints get the mean of their 4 neighbours
        c = m[0:mapsize:step, 0:mapsize:step]
        s = m[half:mapsize:step, half:mapsize:step]
        # points (row = k*step, col = k*step + half): neighbours left/right corners, up/down centres
        d1 = (c + np.roll(c, -1, 1) + s + np.roll(s, 1, 0)) / 4
        m[0:mapsize:step, half:mapsize:step] = d1 + wibble * rng.uniform(-wibble, wibble, d1.shape)
        # points (row = k*step + half, col = k*step): neighbours up/down corners, left/right centres
        d2 = (c + np.roll(c, -1, 0) + s + np.roll(s, 1, 1)) / 4
        m[half:mapsize:step, 0:mapsize:step] = d2 + wibble * rng.uniform(-wibble, wibble, d2.shape)
        step = half
        wibble /= wibble_decay
    m -= m.min()
    m /= max(m.max(), 1e-12)
    return m.astype(np.float32)


#: Side of ImageNet-C's fractal for a native image: the next power of two >= 1600 px.
FOG_NATIVE_MAP_PX = 1 << math.ceil(math.log2(max(NATIVE_HW)))
FOG_MAX_MAP_PX = 512  # our fractal is drawn at most this size and resampled


def fog_plasma_images(images: Images, severity: int, rngs: list[np.random.Generator]) -> Images:
    """ImageNet-C fog (P3a): x += c0 * plasma; out = x * max(x0) / (max(x0) + c0).

    As RoboBEV runs it: ImageNet-C draws a 2048 x 2048 fractal for the native 1600 x 900 image and
    uses its top-left 900 x 1600 part, and the network input is a resize of that. We draw the
    fractal at a quarter of that (at most 512 px, half the image's power-of-two side at least),
    take the same part of it (rows 900 / 2048, columns 1600 / 2048) and resample it to the image
    size. The octaves this drops are finer than a network pixel and weaker by ``c1 ** 2`` each.
    """
    c0, c1 = level(FOG_PLASMA, severity)
    h, w = images.shape[1:3]
    side = 1 << math.ceil(math.log2(max(h, w)))
    mapsize = min(max(side // 2, 32), FOG_MAX_MAP_PX)
    ch = max(round(mapsize * NATIVE_HW[0] / FOG_NATIVE_MAP_PX), 1)
    cw = max(round(mapsize * NATIVE_HW[1] / FOG_NATIVE_MAP_PX), 1)
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        x = to_float(images[i])
        mx = float(x.max())
        p = plasma_fractal(mapsize, c1, rngs[i])[:ch, :cw]
        p = cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR)
        x += expand3(np.float32(c0) * p)
        x *= np.float32(mx / (mx + c0))
        out[i] = to_uint8(x)
    return out


def fog_plasma(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """ImageNet-C / RoboBEV fog (P3a) for comparability."""
    return _per_camera(frame, severity, ctx, "fog_plasma", fog_plasma_images)


# --- P4 snow ------------------------------------------------------------------------------------

#: ImageNet-C snow (mean, std, zoom, threshold, blur radius px, blur sigma px, base blend)
SNOW = (
    (0.1, 0.3, 3.0, 0.5, 10, 4, 0.8),
    (0.2, 0.3, 2.0, 0.5, 12, 4, 0.7),
    (0.55, 0.3, 4.0, 0.9, 12, 8, 0.7),
    (0.55, 0.3, 4.5, 0.85, 12, 8, 0.65),
    (0.55, 0.3, 2.5, 0.85, 12, 12, 0.55),
)


@lru_cache(maxsize=64)
def _bilinear_spread(zoom: float) -> float:
    """Std factor of iid noise after cv2 bilinear up-sampling by ``zoom`` (averaged over pixels).

    Per axis the variance factor at fractional offset u is u^2 + (1 - u)^2; 1 for zoom 1, ~0.63
    for zoom >= 2.
    """
    x = np.arange(math.ceil(zoom * 64))
    src = (x + 0.5) / zoom - 0.5
    u = src - np.floor(src)
    g = float(np.mean(u**2 + (1 - u) ** 2))
    return g  # 2-D std factor: sqrt(g_x * g_y) = g


def snow_images(
    images: Images, severity: int, frame_rng: np.random.Generator, rngs: list[np.random.Generator]
) -> Images:
    """ImageNet-C snow (P4): zoomed Gaussian flake field, thresholded, motion-blurred, added twice.

    The flake field is drawn directly at (H / cell, W / cell) and bilinearly up-sampled, which is
    what ImageNet-C's centre-crop-and-zoom of an H x W field amounts to; cell = zoom x pixel_scale
    (RoboBEV applies the zoom at native 1600 x 900), at least 1 px, with the field's spread
    corrected
    for the clamp (see :func:`_bilinear_spread`) so the flake cover does not depend on resolution.
    Note: ImageNet-C's levels 2 and 3 have about the same flake cover at native resolution (level 3
    has fewer, brighter, more blurred flakes); the table is kept for comparability. The fall angle
    U(-135, -45) deg is drawn once per frame. The blur radius / sigma are RoboBEV's native-pixel
    values scaled to the image size.
    """
    mu, sd, zoom, thr, radius, sig, blend = level(SNOW, severity)
    h, w = images.shape[1:3]
    ps = pixel_scale((h, w))
    angle = float(frame_rng.uniform(-135.0, -45.0))
    cell_px = max(
        zoom * ps, 1.0
    )  # ImageNet-C's zoom in native px (RoboBEV applies it at 1600 x 900)
    # the bilinear zoom averages neighbouring samples, which lowers the field's spread and thereby
    # the flake cover; where the cell is clamped to 1 px, scale the spread to what it is at native
    sd_eff = sd * _bilinear_spread(zoom) / _bilinear_spread(cell_px)
    kernel, anchor = line_kernel((2 * radius + 1) * ps, sig * ps, angle)
    out = np.empty_like(images)
    sh, sw = max(math.ceil(h / cell_px), 2), max(math.ceil(w / cell_px), 2)
    for i in range(images.shape[0]):
        x = to_float(images[i])
        field = rngs[i].normal(mu, sd_eff, (sh, sw)).astype(np.float32)
        layer = cv2.resize(field, (w, h), interpolation=cv2.INTER_LINEAR)
        layer[layer < thr] = 0.0
        np.clip(layer, 0.0, 1.0, out=layer)
        layer = cv2.filter2D(layer, -1, kernel, anchor=anchor, borderType=cv2.BORDER_REFLECT)
        gray = expand3(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) * np.float32(1.5) + np.float32(0.5))
        np.maximum(x, gray, out=gray)
        gray *= np.float32(1 - blend)
        x *= np.float32(blend)
        x += gray
        x += expand3(layer + layer[::-1, ::-1])
        out[i] = to_uint8(x)
    return out


def snow(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Falling snow (P4)."""
    name = "snow"
    rngs = _cam_rngs(ctx, name, frame)
    imgs = snow_images(frame.images, severity, _frame_rng(ctx, name, frame), rngs)
    return frame.replace(images=imgs, meta=record(frame, name, severity, ctx.seed))


def imagenet_c_motion_kernel(
    radius_px: int, sigma_px: float, angle_deg: float, scale_yx: tuple[float, float] = (1.0, 1.0)
) -> tuple[NDArray[np.float32], tuple[int, int]]:
    """ImageNet-C's motion-blur kernel (2 r + 1 Gaussian taps along a line) for cv2.filter2D.

    Tap t (weight exp(-t^2 / 2 sigma^2), normalised) reads the pixel at
    (y + ceil(t sin a - 1/2), x + ceil(t cos a - 1/2)) of the image ImageNet-C blurs, which is
    what its sum of shifted copies amounts to (borders: replicate). ``scale_yx`` maps those
    offsets into another pixel grid (e.g. native px -> network px, (H / 900, W / 1600)); a tap
    that falls between pixels is split bilinearly, so the kernel is the native one as the resized
    image sees it. Returns (kernel, anchor).
    """
    t = np.arange(2 * radius_px + 1, dtype=np.float64)
    wts = np.exp(-(t**2) / (2.0 * sigma_px**2))
    wts /= wts.sum()
    a = math.radians(angle_deg)
    py = np.ceil(t * math.sin(a) - 0.5) * scale_yx[0]
    px = np.ceil(t * math.cos(a) - 0.5) * scale_yx[1]
    iy, ix = np.floor(py).astype(int), np.floor(px).astype(int)
    uy, ux = py - iy, px - ix
    y0, x0 = int(iy.min()), int(ix.min())
    k = np.zeros((int(iy.max()) - y0 + 2, int(ix.max()) - x0 + 2), np.float64)
    for dy, dx, wy in ((0, 0, 1 - uy), (1, 0, uy)):
        np.add.at(k, (iy - y0 + dy, ix - x0), wts * wy * (1 - ux))
        np.add.at(k, (iy - y0 + dy, ix - x0 + 1), wts * wy * ux)
    return k.astype(np.float32), (-x0, -y0)


def snow_layer_native(severity: int, angle_deg: float, rng: np.random.Generator) -> Images:
    """ImageNet-C's flake layer for a native 1600 x 900 image, as uint8 (it rounds the layer).

    N(c0, c1) over the centre 1 / c2 of the image, zoomed back by c2 (bilinear, corners aligned
    like scipy's ``zoom(order=1)``; drawing just the crop is the same as drawing the whole field
    and cropping), zero below c3, clipped, motion-blurred (radius c4, sigma c5 native px).
    """
    mu, sd, zoom, thr, radius, sig, _ = level(SNOW, severity)
    h, w = NATIVE_HW
    ch, cw = math.ceil(h / zoom), math.ceil(w / zoom)
    field = rng.normal(mu, sd, (ch, cw)).astype(np.float32)
    zh, zw = round(ch * zoom), round(cw * zoom)  # scipy's zoomed size, then cut to h x w
    m = np.array([[(cw - 1) / (zw - 1), 0.0, 0.0], [0.0, (ch - 1) / (zh - 1), 0.0]])
    layer = cv2.warpAffine(
        field, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip
    layer[layer < thr] = 0.0
    np.clip(layer, 0.0, 1.0, out=layer)
    kernel, anchor = imagenet_c_motion_kernel(radius, sig, angle_deg)
    layer = cv2.filter2D(layer, -1, kernel, anchor=anchor, borderType=cv2.BORDER_REPLICATE)
    return to_uint8(layer)


def _snow_whiten(x: NDArray[np.float32], blend: float) -> NDArray[np.float32]:
    """ImageNet-C's snowy base c6 x + (1 - c6) max(x, 1.5 gray + 0.5), in place of ``x``.

    The gray uses RoboBEV's weights: it passes mmdet's BGR images to ImageNet-C's RGB-to-gray.
    """
    gray = expand3(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) * np.float32(1.5) + np.float32(0.5))
    np.maximum(x, gray, out=gray)
    gray *= np.float32(1 - blend)
    x *= np.float32(blend)
    x += gray
    return x


def snow_imagenet_c_images(
    images: Images, severity: int, rngs: list[np.random.Generator]
) -> Images:
    """ImageNet-C snow as RoboBEV runs it: made at 1600 x 900, then resized (P4 variant).

    The flake layer is made at native size (:func:`snow_layer_native`, fall angle
    U(-135, -45) deg per camera as in ImageNet-C) and added, with its 180-degree rotation, to the
    whitened base of a native-size stand-in of the image (bicubic), clipped there as ImageNet-C
    clips; what the snow changed is box-averaged to the image size (:data:`NATIVE_DOWNSAMPLE`) and
    added to the whitened image itself, so edges keep the input's sharpness. Unlike ``snow``,
    whose flakes are drawn at the image's own size, this keeps the averaging of the resize, which
    makes the fine flakes of levels 1-2 fainter (``snow`` is 0.03-0.12 SSIM worse at RoboBEV's
    levels 1-3).
    """
    blend = level(SNOW, severity)[6]
    hw = images.shape[1:3]
    lut = np.arange(256, dtype=np.float32) / np.float32(255.0)
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        angle = float(rngs[i].uniform(-135.0, -45.0))
        layer = cv2.LUT(snow_layer_native(severity, angle, rngs[i]), lut)
        base = _snow_whiten(to_float(to_native(images[i])), blend)
        snowy = base + expand3(layer + layer[::-1, ::-1])
        np.clip(snowy, 0.0, 1.0, out=snowy)
        snowy -= base
        x = _snow_whiten(to_float(images[i]), blend)
        x += from_native(snowy, hw)
        out[i] = to_uint8(x)
    return out


def snow_imagenet_c(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Falling snow as RoboBEV / nuScenes-C produces it (P4, benchmark variant)."""
    return _per_camera(frame, severity, ctx, "snow_imagenet_c", snow_imagenet_c_images)


# --- P5 brightness / over-exposure --------------------------------------------------------------

BRIGHTNESS_V = (0.1, 0.2, 0.3, 0.4, 0.5)  # ImageNet-C brightness, HSV value offset


@lru_cache(maxsize=8)
def _brightness_gain(c: float) -> NDArray[np.float32]:
    """(256,) gain min(V + c, 1) / V per HSV value V (index V * 255); V = 0 maps to 0."""
    v = np.arange(256, dtype=np.float64) / 255.0
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(v > 0, np.minimum(v + c, 1.0) / v, 0.0)
    return g.astype(np.float32)


def brightness_images(images: Images, severity: int) -> Images:
    """ImageNet-C brightness (P5a): HSV V <- clip(V + c), H and S kept.

    With H and S fixed, HSV->RGB is linear in V, so each channel becomes x * min(V + c, 1) / V with
    V = max(r, g, b), and black pixels become gray c: exact, and cheaper than an HSV round trip
    (the gain is a 256-entry table over V).
    """
    c = float(level(BRIGHTNESS_V, severity))
    gain_lut = _brightness_gain(c)
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        r, g, b = cv2.split(images[i])
        v = cv2.max(cv2.max(r, g), b)
        y = to_float(images[i])
        y *= expand3(cv2.LUT(v, gain_lut))
        black = v == 0
        if black.any():
            y[black] = min(c, 1.0)
        out[i] = to_uint8(y)
    return out


def brightness(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Brighter scene (P5a), same for all cameras, deterministic."""
    imgs = brightness_images(frame.images, severity)
    return frame.replace(images=imgs, meta=record(frame, "brightness", severity, ctx.seed))


OVEREXPOSURE_GAIN = (1.5, 2.0, 2.5, 3.0, 4.0)
OVEREXPOSURE_BLOOM_PX = 20.0  # native px
_GAMMA = 2.2


@lru_cache(maxsize=1)
def _linear_lut() -> NDArray[np.float32]:
    return ((np.arange(256) / 255.0) ** _GAMMA).astype(np.float32)


def overexposure_images(images: Images, severity: int) -> Images:
    """Over-exposure with bloom (P5b, ours): linearise (gamma 2.2), gain g, add blurred excess.

    lin' = g lin + blur(max(g lin - 1, 0), 20 native px); clip; re-encode with gamma 1 / 2.2.
    The bloom blur runs at reduced resolution.
    """
    g = np.float32(level(OVEREXPOSURE_GAIN, severity))
    lin_lut = _linear_lut() * g
    sigma = OVEREXPOSURE_BLOOM_PX * pixel_scale(images.shape[1:3])
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        lin = cv2.LUT(images[i], lin_lut)
        excess = np.maximum(lin - np.float32(1.0), np.float32(0.0))
        lin += _blur_gauss(excess, sigma)
        np.clip(lin, 0.0, 1.0, out=lin)
        out[i] = to_uint8(np.power(lin, np.float32(1.0 / _GAMMA)))
    return out


def overexposure(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Over-exposure / glare bloom (P5b), all cameras, deterministic."""
    imgs = overexposure_images(frame.images, severity)
    return frame.replace(images=imgs, meta=record(frame, "overexposure", severity, ctx.seed))


# --- P6 motion blur -----------------------------------------------------------------------------

MOTION_BLUR = ((10, 3), (15, 5), (15, 8), (15, 12), (20, 15))  # ImageNet-C (radius, sigma) px


def motion_blur_images(images: Images, severity: int, angle_deg: float) -> Images:
    """ImageNet-C motion blur (P6a): one-sided Gaussian line kernel of 2 r + 1 taps at an angle.

    The anchors draw the angle per camera; we use one angle per frame (camera shake of the rig).
    A single cv2.filter2D replaces ImageNet-C's loop of shifted copies.
    """
    r, s = level(MOTION_BLUR, severity)
    ps = pixel_scale(images.shape[1:3])
    kernel, anchor = line_kernel((2 * r + 1) * ps, s * ps, angle_deg)
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        out[i] = cv2.filter2D(images[i], -1, kernel, anchor=anchor, borderType=cv2.BORDER_REFLECT)
    return out


def motion_blur(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Camera-shake motion blur (P6a)."""
    name = "motion_blur"
    angle = float(_frame_rng(ctx, name, frame).uniform(-45.0, 45.0))
    imgs = motion_blur_images(frame.images, severity, angle)
    return frame.replace(images=imgs, meta=record(frame, name, severity, ctx.seed, angle_deg=angle))


def motion_blur_imagenet_c_images(
    images: Images, severity: int, angles_deg: Sequence[float]
) -> Images:
    """ImageNet-C motion blur as RoboBEV runs it: at 1600 x 900, then resized (P6a variant).

    Blur and resize are linear, so blurring the native image and resizing it is the same as
    blurring the resized image with the native kernel mapped into its pixel grid
    (:func:`imagenet_c_motion_kernel` with scale (H / 900, W / 1600): the resize is not uniform)
    plus the resize's own averaging, which the clean image shares. ``motion_blur`` scales the
    kernel by one isotropic factor and rounds it to whole pixels, 0.01-0.03 SSIM milder per angle.
    """
    r, s = level(MOTION_BLUR, severity)
    h, w = images.shape[1:3]
    scale = (h / NATIVE_HW[0], w / NATIVE_HW[1])
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        kernel, anchor = imagenet_c_motion_kernel(r, s, angles_deg[i], scale)
        out[i] = cv2.filter2D(
            images[i], -1, kernel, anchor=anchor, borderType=cv2.BORDER_REPLICATE
        )
    return out


def motion_blur_imagenet_c(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Motion blur as RoboBEV / nuScenes-C produces it (P6a, benchmark variant): an
    independent angle U(-45, 45) deg per camera, as ImageNet-C draws one per image."""
    name = "motion_blur_imagenet_c"
    n = frame.images.shape[0]
    angles = [float(_cam_rng(ctx, name, frame, i).uniform(-45.0, 45.0)) for i in range(n)]
    imgs = motion_blur_imagenet_c_images(frame.images, severity, angles)
    meta = record(frame, name, severity, ctx.seed, angle_deg=[round(a, 6) for a in angles])
    return frame.replace(images=imgs, meta=meta)


EGO_BLUR_ZOOM = (0.02, 0.04, 0.06, 0.08, 0.10)  # Dong et al. ImageMotionBlurFrontBack / LeftRight
_RADIAL_CAMERAS = ("CAM_FRONT", "CAM_BACK")


def zoom_blur_image(image: Images, zoom: float, centre_xy: tuple[float, float]) -> Images:
    """Radial blur: mean of the image magnified about ``centre_xy`` by factors 1 .. 1 + zoom.

    Uses recursive doubling: I <- (I + magnify(I, f^(2^j))) / 2 for j < K averages 2^K
    geometrically spaced zooms with only K warps; K is chosen so consecutive samples are at most
    ~1.5 px apart at the image corners.
    """
    h, w = image.shape[:2]
    cx, cy = centre_xy
    r_max = max(math.hypot(px - cx, py - cy) for px in (0, w) for py in (0, h))
    k = int(min(max(math.ceil(math.log2(zoom * r_max / 1.5 + 1.0)), 1), 7))
    n = 1 << k
    f = (1.0 + zoom) ** (1.0 / (n - 1))
    acc = image.astype(np.float32)
    for j in range(k):
        s = f ** (1 << j)
        m = np.array([[1 / s, 0, cx * (1 - 1 / s)], [0, 1 / s, cy * (1 - 1 / s)]], np.float64)
        warped = cv2.warpAffine(
            acc,
            m,
            (w, h),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        acc += warped
        acc *= np.float32(0.5)
    return np.clip(np.rint(acc), 0, 255).astype(np.uint8)


def ego_motion_blur_images(
    images: Images, pix_T_cam: NDArray[np.floating], severity: int
) -> Images:
    """Forward ego-motion blur (P6b): radial for CAM_FRONT / CAM_BACK, horizontal for the sides.

    Radial: zoom blur about the principal point up to 1 + z; sides: horizontal box of z W / 2 px.
    z from Dong et al. (CVPR 2023) with their front/back vs side assignment corrected
    (docs/corruptions.md, P6b); both are resolution-independent (relative to W).
    """
    z = level(EGO_BLUR_ZOOM, severity)
    w = images.shape[2]
    out = np.empty_like(images)
    for i, name in enumerate(CAMERA_NAMES[: images.shape[0]]):
        if name in _RADIAL_CAMERAS:
            out[i] = zoom_blur_image(
                images[i], z, (float(pix_T_cam[i][0, 2]), float(pix_T_cam[i][1, 2]))
            )
        else:
            length = max(round(z * w / 2), 1)
            out[i] = cv2.blur(images[i], (length, 1), borderType=cv2.BORDER_REFLECT)
    return out


def ego_motion_blur(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Blur from forward driving during the exposure (P6b), deterministic."""
    imgs = ego_motion_blur_images(frame.images, frame.pix_T_cam, severity)
    return frame.replace(images=imgs, meta=record(frame, "ego_motion_blur", severity, ctx.seed))


# --- P7 colour quantisation, P8 JPEG ------------------------------------------------------------

COLOR_QUANT_BITS = (6, 5, 4, 3, 2)  # RoboBEV ColorQuant 5 - s for easy/mid/hard = our 3/4/5


def color_quant_images(images: Images, severity: int) -> Images:
    """Keep the top b bits of every channel (PIL ImageOps.posterize)."""
    b = level(COLOR_QUANT_BITS, severity)
    return images & np.uint8((0xFF << (8 - b)) & 0xFF)


def color_quant(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Low bit depth / banding (P7), deterministic."""
    imgs = color_quant_images(frame.images, severity)
    return frame.replace(images=imgs, meta=record(frame, "color_quant", severity, ctx.seed))


def color_quant_robobev_images(images: Images, severity: int) -> Images:
    """RoboBEV's ColorQuant as RoboBEV runs it: posterized at 1600 x 900, then resized (P7 variant).

    The image is up-sampled to a native-size stand-in (bicubic), posterized there and
    box-averaged back (:data:`NATIVE_DOWNSAMPLE`): the average of native pixels on both sides of
    a band edge gives the in-between values RoboBEV's network input has, which posterizing the
    network-size image (``color_quant``) does not (0.01-0.06 SSIM more damage at 2-4 bits).
    Detail finer than a network pixel, which the stand-in lacks, also dithers RoboBEV's bands;
    that part cannot be recovered from a network-size image.
    """
    mask = np.uint8((0xFF << (8 - level(COLOR_QUANT_BITS, severity))) & 0xFF)
    hw = images.shape[1:3]
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        native = to_native(images[i]) & mask
        if native.shape[:2] == hw:
            out[i] = native
        else:
            out[i] = cv2.resize(native, (hw[1], hw[0]), interpolation=NATIVE_DOWNSAMPLE)
    return out


def color_quant_robobev(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Low bit depth as RoboBEV / nuScenes-C produces it (P7, benchmark variant)."""
    imgs = color_quant_robobev_images(frame.images, severity)
    return frame.replace(images=imgs, meta=record(frame, "color_quant_robobev", severity, ctx.seed))


JPEG_QUALITY = (25, 18, 15, 10, 7)  # ImageNet-C jpeg_compression


def jpeg_images(images: Images, severity: int) -> Images:
    """Encode/decode with OpenCV's libjpeg at quality q (one fixed encoder for bit-identity)."""
    q = level(JPEG_QUALITY, severity)
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(images[i], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q]
        )
        if not ok:
            raise RuntimeError("cv2.imencode failed to encode JPEG")
        out[i] = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def jpeg(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Lossy compression artefacts (P8), deterministic."""
    imgs = jpeg_images(frame.images, severity)
    return frame.replace(images=imgs, meta=record(frame, "jpeg", severity, ctx.seed))


# --- extras from the ImageNet-C tables (docs/corruptions.md, X1-X3) ----------------------------

GAUSSIAN_NOISE_SIGMA = (0.08, 0.12, 0.18, 0.26, 0.38)  # ImageNet-C gaussian_noise
DEFOCUS_RADIUS_PX = (3, 4, 6, 8, 10)  # ImageNet-C defocus_blur radius, taken as native px
DEFOCUS_ALIAS_PX = (0.1, 0.5, 0.5, 0.5, 0.5)
CONTRAST_FACTOR = (0.4, 0.3, 0.2, 0.1, 0.05)  # ImageNet-C contrast


def gaussian_noise_images(images: Images, severity: int, rngs: list[np.random.Generator]) -> Images:
    """ImageNet-C Gaussian noise: x + N(0, sigma^2) (table look-up normals)."""
    sigma = np.float32(level(GAUSSIAN_NOISE_SIGMA, severity))
    normal = _normal_table()
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        g = normal[np.frombuffer(rngs[i].bytes(2 * images[i].size), np.uint16)].reshape(
            images[i].shape
        )
        g *= sigma
        g += to_float(images[i])
        out[i] = to_uint8(g)
    return out


def gaussian_noise(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Sensor noise without the low-light tone curve."""
    return _per_camera(frame, severity, ctx, "gaussian_noise", gaussian_noise_images)


def disk_kernel(radius_px: float, alias_sigma_px: float) -> NDArray[np.float32]:
    """Normalised disk (ImageNet-C defocus kernel shape) with area-coverage weights.

    Each tap is the fraction of an 8 x 8 sub-sample grid of its pixel inside the disk, so radii
    below one pixel (small images) still blur a little instead of collapsing to the identity.
    """
    r = max(radius_px, 0.25)
    n = math.ceil(r + 0.5)
    sub = (np.arange(8) + 0.5) / 8 - 0.5
    yy, xx = np.mgrid[-n : n + 1, -n : n + 1].astype(np.float64)
    sy = yy[..., None, None] + sub[None, None, :, None]
    sx = xx[..., None, None] + sub[None, None, None, :]
    k = (sx**2 + sy**2 <= r**2).mean(axis=(2, 3)).astype(np.float32)
    if alias_sigma_px > 0.05:
        k = cv2.GaussianBlur(k, (0, 0), alias_sigma_px)
    return k / k.sum()


def defocus_blur(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """ImageNet-C defocus blur: disk kernel, radius in native px scaled to the image size."""
    ps = pixel_scale(frame.image_hw)
    k = disk_kernel(level(DEFOCUS_RADIUS_PX, severity) * ps, level(DEFOCUS_ALIAS_PX, severity) * ps)
    imgs = np.stack([cv2.filter2D(im, -1, k, borderType=cv2.BORDER_REFLECT) for im in frame.images])
    return frame.replace(images=imgs, meta=record(frame, "defocus_blur", severity, ctx.seed))


def contrast(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """ImageNet-C contrast: (x - mean) c + mean, mean over each image."""
    c = np.float32(level(CONTRAST_FACTOR, severity))
    out = np.empty_like(frame.images)
    for i in range(frame.images.shape[0]):
        x = to_float(frame.images[i])
        m = np.float32(x.mean())
        x -= m
        x *= c
        x += m
        out[i] = to_uint8(x)
    return frame.replace(images=out, meta=record(frame, "contrast", severity, ctx.seed))


GLARE_SUN_RADIUS_PX = (30, 40, 50, 60, 70)  # Dong et al. ImagePointAddSun, native px


def glare(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Sun in CAM_FRONT (P5b glare variant): a sun disk plus over-exposure with bloom, one camera.

    The disk (radius from Dong et al.'s ImagePointAddSun, native px scaled) is placed at a seeded
    position in the upper half of CAM_FRONT (same position at every level) and added in linear
    light before the over-exposure gain of the same level, so the bloom spreads around it.
    """
    name = "glare"
    cam = CAMERA_NAMES.index("CAM_FRONT")
    h, w = frame.image_hw
    ps = pixel_scale((h, w))
    rng = _frame_rng(ctx, name, frame)
    cx, cy = rng.uniform(0.15, 0.85) * w, rng.uniform(0.05, 0.45) * h
    radius = level(GLARE_SUN_RADIUS_PX, severity) * ps
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.hypot(xx - cx, yy - cy)
    sun = np.clip((radius - d) / max(1.5 * ps, 0.5) + 0.5, 0.0, 1.0) * 4.0  # linear-light excess
    g = np.float32(level(OVEREXPOSURE_GAIN, severity))
    lin = cv2.LUT(frame.images[cam], _linear_lut() * g)
    lin += expand3(sun.astype(np.float32))
    excess = np.maximum(lin - np.float32(1.0), np.float32(0.0))
    lin += _blur_gauss(excess, OVEREXPOSURE_BLOOM_PX * ps)
    np.clip(lin, 0.0, 1.0, out=lin)
    imgs = frame.images.copy()
    imgs[cam] = to_uint8(np.power(lin, np.float32(1.0 / _GAMMA)))
    return frame.replace(
        images=imgs,
        meta=record(
            frame, name, severity, ctx.seed, camera="CAM_FRONT", sun_xy_px=[float(cx), float(cy)]
        ),
    )
