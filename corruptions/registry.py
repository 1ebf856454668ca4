"""The corruption registry: names, descriptions, severities, parameter tables, and look-up.

Names:
* plain names (``rain``, ``radar_dropout``, ...), see :func:`list_corruptions`;
* benchmark reproductions (``snow_imagenet_c``, ``camera_crash_robobev``, ...), see
  :func:`benchmark_variants`, used by the presets;
* per-sensor variants ``camera_crash:<CAMERA>`` and ``radar_outage:<RADAR>`` (binary);
* composites ``"a+b+..."`` (or ``"night+rain"`` with the aliases in ALIASES), applied in stage
  order (scene -> optics -> exposure/noise -> compression -> transport; docs/corruptions.md,
  "Stage order and composites") unless ``order="given"``.
"""

from __future__ import annotations

from collections.abc import Sequence

from bevcontract import CAMERA_NAMES, RADAR_NAMES

from . import camera as cam
from . import camera_failures as cf
from . import radar as rad
from .base import (
    STAGE_COMPRESSION,
    STAGE_EXPOSURE,
    STAGE_OPTICS,
    STAGE_RADAR,
    STAGE_SCENE,
    STAGE_TRANSPORT,
    Corruption,
    CorruptionError,
)
from .compose import compose

_IMAGENET_C = "ImageNet-C (Hendrycks & Dietterich, ICLR 2019; imagecorruptions corruptions.py)"
_ROBOBEV = (
    "RoboBEV (Xie et al., arXiv 2304.06719; corruptions/project/mmdet3d_plugin/corruptions.py)"
)
_DONG = "Dong et al., CVPR 2023 (3D_Corruptions_AD)"


def _c(**kw) -> Corruption:
    return Corruption(**kw)


