"""How closely ``--preset robobev`` reproduces RoboBEV's corruptions as RoboBEV runs them.

    python benchmarks/robobev_fidelity.py [--seeds 3] [--reference auto|own|imagecorruptions]
                                          [--height 448 --width 896] [--fast] [--texture]
                                          [--only Fog,Snow] [--check-references]

RoboBEV (nuScenes-C) corrupts the native 1600 x 900 camera image and the network sees a resize of
it. Our pipeline corrupts the network-size image. For every preset corruption and level this
prints SSIM and PSNR against the clean network-size image for

* **ours**: the preset's registry entry at the preset's severity, on the network-size frame;
* **ref**: RoboBEV's corruption at RoboBEV's own argument, on the native image, then resized to the
  network size with a box average (``corruptions.camera.NATIVE_DOWNSAMPLE``),

and the differences (ours - ref), averaged over ``--seeds`` draws (Fog: at least 16). Images:
CAM_FRONT of the demo scene rendered at native size (``corruptions.demo_frame``; ``--fast``
renders it at network size and up-samples it) and a natural photo (scikit-image's astronaut when
scikit-image is installed, else matplotlib's Grace Hopper sample, cropped to 16:9 and
up-sampled); ``--texture`` adds a seeded 1/f texture made at native size, whose detail finer than
a network pixel no network-size corruption can see. Camera Crash and Frame Lost score the mean
SSIM of all six cameras over 3000 runs (black-out commutes with the resize).

The reference implementations below are written from RoboBEV's and ImageNet-C's published
definitions (RoboBEV ``corruptions/project/mmdet3d_plugin/corruptions.py``, ImageNet-C /
imagecorruptions 1.1.2 ``corruptions.py``), including what RoboBEV does around them: the images it
hands over are mmdet's BGR arrays and results are cast with ``np.uint8`` (truncation). With
``--reference imagecorruptions`` (``auto``: when it imports) fog, snow, motion blur and brightness
come from the imagecorruptions package itself, seeded through ``np.random.seed``; LowLight,
ColorQuant, CameraCrash and FrameLost are RoboBEV's own code, so they always use the
implementations here. tests/test_robobev_preset.py runs the same comparison on the own
implementations.
"""

from __future__ import annotations

import argparse
import math
import sys
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageOps
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bevcontract import CAMERA_NAMES, SensorFrame  # noqa: E402
from corruptions import get_corruption  # noqa: E402
from corruptions.base import NATIVE_HW  # noqa: E402
from corruptions.camera import NATIVE_DOWNSAMPLE  # noqa: E402
from corruptions.demo_frame import demo_frame  # noqa: E402
from corruptions.registry import ROBOBEV_LEVELS, ROBOBEV_PRESET  # noqa: E402

Image8 = NDArray[np.uint8]
RefFn = Callable[[Image8, int, np.random.Generator], Image8]

#: The argument RoboBEV passes for easy / mid / hard (nuScenes-C, RoboBEV docs/CREATE.md).
ROBOBEV_ARGS: dict[str, tuple[int, int, int]] = {
    "Camera Crash": (2, 4, 5),
    "Frame Lost": (2, 4, 5),
    "Color Quant": (1, 2, 3),
    "Motion Blur": (2, 4, 5),
    "Brightness": (2, 4, 5),
    "Low Light": (2, 3, 4),
    "Fog": (2, 4, 5),
    "Snow": (1, 2, 3),
}
#: Corruptions that act on the set of cameras of a frame, not on one image.
FRAME_LEVEL = ("Camera Crash", "Frame Lost")
#: Runs averaged for the frame-level corruptions (their outcome is a random set of cameras).
FRAME_LEVEL_RUNS = 3000
SELECTION_HW = (16, 32)  # frame size the frame-level corruptions pick their cameras on
#: Draws at least averaged per level: the fog's fractal varies a lot from draw to draw
#: (SSIM std ~0.025 per image), the other corruptions' outcome hardly.
MIN_DRAWS = {"Fog": 16}
NET_HW = (448, 896)  # BEVCar's network input
SSIM_SIGMA_PX = 1.5  # Gaussian window of SSIM (Wang et al. 2004), as scikit-image's
SSIM_WIN_PX = 11
SSIM_K = (0.01, 0.03)
PHOTO_UPSAMPLE = cv2.INTER_CUBIC
TEXTURE_SEED = 7


# --- metrics ------------------------------------------------------------------------------------