_BASE: tuple[Corruption, ...] = (
    # camera photometric
    _c(
        name="low_light",
        group="camera",
        fn=cam.low_light,
        stage=STAGE_EXPOSURE,
        description="gamma-2 tone curve to peak c, Poisson shot noise, Gaussian read noise",
        simulates="night / low light with sensor noise",
        params={
            "peak_c": cam.LOW_LIGHT_PEAK,
            "lambda": cam.LOW_LIGHT_LAMBDA,
            "read_sigma": cam.LOW_LIGHT_READ_SIGMA,
        },
        anchor=_ROBOBEV + " LowLight (indexed s-1)",
    ),
    _c(
        name="rain",
        group="camera",
        fn=cam.rain,
        stage=STAGE_SCENE,
        description="slanted anti-aliased streaks, depth veil, darkening, wet-lens blur",
        simulates="rain (streaks, scattering veil, overcast, wet optics)",
        params={
            "streaks_per_1e4px": cam.RAIN_DENSITY,
            "length_px": cam.RAIN_LENGTH_PX,
            "opacity": cam.RAIN_OPACITY,
            "veil_beta_per_m": cam.RAIN_VEIL_BETA,
            "darken": cam.RAIN_DARKEN,
            "wet_blur_px": cam.RAIN_WET_BLUR_PX,
        },
    ),
    _c(
        name="fog",
        group="camera",
        fn=cam.fog_depth,
        stage=STAGE_SCENE,
        description="Koschmieder fog on ground-plane pseudo-depth, beta = 2.996 / MOR",
        simulates="fog (visibility 600 .. 40 m)",
        params={"MOR_m": cam.FOG_MOR_M},
        anchor="Foggy Cityscapes betas (Sakaridis et al., IJCV 2018) for levels 1-3",
    ),
    _c(
        name="fog_plasma",
        group="camera",
        fn=cam.fog_plasma,
        stage=STAGE_SCENE,
        description="ImageNet-C plasma-fractal haze at native geometry (RoboBEV's Fog, not "
        "depth dependent)",
        simulates="fog / haze (ImageNet-C style)",
        params={"c0_c1": cam.FOG_PLASMA},
        anchor=_IMAGENET_C + " fog",
    ),
    _c(
        name="snow",
        group="camera",
        fn=cam.snow,
        stage=STAGE_SCENE,
        description="ImageNet-C snow: zoomed flake field, motion-blurred, whitened base",
        simulates="falling snow",
        params={"c0..c6": cam.SNOW},
        anchor=_IMAGENET_C + " snow",
    ),
    _c(
        name="brightness",
        group="camera",
        fn=cam.brightness,
        stage=STAGE_EXPOSURE,
        description="HSV value + c, same for all cameras",
        simulates="bright scene / strong sunlight",
        params={"dV": cam.BRIGHTNESS_V},
        anchor=_IMAGENET_C + " brightness",
    ),
    _c(
        name="overexposure",
        group="camera",
        fn=cam.overexposure,
        stage=STAGE_EXPOSURE,
        description="linear gain g with clipped highlights and bloom",
        simulates="over-exposure / glare",
        params={"gain": cam.OVEREXPOSURE_GAIN},
    ),
    _c(
        name="motion_blur",
        group="camera",
        fn=cam.motion_blur,
        stage=STAGE_OPTICS,
        description="one-sided Gaussian line kernel, one random angle per frame",
        simulates="camera shake motion blur",
        params={"radius_sigma_px": cam.MOTION_BLUR},
        anchor=_IMAGENET_C + " motion_blur",
    ),
    _c(
        name="ego_motion_blur",
        group="camera",
        fn=cam.ego_motion_blur,
        stage=STAGE_OPTICS,
        description="radial zoom blur on CAM_FRONT/BACK, horizontal blur on the side cameras",
        simulates="blur from fast forward driving",
        params={"zoom": cam.EGO_BLUR_ZOOM},
        anchor=_DONG + " ImageMotionBlurFrontBack/LeftRight, assignment corrected",
    ),
    _c(
        name="color_quant",
        group="camera",
        fn=cam.color_quant,
        stage=STAGE_COMPRESSION,
        description="keep the top b bits per channel (posterize)",
        simulates="low bit depth / banding",
        params={"bits": cam.COLOR_QUANT_BITS},
        anchor=_ROBOBEV + " ColorQuant",
    ),
    _c(
        name="jpeg",
        group="camera",
        fn=cam.jpeg,
        stage=STAGE_COMPRESSION,
        description="OpenCV libjpeg encode/decode at quality q",
        simulates="lossy compression / transmission",
        params={"quality": cam.JPEG_QUALITY},
        anchor=_IMAGENET_C + " jpeg_compression",
    ),
    _c(
        name="glare",
        group="camera",
        fn=cam.glare,
        stage=STAGE_EXPOSURE,
        description="sun disk and over-exposure bloom in CAM_FRONT only",
        simulates="low sun / glare in the front camera",
        params={"sun_radius_px": cam.GLARE_SUN_RADIUS_PX, "gain": cam.OVEREXPOSURE_GAIN},
        anchor=_DONG + " ImagePointAddSun (radius)",
    ),
    _c(
        name="gaussian_noise",
        group="camera",
        fn=cam.gaussian_noise,
        stage=STAGE_EXPOSURE,
        description="additive Gaussian noise",
        simulates="sensor noise",
        params={"sigma": cam.GAUSSIAN_NOISE_SIGMA},
        anchor=_IMAGENET_C + " gaussian_noise",
    ),
    _c(
        name="defocus_blur",
        group="camera",
        fn=cam.defocus_blur,
        stage=STAGE_OPTICS,
        description="anti-aliased disk blur",
        simulates="out-of-focus lens",
        params={"radius_px": cam.DEFOCUS_RADIUS_PX},
        anchor=_IMAGENET_C + " defocus_blur",
    ),
    _c(
        name="contrast",
        group="camera",
        fn=cam.contrast,
        stage=STAGE_EXPOSURE,
        description="contrast scaled about the image mean",
        simulates="low contrast (haze, flat light)",
        params={"factor": cam.CONTRAST_FACTOR},
        anchor=_IMAGENET_C + " contrast",
    ),
    # camera failures
    _c(
        name="camera_crash",
        group="camera_failure",
        fn=cf.camera_crash,
        stage=STAGE_TRANSPORT,
        description="k = severity distinct cameras black for the whole scene",
        simulates="dead camera(s)",
        params={"cameras": (1, 2, 3, 4, 5)},
        anchor=_ROBOBEV + " CameraCrash, without its draw-with-replacement bug",
    ),
    _c(
        name="frame_lost",
        group="camera_failure",
        fn=cf.frame_lost,
        stage=STAGE_TRANSPORT,
        description="each camera black with p = severity / 6 in each frame",
        simulates="random frame loss",
        params={"p": tuple(round(s / 6, 3) for s in range(1, 6))},
        anchor=_ROBOBEV + " FrameLost",
    ),
    _c(
        name="frame_lost_hold",
        group="camera_failure",
        fn=cf.frame_lost_hold,
        stage=STAGE_TRANSPORT,
        needs_history=True,
        description="frame_lost's cameras show the previous image instead of black (needs history)",
        simulates="random frame loss with last-frame hold",
        params={"p": tuple(round(s / 6, 3) for s in range(1, 6))},
    ),
    _c(
        name="frozen_frame",
        group="camera_failure",
        fn=cf.frozen_frame,
        stage=STAGE_TRANSPORT,
        needs_history=True,
        description="one camera (per scene) shows an older image, current poses (needs history)",
        simulates="stuck / frozen camera",
        params={"lag_s": tuple(round(x, 3) for x in cf.FROZEN_LAG_S)},
    ),
    _c(
        name="camera_latency",
        group="camera_failure",
        fn=cf.camera_latency,
        stage=STAGE_TRANSPORT,
        needs_history=True,
        description="all cameras show older images; poses stay current (needs history)",
        simulates="camera pipeline latency",
        params={"lag_s": tuple(round(x, 3) for x in cf.FROZEN_LAG_S)},
        anchor=_DONG + " temporal misalignment",
    ),
    _c(
        name="lens_dirt",
        group="camera_failure",
        fn=cf.lens_dirt,
        stage=STAGE_OPTICS,
        description="soft defocused dirt blobs covering fraction f of each lens",
        simulates="mud / dust on the lens",
        params={"coverage": cf.LENS_DIRT_COVERAGE},
    ),
    _c(
        name="lens_water",
        group="camera_failure",
        fn=cf.lens_water,
        stage=STAGE_OPTICS,
        description="n blurred, brightened drops per lens",
        simulates="water drops on the lens",
        params={"drops": cf.LENS_WATER_DROPS},
    ),
    _c(
        name="camera_extrinsic",
        group="camera_failure",
        fn=cf.camera_extrinsic,
        stage=STAGE_OPTICS,
        description="ego_T_cam perturbed on SE(3) (fixed angle / distance, random axis, per scene)",
        simulates="extrinsic miscalibration",
        params={"rot_deg": cf.EXTRINSIC_ROT_DEG, "trans_m": cf.EXTRINSIC_TRANS_M},
    ),
    # radar
    _c(
        name="radar_position_noise",
        group="radar",
        fn=rad.radar_position_noise,
        stage=STAGE_RADAR,
        description="range and azimuth Gaussian noise in the sensor frame",
        simulates="radar localisation error",
        params={"sigma_r_m": rad.POSITION_SIGMA_R_M, "sigma_az_deg": rad.POSITION_SIGMA_AZ_DEG},
    ),
    _c(
        name="radar_velocity_noise",
        group="radar",
        fn=rad.radar_velocity_noise,
        stage=STAGE_RADAR,
        description="2-D Gaussian noise on (vx, vy) and (vx_comp, vy_comp), sensor frame",
        simulates="Doppler error",
        params={"sigma_mps": rad.VELOCITY_SIGMA_MPS},
    ),
    _c(
        name="radar_rcs_noise",
        group="radar",
        fn=rad.radar_rcs_noise,
        stage=STAGE_RADAR,
        description="Gaussian noise on RCS in dBsm",
        simulates="RCS fluctuation / fading",
        params={"sigma_db": rad.RCS_SIGMA_DB},
    ),
    _c(
        name="radar_dropout",
        group="radar",
        fn=rad.radar_dropout,
        stage=STAGE_RADAR,
        description="each point removed with probability p (nested)",
        simulates="missed detections",
        params={"p": rad.DROPOUT_P},
    ),
    _c(
        name="radar_ghosts",
        group="radar",
        fn=rad.radar_ghosts,
        stage=STAGE_RADAR,
        description="rho * n extra points per radar sweep: multipath ghosts and FOV clutter",
        simulates="ghost / clutter returns",
        params={"rho": rad.GHOST_RATIO},
    ),
    _c(
        name="radar_outage",
        group="radar",
        fn=rad.radar_outage,
        stage=STAGE_RADAR,
        description="k = severity distinct radars (per scene) deliver nothing, all sweeps",
        simulates="radar sensor failure",
        params={"radars": (1, 2, 3, 4, 5)},
    ),
    _c(
        name="radar_blackout",
        group="radar",
        fn=rad.radar_blackout,
        stage=STAGE_RADAR,
        graded=False,
        description="all radars empty (binary)",
        simulates="all radars out",
    ),
    _c(
        name="radar_sweep_loss",
        group="radar",
        fn=rad.radar_sweep_loss,
        stage=STAGE_RADAR,
        description="each (radar, sweep) message dropped with probability p",
        simulates="intermittent bus loss",
        params={"p": rad.SWEEP_LOSS_P},
    ),
    _c(
        name="radar_range_loss",
        group="radar",
        fn=rad.radar_range_loss,
        stage=STAGE_RADAR,
        description="drop points beyond R_max (sensor-frame range)",
        simulates="reduced range (SNR loss)",
        params={"R_max_m": rad.RANGE_MAX_M},
    ),
    _c(
        name="radar_latency",
        group="radar",
        fn=rad.radar_latency,
        stage=STAGE_RADAR,
        needs_history=True,
        description="returns of an older frame used as current (needs history)",
        simulates="radar sweep time misalignment / latency",
        params={"lag_s": rad.RADAR_LAG_S},
    ),
    _c(
        name="radar_time_shift",
        group="radar",
        fn=rad.radar_time_shift,
        stage=STAGE_RADAR,
        description="returns moved by (v_ego - v_target) * dt: a late radar clock, single frame",
        simulates="radar sweep time misalignment (no history needed)",
        params={"dt_s": rad.RADAR_LAG_S},
    ),
    _c(
        name="radar_yaw_misalignment",
        group="radar",
        fn=rad.radar_yaw_misalignment,
        stage=STAGE_RADAR,
        description="points and velocities rotated about each radar's z axis (sign per radar)",
        simulates="radar mounting yaw error",
        params={"yaw_deg": rad.YAW_MISALIGN_DEG},
    ),
    _c(
        name="radar_sector_loss",
        group="radar",
        fn=rad.radar_sector_loss,
        stage=STAGE_RADAR,
        description="one radar loses an azimuth sector of growing width",
        simulates="partial radome blockage",
        params={"width_deg": rad.SECTOR_WIDTH_DEG},
    ),
    # cross-sensor, binary
    _c(
        name="side_failure",
        group="combined",
        fn=cf.side_failure,
        stage=STAGE_TRANSPORT,
        graded=False,
        description="both cameras and both radars of one side (per scene) fail (binary)",
        simulates="correlated power / cable loss on one side",
    ),
)

#: Benchmark reproductions (docs/corruptions.md, "RoboBEV / nuScenes-C preset and corrupted dataset
#: copies"): a corruption of another benchmark exactly as that benchmark runs it, for
#: ``--preset``. Found by :func:`get_corruption` and composable like any entry, but not part of
#: the catalog (:func:`list_corruptions`, ``--corruption all``): each duplicates a catalog entry,
#: and they keep choices the catalog's rules exclude (RoboBEV's CameraCrash drops duplicate
#: draws, so its levels can repeat a set; ImageNet-C's snow changes about as much at mid as at
#: hard; angles per camera instead of per frame). See :func:`benchmark_variants`.
_BENCHMARK_VARIANTS: tuple[Corruption, ...] = (
    _c(
        name="camera_crash_robobev",
        group="camera_failure",
        fn=cf.camera_crash_robobev,
        stage=STAGE_TRANSPORT,
        description="k = severity camera draws with replacement (duplicates drop fewer), "
        "one set for the whole run",
        simulates="dead camera(s) (RoboBEV / nuScenes-C CameraCrash, for comparison)",
        params={"draws": (1, 2, 3, 4, 5)},
        anchor=_ROBOBEV + " CameraCrash, as it runs",
    ),
    _c(
        name="color_quant_robobev",
        group="camera",
        fn=cam.color_quant_robobev,
        stage=STAGE_COMPRESSION,
        description="color_quant as RoboBEV runs it: posterize a 1600x900 stand-in, "
        "box-average to the image size",
        simulates="low bit depth / banding (RoboBEV / nuScenes-C ColorQuant, for comparison)",
        params={"bits": cam.COLOR_QUANT_BITS},
        anchor=_ROBOBEV + " ColorQuant at 1600 x 900, then resized",
    ),
    _c(
        name="motion_blur_imagenet_c",
        group="camera",
        fn=cam.motion_blur_imagenet_c,
        stage=STAGE_OPTICS,
        description="motion_blur as RoboBEV runs it: ImageNet-C's 1600x900 kernel mapped into "
        "the image grid, one angle per camera",
        simulates="camera shake motion blur (RoboBEV / nuScenes-C MotionBlur, for comparison)",
        params={"radius_sigma_px": cam.MOTION_BLUR},
        anchor=_IMAGENET_C + " motion_blur, via " + _ROBOBEV + " MotionBlur at 1600 x 900",
    ),
    _c(
        name="low_light_robobev",
        group="camera",
        fn=cam.low_light_robobev,
        stage=STAGE_EXPOSURE,
        description="low_light as RoboBEV runs it: per-image range, noise at 1600x900 "
        "box-averaged to the image size, truncation",
        simulates="night / low light (RoboBEV / nuScenes-C LowLight, for comparison)",
        params={
            "peak_c": cam.LOW_LIGHT_PEAK,
            "lambda": cam.LOW_LIGHT_LAMBDA,
            "read_sigma": cam.LOW_LIGHT_READ_SIGMA,
        },
        anchor=_ROBOBEV + " LowLight at 1600 x 900, then resized (indexed s-1)",
    ),
    _c(
        name="snow_imagenet_c",
        group="camera",
        fn=cam.snow_imagenet_c,
        stage=STAGE_SCENE,
        description="ImageNet-C snow as RoboBEV runs it: flake layer made at 1600x900, "
        "box-averaged to the image size, per-camera fall angle",
        simulates="falling snow (RoboBEV / nuScenes-C Snow, for comparison)",
        params={"c0..c6": cam.SNOW},
        anchor=_IMAGENET_C + " snow, via " + _ROBOBEV + " Snow at 1600 x 900",
    ),
)