def ssim(a: Image8, b: Image8) -> float:
    """Mean SSIM of two uint8 RGB images (Gaussian window sigma 1.5, per channel, data range 255,
    border of half a window left out), the same definition as scikit-image's
    ``structural_similarity(gaussian_weights=True, channel_axis=-1)``; written out here so no
    dependency is needed."""
    x, y = a.astype(np.float64), b.astype(np.float64)
    c1, c2 = (SSIM_K[0] * 255) ** 2, (SSIM_K[1] * 255) ** 2

    def blur(z: NDArray[np.float64]) -> NDArray[np.float64]:
        win = (SSIM_WIN_PX, SSIM_WIN_PX)
        return cv2.GaussianBlur(z, win, SSIM_SIGMA_PX, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    p = SSIM_WIN_PX // 2
    return float(s[p:-p, p:-p].mean())


def psnr(a: Image8, b: Image8) -> float:
    """PSNR in dB of two uint8 images (inf for identical ones)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


# --- RoboBEV / ImageNet-C references (per image, native size, as RoboBEV calls them) --------------


def _truncate(x: NDArray[np.floating]) -> Image8:
    """RoboBEV's cast of a [0, 255] float result: ``np.uint8`` drops the fraction."""
    return np.clip(x, 0, 255).astype(np.uint8)


def ref_plasma(mapsize: int, decay: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """ImageNet-C's diamond-square height map in [0, 1]: noise ``wibble * U(-wibble, wibble)``."""
    grid = np.zeros((mapsize, mapsize))
    step, wibble = mapsize, 100.0

    def noisy(mean: NDArray[np.float64]) -> NDArray[np.float64]:
        return mean + wibble * rng.uniform(-wibble, wibble, mean.shape)

    while step >= 2:
        half = step // 2
        corner = grid[::step, ::step]
        right, down = np.roll(corner, -1, 1), np.roll(corner, -1, 0)
        grid[half::step, half::step] = noisy((corner + right + down + np.roll(down, -1, 1)) / 4)
        corner, centre = grid[::step, ::step], grid[half::step, half::step]
        right, down = np.roll(corner, -1, 1), np.roll(corner, -1, 0)
        # edge midpoints: the two corners of their edge and the two centres beside it
        grid[::step, half::step] = noisy((corner + right + centre + np.roll(centre, 1, 0)) / 4)
        grid[half::step, ::step] = noisy((corner + down + centre + np.roll(centre, 1, 1)) / 4)
        step = half
        wibble /= decay
    grid -= grid.min()
    return grid / grid.max()


FOG_TABLE = [(1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4)]  # ImageNet-C (c0, c1)


def ref_fog(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
    """ImageNet-C fog: add c0 x plasma (map side = next power of two of the image side)."""
    h, w = img.shape[:2]
    side = 1 << (max(h, w) - 1).bit_length()
    return ref_fog_with(img, severity, ref_plasma(side, FOG_TABLE[severity - 1][1], rng))


def ref_fog_with(img: Image8, severity: int, plasma: NDArray[np.float64]) -> Image8:
    """ImageNet-C fog with a given height map: x + c0 p, rescaled by max(x) / (max(x) + c0)."""
    c0 = FOG_TABLE[severity - 1][0]
    h, w = img.shape[:2]
    x = img / 255.0
    top = x.max()
    x = x + c0 * plasma[:h, :w, None]
    return _truncate(np.clip(x * top / (top + c0), 0, 1) * 255)


def ref_motion(
    img: NDArray[np.floating], radius: int, sigma: float, angle_deg: float
) -> NDArray[np.float32]:
    """ImageNet-C's motion blur: Gaussian-weighted sum of 2 r + 1 copies of the image, copy i
    shifted by (-ceil(i sin a - 1/2), -ceil(i cos a - 1/2)) with its edge pixels repeated."""
    width = 2 * radius + 1
    k = np.exp(-(np.arange(width) ** 2) / (2 * sigma**2))
    k /= k.sum()
    sy, sx = math.sin(math.radians(angle_deg)), math.cos(math.radians(angle_deg))
    h, w = img.shape[:2]
    pad = width + 1
    widths = [(pad, pad), (pad, pad)] + [(0, 0)] * (img.ndim - 2)
    padded = np.pad(img.astype(np.float32), widths, mode="edge")
    out = np.zeros(img.shape, np.float32)
    for i in range(width):
        dy, dx = -math.ceil(i * sy - 0.5), -math.ceil(i * sx - 0.5)
        if abs(dy) >= h or abs(dx) >= w:
            break
        out += np.float32(k[i]) * padded[pad - dy : pad - dy + h, pad - dx : pad - dx + w]
    return out


def ref_motion_blur(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
    """ImageNet-C motion_blur, angle U(-45, 45) per image."""
    return ref_motion_blur_at(img, severity, float(rng.uniform(-45, 45)))


def ref_motion_blur_at(img: Image8, severity: int, angle_deg: float) -> Image8:
    """ImageNet-C motion_blur at a given angle."""
    r, s = [(10, 3), (15, 5), (15, 8), (15, 12), (20, 15)][severity - 1]
    return _truncate(np.clip(ref_motion(img, r, s, angle_deg), 0, 255))


def ref_snow(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
    """ImageNet-C snow; ``img`` is what RoboBEV hands over (BGR), gray taken as if it were RGB."""
    mu, sd, zoom, thr, radius, sig, blend = [
        (0.1, 0.3, 3, 0.5, 10, 4, 0.8),
        (0.2, 0.3, 2, 0.5, 12, 4, 0.7),
        (0.55, 0.3, 4, 0.9, 12, 8, 0.7),
        (0.55, 0.3, 4.5, 0.85, 12, 8, 0.65),
        (0.55, 0.3, 2.5, 0.85, 12, 12, 0.55),
    ][severity - 1]
    h, w = img.shape[:2]
    x = img.astype(np.float32) / 255.0
    field = rng.normal(mu, sd, (h, w))
    ch, cw = math.ceil(h / zoom), math.ceil(w / zoom)
    t, l = (h - ch) // 2, (w - cw) // 2
    layer = ndimage.zoom(field[t : t + ch, l : l + cw], zoom, order=1)[:h, :w]
    layer[layer < thr] = 0
    layer = np.clip(layer, 0, 1)
    layer = ref_motion(layer, radius, sig, rng.uniform(-135, -45))
    layer = (np.round(layer * 255).astype(np.uint8) / 255.0)[..., None]
    gray = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None]
    x = blend * x + (1 - blend) * np.maximum(x, gray * 1.5 + 0.5)
    return _truncate(np.clip(x + layer + np.rot90(layer, 2), 0, 1) * 255)


def ref_brightness(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
    """ImageNet-C brightness: HSV value + c (cv2's float HSV conversion)."""
    c = [0.1, 0.2, 0.3, 0.4, 0.5][severity - 1]
    hsv = cv2.cvtColor(img.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)
    hsv[..., 2] = np.clip(hsv[..., 2] + c, 0, 1)
    return _truncate(np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 1) * 255)


def ref_color_quant(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
    """RoboBEV ColorQuant: PIL posterize to 5 - severity bits."""
    return np.asarray(ImageOps.posterize(Image.fromarray(img), 5 - severity))


def ref_low_light(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
    """RoboBEV LowLight: its lists are indexed with ``[severity]``; range of this image only."""
    c = [0.60, 0.50, 0.40, 0.30, 0.20][severity]
    lam = 10 * [60, 25, 12, 5, 3][severity]
    sigma = 0.1 * [0.08, 0.12, 0.18, 0.26, 0.38][severity]
    x = img / 255.0
    y = ((x - x.min()) / (x.max() - x.min())) ** 2 * c
    y = np.clip(rng.poisson(y * lam) / lam, 0, 1)
    y = np.clip(y + rng.normal(0.0, sigma, y.shape), 0, 1)
    return _truncate(y * 255)


OWN_REFS: dict[str, RefFn] = {
    "Color Quant": ref_color_quant,
    "Motion Blur": ref_motion_blur,
    "Brightness": ref_brightness,
    "Low Light": ref_low_light,
    "Fog": ref_fog,
    "Snow": ref_snow,
}


def ref_camera_crash(n_cameras: int, severity: int, rng: np.random.Generator) -> list[int]:
    """RoboBEV CameraCrash: ``severity`` indices drawn with replacement, once."""
    return sorted({int(i) for i in rng.choice(n_cameras, size=severity)})


def ref_frame_lost(n_cameras: int, severity: int, rng: np.random.Generator) -> list[int]:
    """RoboBEV FrameLost: each camera lost with probability severity / 6."""
    return [i for i in range(n_cameras) if rng.random() < severity / 6.0]


def imagecorruptions_refs() -> dict[str, RefFn] | None:
    """Fog, snow, motion blur and brightness from the imagecorruptions package, or None.

    Version 1.1.2 imports ``pkg_resources`` (gone from setuptools >= 81) only to locate its frost
    pictures; a stand-in module is installed for that import when setuptools has none.
    """
    try:
        import pkg_resources  # noqa: F401, PLC0415
    except ImportError:
        shim = types.ModuleType("pkg_resources")
        def resource_filename(pkg: str, name: str) -> str:
            return str(Path(sys.modules[pkg].__file__ or "").parent / name)

        shim.resource_filename = resource_filename  # type: ignore[attr-defined]
        sys.modules["pkg_resources"] = shim
    try:
        from imagecorruptions import corrupt  # noqa: PLC0415
    except Exception:  # noqa: BLE001 - missing or broken package: fall back to our references
        return None

    def wrap(name: str) -> RefFn:
        def fn(img: Image8, severity: int, rng: np.random.Generator) -> Image8:
            np.random.seed(int(rng.integers(2**31)))  # the package draws from the global RNG
            return corrupt(img, severity=severity, corruption_name=name)

        return fn

    return {
        "Motion Blur": wrap("motion_blur"),
        "Brightness": wrap("brightness"),
        "Fog": wrap("fog"),
        "Snow": wrap("snow"),
    }


def check_references(native_rgb: Image8, seed: int = 0) -> dict[str, int]:
    """Max |difference| in grey levels between our references and imagecorruptions' own functions
    when both draw from the same legacy ``np.random`` stream (the package uses the global one;
    ``RandomState`` has the same methods). Needs imagecorruptions; raises ImportError without it."""
    if imagecorruptions_refs() is None:
        raise ImportError("imagecorruptions does not import here")
    from imagecorruptions import corruptions as ic  # noqa: PLC0415

    bgr = np.ascontiguousarray(native_rgb[..., ::-1])
    out = {}
    for name, ours, theirs, sev in (
        ("fog", ref_fog, ic.fog, 4),
        ("snow", ref_snow, ic.snow, 2),
        ("motion_blur", ref_motion_blur, ic.motion_blur, 4),
        ("brightness", ref_brightness, ic.brightness, 5),
    ):
        np.random.seed(seed)
        a = np.uint8(theirs(bgr.copy(), sev))
        b = ours(bgr.copy(), sev, np.random.RandomState(seed))  # type: ignore[arg-type]
        out[name] = int(np.abs(a.astype(np.int16) - b).max())
    return out


def robobev_as_run(
    fn: RefFn, native_rgb: Image8, severity: int, rng: np.random.Generator, hw: tuple[int, int]
) -> Image8:
    """RoboBEV's corruption on the native image (handed over as BGR), then the network resize."""
    out = fn(np.ascontiguousarray(native_rgb[..., ::-1]), severity, rng)[..., ::-1]
    return to_network(np.ascontiguousarray(out), hw)


def to_network(native_rgb: Image8, hw: tuple[int, int]) -> Image8:
    """The network-size image of a native one (box average, ``NATIVE_DOWNSAMPLE``)."""
    return cv2.resize(native_rgb, (hw[1], hw[0]), interpolation=NATIVE_DOWNSAMPLE)


# --- inputs -------------------------------------------------------------------------------------


def texture_native(seed: int = TEXTURE_SEED) -> Image8:
    """A seeded colour 1/f-noise image at native size: detail at every scale down to one native
    pixel (a stress case: a photo's optics and JPEG soften the finest of it)."""
    h, w = NATIVE_HW
    rng = np.random.default_rng(seed)
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.rfftfreq(w)[None, :]
    amp = 1.0 / np.maximum(np.hypot(fy, fx), 1.0 / max(h, w))
    out = np.empty((h, w, 3), np.float64)
    for ch in range(3):
        spec = amp * np.exp(2j * np.pi * rng.random(amp.shape))
        f = np.fft.irfft2(spec, s=(h, w))
        out[..., ch] = (f - f.mean()) / f.std()
    out = 0.5 + 0.18 * (0.7 * out + 0.3 * out.mean(axis=2, keepdims=True))
    return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)


def _widescreen(img: Image8) -> Image8:
    """The top 16:9 part of a photo, up-sampled to native size (bicubic)."""
    crop = img[: img.shape[1] * 9 // 16]
    return cv2.resize(crop, (NATIVE_HW[1], NATIVE_HW[0]), interpolation=PHOTO_UPSAMPLE)


def hopper_native() -> Image8:
    """Matplotlib's sample photo (Grace Hopper; matplotlib is a dependency) at native size."""
    from matplotlib import cbook  # noqa: PLC0415

    with cbook.get_sample_data("grace_hopper.jpg") as f:
        return _widescreen(np.asarray(Image.open(f).convert("RGB")))


def photo_native() -> tuple[str, Image8]:
    """(name, image): scikit-image's astronaut when scikit-image is installed, else Grace Hopper."""
    try:
        from skimage import data  # noqa: PLC0415
    except ImportError:
        return "hopper", hopper_native()
    return "astronaut", _widescreen(data.astronaut())


def render_native(fast: bool) -> Image8:
    """CAM_FRONT of the demo scene at native size (``fast``: rendered at 448 x 896, up-sampled)."""
    cam = CAMERA_NAMES.index("CAM_FRONT")
    if fast:
        img = demo_frame(*NET_HW).images[cam]
        return cv2.resize(img, (NATIVE_HW[1], NATIVE_HW[0]), interpolation=PHOTO_UPSAMPLE)
    return demo_frame(*NATIVE_HW).images[cam]


# --- the comparison -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    """One (image, corruption, level) line of the table."""

    image: str
    bench: str
    level: str
    ours_name: str
    ours_sev: int
    ref_arg: int
    ssim_ours: float
    ssim_ref: float
    psnr_ours: float
    psnr_ref: float

    @property
    def dssim(self) -> float:
        return self.ssim_ours - self.ssim_ref

    @property
    def dpsnr(self) -> float:
        return self.psnr_ours - self.psnr_ref


def network_frame(images: Sequence[Image8], hw: tuple[int, int]) -> SensorFrame:
    """A six-camera demo frame at ``hw`` whose first cameras are replaced by ``images``."""
    base = demo_frame(*hw)
    imgs = base.images.copy()
    for i, img in enumerate(images):
        imgs[i] = img
    return base.replace(images=imgs)


def _mean(v: Sequence[float]) -> float:
    finite = [x for x in v if math.isfinite(x)]
    return float(np.mean(finite)) if finite else math.inf


def image_rows(
    named_native: Sequence[tuple[str, Image8]],
    refs: dict[str, RefFn],
    seeds: int,
    hw: tuple[int, int] = NET_HW,
    only: Sequence[str] | None = None,
) -> list[Row]:
    """Rows for the per-image preset corruptions on each (name, native image)."""
    clean = [to_network(img, hw) for _, img in named_native]
    frame = network_frame(clean, hw)
    rows = []
    for bench, (name, sevs) in ROBOBEV_PRESET.items():
        if bench in FRAME_LEVEL or (only and bench not in only):
            continue
        corruption = get_corruption(name)
        draws = max(seeds, MIN_DRAWS.get(bench, 1))
        for lvl, sev, arg in zip(ROBOBEV_LEVELS, sevs, ROBOBEV_ARGS[bench], strict=True):
            ours = [corruption(frame, sev, seed=s).images for s in range(draws)]
            for j, (img_name, native) in enumerate(named_native):
                refd = [
                    robobev_as_run(refs[bench], native, arg, np.random.default_rng([s, j]), hw)
                    for s in range(draws)
                ]
                rows.append(
                    Row(
                        img_name, bench, lvl, name, sev, arg,
                        _mean([ssim(o[j], clean[j]) for o in ours]),
                        _mean([ssim(r, clean[j]) for r in refd]),
                        _mean([psnr(o[j], clean[j]) for o in ours]),
                        _mean([psnr(r, clean[j]) for r in refd]),
                    )  # fmt: skip
                )
    return rows


def frame_rows(
    hw: tuple[int, int] = NET_HW,
    runs: int = FRAME_LEVEL_RUNS,
    only: Sequence[str] | None = None,
) -> list[Row]:
    """Rows for Camera Crash and Frame Lost: mean SSIM / PSNR of all six cameras over ``runs``.

    Which cameras go black does not depend on the image size, so the corruptions run on a small
    frame and each black camera is scored with the SSIM / PSNR of black against the clean
    ``hw`` camera image.
    """
    clean = demo_frame(*hw).images
    small = demo_frame(*SELECTION_HW)
    black = np.zeros_like(clean[0])
    s_black = [ssim(black, c) for c in clean]
    p_black = [psnr(black, c) for c in clean]

    def score(lost: Sequence[int]) -> tuple[float, float]:
        s = [s_black[i] if i in lost else 1.0 for i in range(len(clean))]
        p = [p_black[i] for i in lost]
        return float(np.mean(s)), (_mean(p) if p else math.inf)

    refs = {"Camera Crash": ref_camera_crash, "Frame Lost": ref_frame_lost}
    rows = []
    for bench in FRAME_LEVEL:
        if only and bench not in only:
            continue
        name, sevs = ROBOBEV_PRESET[bench]
        corruption = get_corruption(name)
        for lvl, sev, arg in zip(ROBOBEV_LEVELS, sevs, ROBOBEV_ARGS[bench], strict=True):
            ours, ref = [], []
            for r in range(runs):
                run = small.replace(frame_id=f"fidelity-{r}", meta={})
                out = corruption(run, sev, seed=r).images
                ours.append(score([i for i in range(len(clean)) if not out[i].any()]))
                ref.append(score(refs[bench](len(clean), arg, np.random.default_rng(r))))
            rows.append(
                Row(
                    "6 cameras", bench, lvl, name, sev, arg,
                    float(np.mean([o[0] for o in ours])), float(np.mean([o[0] for o in ref])),
                    _mean([o[1] for o in ours]), _mean([o[1] for o in ref]),
                )  # fmt: skip
            )
    return rows


def format_rows(rows: Sequence[Row]) -> str:
    """A fixed-width table of the rows."""
    head = (
        f"{'image':<12} {'corruption':<13} {'level':<5} {'ours (severity)':<27} {'ref':>3} "
        f"{'SSIM ours':>9} {'SSIM ref':>9} {'dSSIM':>7} "
        f"{'PSNR ours':>9} {'PSNR ref':>9} {'dPSNR':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        ours = f"{r.ours_name} ({r.ours_sev})"
        lines.append(
            f"{r.image:<12} {r.bench:<13} {r.level:<5} {ours:<27} {r.ref_arg:>3} "
            f"{r.ssim_ours:9.4f} {r.ssim_ref:9.4f} {r.dssim:+7.4f} "
            f"{r.psnr_ours:9.2f} {r.psnr_ref:9.2f} {r.dpsnr:+7.2f}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=3, help="draws averaged per image and level")
    p.add_argument("--reference", choices=("auto", "own", "imagecorruptions"), default="auto")
    p.add_argument("--height", type=int, default=NET_HW[0])
    p.add_argument("--width", type=int, default=NET_HW[1])
    p.add_argument(
        "--fast", action="store_true", help="render the demo scene at network size, up-sampled"
    )
    p.add_argument("--only", default="", help="comma-separated benchmark names, e.g. 'Fog,Snow'")
    p.add_argument(
        "--texture", action="store_true", help="also score a 1/f texture made at native size"
    )
    p.add_argument(
        "--check-references",
        action="store_true",
        help="only compare our references with imagecorruptions on the same random stream",
    )
    args = p.parse_args(argv)
    refs = dict(OWN_REFS)
    label = "own implementations (RoboBEV / ImageNet-C definitions)"
    if args.reference != "own":
        ic = imagecorruptions_refs()
        if ic is None and args.reference == "imagecorruptions":
            print("imagecorruptions does not import here; use --reference own", file=sys.stderr)
            return 2
        if ic is not None:
            refs.update(ic)
            label = (
                "imagecorruptions 1.1.2 (fog, snow, motion blur, brightness) "
                "+ own (RoboBEV's own code)"
            )
    hw = (args.height, args.width)
    photo_name, photo = photo_native()
    if args.check_references:
        try:
            diffs = check_references(photo)
        except ImportError as err:
            print(f"--check-references: {err}", file=sys.stderr)
            return 2
        print("max |ours - imagecorruptions| in grey levels, same random stream:", diffs)
        return 0
    only = [s.strip() for s in args.only.split(",") if s.strip()] or None
    images = [("demo render", render_native(args.fast)), (photo_name, photo)]
    if args.texture:
        images.append(("1/f texture", texture_native()))
    rows = image_rows(images, refs, args.seeds, hw, only)
    rows += frame_rows(hw, only=only)
    resize = "INTER_AREA" if NATIVE_DOWNSAMPLE == cv2.INTER_AREA else str(NATIVE_DOWNSAMPLE)
    print(
        f"reference: {label}; network input {hw[0]} x {hw[1]}, native {NATIVE_HW[0]} x "
        f"{NATIVE_HW[1]}, resize {resize}, seeds {args.seeds}"
    )
    print(format_rows(rows))
    for img in dict.fromkeys(r.image for r in rows):
        worst = max(abs(r.dssim) for r in rows if r.image == img)
        print(f"largest |dSSIM| on {img}: {worst:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