#: Short names accepted inside "a+b" specs.
ALIASES: dict[str, str] = {
    "night": "low_light",
    "dark": "low_light",
    "blur": "motion_blur",
    "dirt": "lens_dirt",
}

#: Named composites (docs/corruptions.md, "Combined"), given in application order.
COMBINED: dict[str, tuple[tuple[str, ...], str]] = {
    "night_rain": (
        ("rain", "low_light"),
        "rainy night: rain first, then low light and its sensor noise",
    ),
    "night_fog": (("fog", "low_light"), "foggy night: fog first, then low light"),
    "snow_multimodal": (("snow", "radar_sector_loss"), "snow on the cameras and on one radome"),
    "rain_multimodal": (
        ("rain", "radar_range_loss"),
        "rain on the cameras and a wet radome (range loss)",
    ),
}

_REGISTRY: dict[str, Corruption] = {c.name: c for c in _BASE}
for _name, (_parts, _desc) in COMBINED.items():
    _REGISTRY[_name] = compose([_REGISTRY[p] for p in _parts], name=_name, description=_desc)
_VARIANTS: dict[str, Corruption] = {c.name: c for c in _BENCHMARK_VARIANTS}
if set(_VARIANTS) & set(_REGISTRY):
    raise RuntimeError(f"benchmark variants shadow catalog names {set(_VARIANTS) & set(_REGISTRY)}")

_PARAMETRISED = {
    "camera_crash": (CAMERA_NAMES, cf.make_camera_crash_single),
    "radar_outage": (RADAR_NAMES, rad.make_radar_outage_single),
}


def list_corruptions(group: str | None = None) -> list[str]:
    """Registry names (in catalog order), optionally only those of one group."""
    return [n for n, c in _REGISTRY.items() if group is None or c.group == group]


def all_corruptions() -> list[Corruption]:
    """The registered Corruption records in catalog order."""
    return list(_REGISTRY.values())


def benchmark_variants() -> list[Corruption]:
    """The benchmark reproductions (not in the catalog; see ``_BENCHMARK_VARIANTS``)."""
    return list(_VARIANTS.values())


def _unknown(name: str) -> CorruptionError:
    return CorruptionError(
        f"unknown corruption {name!r}; valid names: {', '.join(_REGISTRY)}; "
        f"benchmark variants: {', '.join(_VARIANTS)}; "
        f"per-sensor variants: camera_crash:<{'|'.join(CAMERA_NAMES)}>, "
        f"radar_outage:<{'|'.join(RADAR_NAMES)}>; "
        f"composites 'a+b' (aliases {ALIASES})"
    )


def get_corruption(name: str, order: str = "stage") -> Corruption:
    """Look a corruption up by name; ``"a+b"`` builds a composite (see module doc).

    ``order``: "stage" (default) sorts the parts of an "a+b" spec by processing stage (stable), so
    "night+rain" == "rain+night" == night_rain; "given" keeps the written order.
    """
    if not isinstance(name, str) or not name.strip():
        raise _unknown(repr(name))
    name = name.strip()
    if "+" in name:
        if order not in ("stage", "given"):
            raise CorruptionError(f"order must be 'stage' or 'given', got {order!r}")
        parts = [get_corruption(p) for p in name.split("+")]
        if order == "stage":
            parts = sorted(parts, key=lambda c: c.stage)
        return compose(parts, name="+".join(p.name for p in parts))
    name = ALIASES.get(name, name)
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in _VARIANTS:
        return _VARIANTS[name]
    base, _, arg = name.partition(":")
    if base in _PARAMETRISED and arg:
        channels, factory = _PARAMETRISED[base]
        if arg not in channels:
            raise CorruptionError(
                f"unknown channel {arg!r} for {base}; valid: {', '.join(channels)}"
            )
        parent = _REGISTRY[base]
        return Corruption(
            name=name,
            group=parent.group,
            fn=factory(arg),
            stage=parent.stage,
            graded=False,
            description=f"{arg} only ({parent.description.split(',')[0]})",
            simulates=parent.simulates,
        )
    raise _unknown(name)


def compose_names(names: Sequence[str], order: str = "given") -> Corruption:
    """Composite from a list of registry names (given order by default)."""
    return get_corruption("+".join(names), order=order)


# --- benchmark presets --------------------------------------------------------------------------

#: RoboBEV / nuScenes-C levels, in the benchmark's order of difficulty.
ROBOBEV_LEVELS: tuple[str, ...] = ("easy", "mid", "hard")
#: The RoboBEV / nuScenes-C camera corruption set (Xie et al., arXiv 2304.06719,
#: ``corruptions/project/config/nuscenes_c.py``) in the order of its tables: benchmark name ->
#: (registry name, our severities for easy / mid / hard). Every entry reproduces RoboBEV's
#: corruption as RoboBEV runs it (applied to the 1600 x 900 image, then resized to the network
#: input) within 0.02 SSIM per level on rendered frames and photos (tests/test_robobev_preset.py,
#: benchmarks/robobev_fidelity.py). docs/corruptions.md, section "RoboBEV / nuScenes-C preset and
#: corrupted dataset copies", gives the level mapping and why five entries are benchmark variants
#: (``benchmark_variants()``): LowLight and ColorQuant index their parameter lists differently
#: from ImageNet-C, hence 3/4/5 for both; Snow is run at 1/2/3; Fog is ImageNet-C's plasma fog,
#: not our depth fog; CameraCrash asks for 2/4/5 cameras but draws them with replacement
#: (1.83 / 3.11 / 3.59 distinct on average), once per run; ColorQuant, MotionBlur, LowLight and
#: Snow act at 1600 x 900 and are averaged down by the resize.
ROBOBEV_PRESET: dict[str, tuple[str, tuple[int, int, int]]] = {
    "Camera Crash": ("camera_crash_robobev", (2, 4, 5)),
    "Frame Lost": ("frame_lost", (2, 4, 5)),
    "Color Quant": ("color_quant_robobev", (3, 4, 5)),
    "Motion Blur": ("motion_blur_imagenet_c", (2, 4, 5)),
    "Brightness": ("brightness", (2, 4, 5)),
    "Low Light": ("low_light_robobev", (3, 4, 5)),
    "Fog": ("fog_plasma", (2, 4, 5)),
    "Snow": ("snow_imagenet_c", (1, 2, 3)),
}
#: Named corruption sets a sweep can run at once (``python -m bevcar.robustness --preset NAME``).
PRESETS: dict[str, dict[str, tuple[str, tuple[int, int, int]]]] = {"robobev": ROBOBEV_PRESET}
