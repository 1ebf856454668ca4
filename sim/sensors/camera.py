"""Synthetic nuScenes-like camera images from a :class:`~sim.world.state.WorldState`.

Why this design: the renderer must be fast on one CPU core (six 448x896 views at >= 10 frames/s)
and geometrically exact, because the network learns metric geometry from the pixels.

* **Ground**: the static map is rasterised into world-aligned textures, two levels (0.1 m/texel
  within FINE_TEXTURE_RANGE_M of the camera, 0.3 m/texel beyond, which also tames aliasing), each a
  window around the ego re-rasterised when the ego drives far from its centre. For every camera
  the ray of every pixel is intersected with the ground plane *once*, in the ego frame (the ego
  frame is planar: z up, origin on the ground), so per frame only a 2-D affine map from ego ground
  coordinates to texture pixels changes; ``cv2.transform`` + ``cv2.remap`` do the lookup. Sky is
  a gradient by ray elevation and distant ground fades into haze (both precomputed per camera).
* **Vehicles and pedestrians**: shaded 3-D boxes drawn with a painter's algorithm (boxes sorted far
  to near by the distance from the camera to the box's closest point; only front-facing faces of a
  convex box are drawn, so faces of one box never overlap). Polygons are clipped against the near
  plane z_cam >= NEAR_M before the pinhole projection ``u = fx * x / z + cx``,
  ``v = fy * y / z + cy`` (camera axes x right, y down, z forward; integer pixel coordinates are
  pixel centres, as in OpenCV).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    CAMERA_NAMES,
    MAP_CLASSES,
    invert_rigid,
    make_rigid,
    rig_cameras,
    transform_points,
)
from sim.world.state import StaticMap, VehicleBox, WorldState

#: Near clipping plane (metres along the optical axis).
NEAR_M: float = 0.1
#: Ground beyond this horizontal distance from the camera is treated as sky/haze (metres).
MAX_GROUND_M: float = 1000.0
#: World period of the asphalt/grass grain (metres); texture windows snap to it.
GRAIN_PERIOD_M: float = 76.8


@dataclass(frozen=True)
class TextureLevel:
    """One level of the ground texture: a window of ``2 * half_size_m`` at ``res_m`` per texel,
    re-rasterised when the ego is more than ``recentre_m`` from its centre."""

    res_m: float
    half_size_m: float
    recentre_m: float


#: Fine level for the near field, coarse level (a poor man's mipmap: less aliasing) beyond.
TEXTURE_LEVELS: tuple[TextureLevel, TextureLevel] = (
    TextureLevel(res_m=0.1, half_size_m=120.0, recentre_m=40.0),
    TextureLevel(res_m=0.3, half_size_m=600.0, recentre_m=300.0),
)
#: Ground closer than this to the camera (horizontal metres) is looked up in the fine level.
FINE_TEXTURE_RANGE_M: float = 75.0

# Ground palette (RGB).
_GRASS = (78, 104, 58)
_WALKWAY = (150, 146, 138)
_KERB = (182, 180, 174)
_CARPARK = (92, 92, 94)
_ASPHALT = (70, 71, 74)
_WHITE = (222, 222, 216)
_YELLOW = (214, 178, 60)
_SHADOW = (34, 35, 38)
#: Scene conditions the renderer draws differently (bevcontract.CONDITIONS).
RENDER_CONDITIONS: tuple[str, ...] = ("day", "rain", "night")


@dataclass(frozen=True)
class Appearance:
    """Ground palette and grain of one episode (appearance randomisation; defaults: the day look).

    Colours are RGB 0..255; ``grain`` scales the texture grain of grass, walkway and asphalt.
    """

    grass: tuple[int, int, int] = _GRASS
    walkway: tuple[int, int, int] = _WALKWAY
    kerb: tuple[int, int, int] = _KERB
    carpark: tuple[int, int, int] = _CARPARK
    asphalt: tuple[int, int, int] = _ASPHALT
    white: tuple[int, int, int] = _WHITE
    yellow: tuple[int, int, int] = _YELLOW
    grain: float = 1.0


def random_appearance(rng: np.random.Generator) -> Appearance:
    """A plausible random palette: every class keeps its role (markings bright, kerbs light, grass
    green-ish) but colours, contrasts and grain vary, so no single RGB value identifies a class."""

    def jitter(base: tuple[int, int, int], spread: float, gain: tuple[float, float]) -> tuple[int, int, int]:
        g = rng.uniform(*gain)
        c = np.asarray(base, float) * g + rng.uniform(-spread, spread, 3)
        return tuple(int(v) for v in np.clip(c, 0, 255))

    asphalt = jitter(_ASPHALT, 8, (0.7, 1.5))
    return Appearance(
        grass=jitter(_GRASS, 18, (0.7, 1.3)),
        walkway=jitter(_WALKWAY, 14, (0.75, 1.2)),
        kerb=jitter(_KERB, 10, (0.8, 1.15)),
        carpark=tuple(int(v) for v in np.clip(np.asarray(asphalt) * rng.uniform(0.85, 1.35) + rng.uniform(-6, 6, 3), 0, 255)),
        asphalt=asphalt,
        white=jitter(_WHITE, 10, (0.8, 1.1)),
        yellow=jitter(_YELLOW, 16, (0.8, 1.15)),
        grain=float(rng.uniform(0.5, 1.8)),
    )


@dataclass(frozen=True)
class Lighting:
    """Global illumination, the hook for lighting domain randomisation.

    Attributes:
        brightness: multiplies every pixel (1 = day; ~0.3 reads as dusk/night).
        sun_azimuth_rad: sun direction in the world frame (math convention, from +x).
        sun_elevation_rad: sun height above the horizon.
        ambient: share of light that does not depend on the face orientation (0..1).
        haze_m: e-folding distance of the haze that distant ground fades into.
    """

    brightness: float = 1.0
    sun_azimuth_rad: float = 0.9
    sun_elevation_rad: float = 0.8
    ambient: float = 0.5
    haze_m: float = 400.0

    def sun_world(self) -> NDArray[np.float64]:
        """(3,) unit vector pointing to the sun in the world frame."""
        ce = np.cos(self.sun_elevation_rad)
        return np.array(
            [
                ce * np.cos(self.sun_azimuth_rad),
                ce * np.sin(self.sun_azimuth_rad),
                np.sin(self.sun_elevation_rad),
            ]
        )


@dataclass(frozen=True)
class CameraModel:
    """One pinhole camera of the rig at a given image size.

    Attributes:
        name: one of CAMERA_NAMES.
        pix_T_cam: (3, 3) intrinsics at ``width x height``.
        ego_T_cam: (4, 4) camera-to-ego extrinsics.
        width, height: image size in pixels.
    """

    name: str
    pix_T_cam: NDArray[np.float64]
    ego_T_cam: NDArray[np.float64]
    width: int
    height: int


@dataclass(frozen=True)
class RigJitter:
    """Half-ranges of the per-episode calibration jitter (uniform), at the native 1600x900.

    The defaults are the spread between two nuScenes vehicles (docs/data-contract.md, "The
    rig"): inside what BEVCar saw in training. ``scale`` multiplies all of them.
    """

    translation_m: float = 0.05
    rotation_deg: float = 2.0
    focal_px: float = 15.0
    principal_px: float = 40.0
    scale: float = 1.0


def rig_camera_models(width: int = 1600, height: int = 900) -> tuple[CameraModel, ...]:
    """The six nuScenes cameras (CAMERA_NAMES order) with intrinsics scaled to ``width x height``."""
    if width < 8 or height < 8:
        raise ValueError(f"camera image size must be at least 8x8 pixels, got {width}x{height}")
    K, E = rig_cameras(width, height)
    return tuple(
        CameraModel(n, K[i], E[i], int(width), int(height)) for i, n in enumerate(CAMERA_NAMES)
    )


def _small_rotation(rotvec_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    R, _ = cv2.Rodrigues(np.asarray(rotvec_rad, dtype=np.float64).reshape(3, 1))
    return R


def jitter_camera_models(
    models: Iterable[CameraModel], rng: np.random.Generator, jitter: RigJitter = RigJitter()
) -> tuple[CameraModel, ...]:
    """Perturb extrinsics and intrinsics uniformly within ``jitter`` (one draw per camera).

    Pixel spreads are given at 1600x900 and scaled to each model's resolution. The rotation is
    applied in the camera frame (ego_T_cam' = ego_T_cam @ [dR 0]).
    """
    out = []
    s = jitter.scale
    for m in models:
        sx, sy = m.width / 1600.0, m.height / 900.0
        dt = rng.uniform(-1, 1, 3) * jitter.translation_m * s
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis) + 1e-12
        angle = np.deg2rad(rng.uniform(-1, 1) * jitter.rotation_deg * s)
        dfx = rng.uniform(-1, 1) * jitter.focal_px * s
        dcx, dcy = rng.uniform(-1, 1, 2) * jitter.principal_px * s
        E = m.ego_T_cam @ make_rigid(_small_rotation(axis * angle), np.zeros(3))
        E[:3, 3] += dt
        K = m.pix_T_cam.copy()
        K[0, 0] += dfx * sx
        K[1, 1] += dfx * sy
        K[0, 2] += dcx * sx
        K[1, 2] += dcy * sy
        out.append(replace(m, pix_T_cam=K, ego_T_cam=E))
    return tuple(out)


def project_points(
    pix_T_cam: NDArray[np.floating], cam_T_ego: NDArray[np.floating], xyz_ego: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project (N, 3) ego points; return (uv (N, 2) pixels, depth (N,) metres along the optical axis).

    Points with depth <= 0 get NaN pixels (they are behind the camera).
    """
    p = (
        np.asarray(xyz_ego, dtype=np.float64).reshape(-1, 3) @ cam_T_ego[:3, :3].T
        + cam_T_ego[:3, 3]
    )
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = pix_T_cam[0, 0] * p[:, 0] / z + pix_T_cam[0, 2]
        v = pix_T_cam[1, 1] * p[:, 1] / z + pix_T_cam[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


# --- ground texture -------------------------------------------------------------------------------


@lru_cache(maxsize=4)
def _noise_tile(res_m: float, seed: int = 12345) -> NDArray[np.float32]:
    """A periodic grain tile covering GRAIN_PERIOD_M at ``res_m`` per texel.

    Fixed seed: the texture is part of the world, not a random draw. Coarser levels are the
    area-averaged fine tile, so the grain looks the same at every level.
    """
    base_n = round(GRAIN_PERIOD_M / 0.1)
    rng = np.random.default_rng(seed)
    fine = rng.normal(0, 1, (base_n, base_n)).astype(np.float32)
    blobs = rng.normal(0, 1, (base_n // 24, base_n // 24)).astype(np.float32)
    tile = 0.6 * fine + 1.4 * cv2.resize(blobs, (base_n, base_n), interpolation=cv2.INTER_CUBIC)
    tile /= np.abs(tile).max() + 1e-6
    n = round(GRAIN_PERIOD_M / res_m)
    return tile if n == base_n else cv2.resize(tile, (n, n), interpolation=cv2.INTER_AREA)


@dataclass
class GroundTexture:
    """A world-aligned RGB raster of the static map: texel (row, col) covers world
    (x0 + col * res, y0 + row * res) (rows grow with world y; the raster is never shown as is)."""

    image: NDArray[np.uint8]  # (H, W, 3) RGB
    origin_xy_m: tuple[float, float]  # world (x0, y0) of texel (0, 0)'s centre
    res_m: float
    anchor_xy_m: tuple[float, float] = (0.0, 0.0)  # the world point the window was built around
    kind: NDArray[np.uint8] | None = None  # (H, W) 0 grass, 1 walkway, 2 road/car park
    variants: dict[str, NDArray[np.uint8]] = field(default_factory=dict)  # condition -> image

    def centre_xy_m(self) -> tuple[float, float]:
        """World position of the texture centre."""
        h, w = self.image.shape[:2]
        return self.origin_xy_m[0] + 0.5 * w * self.res_m, self.origin_xy_m[
            1
        ] + 0.5 * h * self.res_m

    def px_T_world(self) -> NDArray[np.float64]:
        """(3, 3) 2-D homogeneous map from world (x, y) metres to texel (col, row)."""
        r = self.res_m
        return np.array(
            [[1 / r, 0, -self.origin_xy_m[0] / r], [0, 1 / r, -self.origin_xy_m[1] / r], [0, 0, 1]]
        )


def _to_px(
    poly_xy: NDArray[np.floating], origin: tuple[float, float], res: float, shift: int
) -> NDArray[np.int32]:
    """World (K, 2) metres -> fixed-point texel coordinates (K, 1, 2) for cv2 drawing with ``shift``."""
    # origin is a whole number of texels: subtracting the integer index keeps windows consistent
    p = np.asarray(poly_xy, dtype=np.float64) / res - np.round(np.asarray(origin) / res)
    return np.round(p * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)


def _dashes(line_xy: NDArray[np.floating], on_m: float, off_m: float) -> list[NDArray[np.float64]]:
    """Split a polyline (K, 2) into dash segments of length ``on_m`` separated by ``off_m``."""
    p = np.asarray(line_xy, dtype=np.float64)
    if len(p) < 2:
        return []
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    out = []
    start = 0.0
    while start < total:
        end = min(start + on_m, total)
        ts = np.concatenate([[start], s[(s > start) & (s < end)], [end]])
        xs = np.interp(ts, s, p[:, 0])
        ys = np.interp(ts, s, p[:, 1])
        out.append(np.stack([xs, ys], axis=1))
        start += on_m + off_m
    return out


def build_ground_texture(
    static_map: StaticMap,
    centre_xy_m: tuple[float, float],
    half_size_m: float = TEXTURE_LEVELS[0].half_size_m,
    res_m: float = TEXTURE_LEVELS[0].res_m,
    appearance: Appearance = Appearance(),
) -> GroundTexture:
    """Rasterise the map into a texture window of ``2 * half_size_m`` around ``centre_xy_m``.

    The window origin lies on the world texel grid and the grain tile is rolled by it, so the
    asphalt grain stays fixed in the world when the window moves.
    """
    tile = _noise_tile(res_m)
    tn = tile.shape[0]
    lo = np.array(centre_xy_m, dtype=np.float64) - half_size_m
    hi = np.array(centre_xy_m, dtype=np.float64) + half_size_m
    b = static_map.bounds_xy_m
    if b[2] > b[0] and b[3] > b[1]:  # a small map needs no more than its bounds plus a margin
        margin = 100.0
        lo = np.maximum(lo, np.array(b[:2]) - margin)
        hi = np.minimum(hi, np.array(b[2:]) + margin)
        hi = np.maximum(hi, lo + 10.0)
    # origin on the world texel grid; the grain tile is rolled so it stays fixed in the world
    ix0, iy0 = np.floor(lo / res_m).astype(np.int64)
    nx, ny = (np.ceil(hi / res_m).astype(np.int64) - [ix0, iy0] + 1).tolist()
    x0, y0 = ix0 * res_m, iy0 * res_m
    tile = np.roll(tile, (-int(iy0 % tn), -int(ix0 % tn)), axis=(0, 1))
    origin = (float(x0), float(y0))
    shift = 3

    img = np.empty((ny, nx, 3), np.uint8)
    ap = appearance
    img[:] = ap.grass
    kind = np.zeros((ny, nx), np.uint8)  # 0 grass, 1 walkway, 2 road/carpark: grain strength

    def fill(polys: Iterable[NDArray[np.float64]], colour: tuple[int, int, int], k: int) -> None:
        pts = [_to_px(p, origin, res_m, shift) for p in polys if len(p) >= 3]
        if pts:
            cv2.fillPoly(img, pts, colour, lineType=cv2.LINE_AA, shift=shift)
            cv2.fillPoly(kind, pts, k, lineType=cv2.LINE_8, shift=shift)

    def lines(
        polys: Iterable[NDArray[np.float64]], colour: tuple[int, int, int], width_m: float
    ) -> None:
        pts = [_to_px(p, origin, res_m, shift) for p in polys if len(p) >= 2]
        if pts:
            th = max(1, round(width_m / res_m))
            cv2.polylines(img, pts, False, colour, thickness=th, lineType=cv2.LINE_AA, shift=shift)

    fill(static_map.walkway, ap.walkway, 1)
    lines([np.vstack([p, p[:1]]) for p in static_map.walkway if len(p) >= 3], ap.kerb, 0.25)
    fill(static_map.carpark_area, ap.carpark, 2)
    fill(static_map.drivable_area, ap.asphalt, 2)
    # grain: grass strong, walkway medium, asphalt subtle (row blocks keep the memory small)
    amp = np.array([22.0, 10.0, 7.0], np.float32) * np.float32(ap.grain)
    noise_rows = np.tile(tile, (1, -(-nx // tn)))[:, :nx]  # (tn, nx): one row of tiles at a time
    for r in range(0, ny, tn):
        k = kind[r : r + tn]
        grain = (noise_rows[: len(k)] * amp[k]).astype(np.int16)[..., None]
        img[r : r + tn] = np.clip(img[r : r + tn].astype(np.int16) + grain, 0, 255).astype(np.uint8)

    for poly in static_map.carpark_area:  # parking-stall lines: what makes a car park visible
        _draw_zebra(img, poly, origin, res_m, ap.white, on_m=0.12, period_m=2.5)
    for poly in static_map.ped_crossing:
        _draw_zebra(img, poly, origin, res_m, ap.white)
    fill(static_map.stop_line, ap.white, 2)
    lines(static_map.road_divider, ap.yellow, 0.2)
    dashes = [d for line in static_map.lane_divider for d in _dashes(line, 3.0, 6.0)]
    lines(dashes, ap.white, 0.15)
    return GroundTexture(img, origin, res_m, (float(centre_xy_m[0]), float(centre_xy_m[1])), kind)


def _draw_zebra(
    img: NDArray[np.uint8],
    poly: NDArray[np.float64],
    origin: tuple[float, float],
    res: float,
    colour: tuple[int, int, int] = _WHITE,
    on_m: float = 0.5,
    period_m: float = 1.0,
) -> None:
    """Paint stripes (``on_m`` painted every ``period_m`` along the polygon's long axis) inside
    ``poly``: zebra crossings (0.5 m on, 0.5 m off) and parking stalls."""
    o_px = np.round(np.asarray(origin) / res)  # integer texel index of the window origin
    p = np.asarray(poly, dtype=np.float64) / res - o_px
    if len(p) < 3:
        return
    (_, _), (w, h), ang = cv2.minAreaRect(p.astype(np.float32))
    a = np.deg2rad(ang if w >= h else ang + 90.0)
    axis = np.array([np.cos(a), np.sin(a)])
    c0, r0 = np.floor(p.min(axis=0)).astype(int)
    c1, r1 = np.ceil(p.max(axis=0)).astype(int) + 1
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, img.shape[1]), min(r1, img.shape[0])
    if c1 <= c0 or r1 <= r0:
        return
    mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
    cv2.fillPoly(
        mask, [np.round((p - [c0, r0]) * 8).astype(np.int32).reshape(-1, 1, 2)], 1, shift=3
    )
    cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    s_m = ((cc + o_px[0]) * axis[0] + (rr + o_px[1]) * axis[1]) * res  # world-aligned stripe phase
    stripe = (np.mod(s_m, period_m) < on_m) & (mask > 0)
    img[r0:r1, c0:c1][stripe] = colour


#: Street lights stand along the kerbs of the road polygons, this far apart (metres).
STREET_LIGHT_SPACING_M: float = 30.0
#: Radius (1 sigma, metres) and peak gain of a street light's pool on the ground.
STREET_LIGHT_SIGMA_M: float = 5.0
STREET_LIGHT_GAIN: float = 0.85
#: Night ambient light (moonlight, sky glow) per RGB channel, and the sodium tint of street lights.
NIGHT_AMBIENT_RGB: tuple[float, float, float] = (0.08, 0.09, 0.12)
STREET_LIGHT_RGB: tuple[float, float, float] = (1.0, 0.84, 0.6)


def street_lights(static_map: StaticMap, spacing_m: float = STREET_LIGHT_SPACING_M) -> NDArray[np.float64]:
    """(N, 2) world positions of street lights: points every ``spacing_m`` along the outline of
    every road polygon longer than 20 m (so both kerbs of a street are lit, junctions too)."""
    out = []
    for ring in static_map.drivable_area:
        p = np.vstack([ring, ring[:1]]).astype(np.float64)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        if s[-1] < 20.0:
            continue
        ts = np.arange(0.5 * spacing_m, s[-1], spacing_m)
        out.append(np.stack([np.interp(ts, s, p[:, 0]), np.interp(ts, s, p[:, 1])], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _night_image(tex: GroundTexture, lights_xy: NDArray[np.float64]) -> NDArray[np.uint8]:
    """The texture lit by moonlight plus warm street-light pools (a 0.5 m light map, upsampled)."""
    lm_res = 0.5
    H, W = tex.image.shape[:2]
    h, w = max(1, int(np.ceil(H * tex.res_m / lm_res))), max(1, int(np.ceil(W * tex.res_m / lm_res)))
    lm = np.zeros((h, w), np.float32)
    if len(lights_xy):
        cr = np.floor((lights_xy - np.asarray(tex.origin_xy_m)) / lm_res).astype(np.int64)
        ok = (cr[:, 0] >= 0) & (cr[:, 0] < w) & (cr[:, 1] >= 0) & (cr[:, 1] < h)
        np.add.at(lm, (cr[ok, 1], cr[ok, 0]), 1.0)
    sig = STREET_LIGHT_SIGMA_M / lm_res
    lm = cv2.GaussianBlur(lm, (0, 0), sig) * np.float32(2 * np.pi * sig * sig)
    lm8 = np.clip(lm * 100.0, 0, 255).astype(np.uint8)  # 100 = one light's peak
    lm8 = cv2.resize(lm8, (W, H), interpolation=cv2.INTER_LINEAR)
    x = np.arange(256, dtype=np.float64) / 100.0
    gains = []
    for amb, tint in zip(NIGHT_AMBIENT_RGB, STREET_LIGHT_RGB):
        g = amb + STREET_LIGHT_GAIN * tint * np.minimum(x, 1.4)
        gains.append(cv2.LUT(lm8, np.clip(g * 128.0, 0, 255).astype(np.uint8)))
    return cv2.multiply(tex.image, cv2.merge(gains), scale=1.0 / 128.0)


def _wet_image(tex: GroundTexture) -> NDArray[np.uint8]:
    """The texture after rain: everything darker, asphalt most, with glossy puddles on the road."""
    kind = tex.kind if tex.kind is not None else np.zeros(tex.image.shape[:2], np.uint8)
    lut = np.zeros(256, np.uint8)
    lut[:3] = [int(0.85 * 128), int(0.78 * 128), int(0.66 * 128)]  # grass, walkway, road
    gain = cv2.LUT(kind, lut)
    img = cv2.multiply(tex.image, cv2.merge([gain, gain, gain]), scale=1.0 / 128.0)
    tile = _noise_tile(tex.res_m)
    tn = tile.shape[0]
    ix0, iy0 = (round(v / tex.res_m) for v in tex.origin_xy_m)
    tile = np.roll(tile, (-int(iy0 % tn), -int(ix0 % tn)), axis=(0, 1))
    H, W = img.shape[:2]
    rows = np.tile(tile, (1, -(-W // tn)))[:, :W]
    sheen = np.array([150, 155, 164], np.float32)
    for r in range(0, H, tn):
        k = kind[r : r + tn]
        puddle = (rows[: len(k)] > 0.3) & (k == 2)
        block = img[r : r + tn]
        block[puddle] = (0.5 * block[puddle] + 0.5 * sheen).astype(np.uint8)
    return img


class TextureCache:
    """Keeps the texture levels of the current map and appearance; re-rasterises a level when the
    ego leaves its centre region. Rain and night versions of a level are made on first use."""

    def __init__(self, levels: tuple[TextureLevel, ...] = TEXTURE_LEVELS) -> None:
        self.levels = levels
        self._map: StaticMap | None = None
        self._appearance: Appearance = Appearance()
        self._lights: NDArray[np.float64] | None = None
        self._tex: list[GroundTexture | None] = [None] * len(levels)

    def get(
        self,
        static_map: StaticMap,
        ego_xy_m: tuple[float, float],
        appearance: Appearance | None = None,
        condition: str = "day",
    ) -> tuple[GroundTexture, ...]:
        """One texture per level for ``static_map``, each covering ``ego_xy_m`` comfortably, with
        its ``condition`` image in ``variants`` (day: ``image`` itself)."""
        ap = appearance if appearance is not None else self._appearance
        if self._map is not static_map or ap != self._appearance:
            if self._map is not static_map:
                self._lights = None
            self._map = static_map
            self._appearance = ap
            self._tex = [None] * len(self.levels)
        for k, lv in enumerate(self.levels):
            tex = self._tex[k]
            if tex is not None:
                cx, cy = tex.anchor_xy_m
                if max(abs(ego_xy_m[0] - cx), abs(ego_xy_m[1] - cy)) <= lv.recentre_m:
                    continue
            self._tex[k] = build_ground_texture(static_map, ego_xy_m, lv.half_size_m, lv.res_m, ap)
        out = tuple(t for t in self._tex if t is not None)
        for tex in out:
            if condition == "day" or condition in tex.variants:
                continue
            if condition == "night":
                if self._lights is None:
                    self._lights = street_lights(static_map)
                tex.variants[condition] = _night_image(tex, self._lights)
            elif condition == "rain":
                tex.variants[condition] = _wet_image(tex)
            else:
                raise ValueError(f"condition must be one of {RENDER_CONDITIONS}, got {condition!r}")
        return out


#: Texture cache shared by renderers that are not given their own (one map texture per process).
SHARED_TEXTURES = TextureCache()


# --- boxes -----------------------------------------------------------------------------------------

# Unit box: x in [-0.5, 0.5] (forward), y in [-0.5, 0.5] (left), z in [0, 1] (up), scaled by (L, W, H).
_UNIT_CORNERS = np.array(
    [
        [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0], [-0.5, 0.5, 0],
        [0.5, 0.5, 1], [0.5, -0.5, 1], [-0.5, -0.5, 1], [-0.5, 0.5, 1],
    ]
)  # fmt: skip
# (corner indices, outward normal in the box frame)
_FACES: tuple[tuple[tuple[int, ...], tuple[float, float, float]], ...] = (
    ((0, 1, 5, 4), (1.0, 0.0, 0.0)),  # front
    ((2, 3, 7, 6), (-1.0, 0.0, 0.0)),  # rear
    ((3, 0, 4, 7), (0.0, 1.0, 0.0)),  # left
    ((1, 2, 6, 5), (0.0, -1.0, 0.0)),  # right
    ((4, 5, 6, 7), (0.0, 0.0, 1.0)),  # top
)


def _face_rect(face: int, a0: float, a1: float, z0: float, z1: float) -> NDArray[np.float64]:
    """A rectangle on a side face in unit-box coordinates: ``a`` runs along the face (-0.5..0.5)."""
    if face == 0:
        return np.array([[0.5, -a0, z0], [0.5, -a1, z0], [0.5, -a1, z1], [0.5, -a0, z1]])
    if face == 1:
        return np.array([[-0.5, a0, z0], [-0.5, a1, z0], [-0.5, a1, z1], [-0.5, a0, z1]])
    if face == 2:
        return np.array([[a0, 0.5, z0], [a1, 0.5, z0], [a1, 0.5, z1], [a0, 0.5, z1]])
    return np.array([[a0, -0.5, z0], [a1, -0.5, z0], [a1, -0.5, z1], [a0, -0.5, z1]])


def _lamps(z0: float, z1: float) -> list[tuple[int, NDArray[np.float64], str]]:
    """Head lamps on the front face, tail lamps on the rear face, at unit heights z0..z1."""
    return [
        (f, _face_rect(f, a0, a1, z0, z1), kind)
        for f, kind in ((0, "head"), (1, "tail"))
        for a0, a1 in ((-0.46, -0.28), (0.28, 0.46))
    ]


def _decals(category: str) -> tuple[tuple[int, NDArray[np.float64], str], ...]:
    """Windows, wheels and lamps per category: (face index, (4, 3) unit-box polygon,
    'glass' | 'tyre' | 'head' | 'tail')."""
    out: list[tuple[int, NDArray[np.float64], str]] = []
    if (
        category.startswith(("vehicle.car", "vehicle.emergency"))
        or category == "vehicle.construction"
    ):
        out += [
            (0, _face_rect(0, -0.42, 0.42, 0.56, 0.9), "glass"),
            (1, _face_rect(1, -0.42, 0.42, 0.58, 0.9), "glass"),
        ]
        out += [(f, _face_rect(f, -0.33, 0.3, 0.58, 0.9), "glass") for f in (2, 3)]
        out += [
            (f, _face_rect(f, a0, a1, 0.0, 0.3), "tyre")
            for f in (2, 3)
            for a0, a1 in ((0.22, 0.38), (-0.38, -0.22))
        ]
        out += _lamps(0.36, 0.5)
    elif category.startswith("vehicle.bus"):
        out += [(0, _face_rect(0, -0.44, 0.44, 0.35, 0.88), "glass")]
        out += [(f, _face_rect(f, -0.45, 0.42, 0.45, 0.85), "glass") for f in (2, 3)]
        out += [
            (f, _face_rect(f, a0, a1, 0.0, 0.2), "tyre")
            for f in (2, 3)
            for a0, a1 in ((0.28, 0.38), (-0.4, -0.3))
        ]
        out += _lamps(0.1, 0.18)
    elif category.startswith(("vehicle.truck", "vehicle.trailer")):
        out += [(0, _face_rect(0, -0.42, 0.42, 0.5, 0.8), "glass")]
        out += [
            (f, _face_rect(f, a0, a1, 0.0, 0.22), "tyre")
            for f in (2, 3)
            for a0, a1 in ((0.3, 0.42), (-0.42, -0.3), (-0.28, -0.16))
        ]
        out += _lamps(0.12, 0.2)
    return tuple(out)


@dataclass(frozen=True)
class _Template:
    """All polygons of one box category in unit-box coordinates, drawn per box view.

    Rows 0-7: the corners; rows 8-11: the contact shadow (bottom corners grown by 0.15 m, which
    ``offset`` adds after scaling); then 4 rows per decal. ``polys``: (face, first row, kind) with
    kind 0 body, 1 glass, 2 tyre, 3 head lamp, 4 tail lamp; a polygon is drawn only when its face
    is front-facing.
    """

    unit: NDArray[np.float64]  # (N, 3)
    offset: NDArray[np.float64]  # (N, 3) metres added after scaling by the box dims
    polys: tuple[tuple[int, int, int], ...]


_DECAL_KINDS = {"glass": 1, "tyre": 2, "head": 3, "tail": 4}
#: Lamp colours (RGB) by condition: lit at night (emissive: not darkened), unlit otherwise.
_LAMPS = {
    "day": ((205.0, 205.0, 196.0), (150.0, 28.0, 28.0)),
    "rain": ((225.0, 222.0, 205.0), (190.0, 30.0, 28.0)),
    "night": ((255.0, 252.0, 228.0), (255.0, 44.0, 32.0)),
}


@lru_cache(maxsize=64)
def _template(category: str) -> _Template:
    unit = [_UNIT_CORNERS, _UNIT_CORNERS[:4]]
    offset = [
        np.zeros((8, 3)),
        np.concatenate([np.sign(_UNIT_CORNERS[:4, :2]) * 0.15, np.full((4, 1), 0.01)], 1),
    ]
    polys: list[tuple[int, int, int]] = []
    row = 12
    for f, (idx, _) in enumerate(_FACES):
        unit.append(_UNIT_CORNERS[list(idx)])
        offset.append(np.zeros((4, 3)))
        polys.append((f, row, 0))
        row += 4
    for f, poly, kind in _decals(category):
        unit.append(poly)
        offset.append(np.zeros((4, 3)))
        polys.append((f, row, _DECAL_KINDS[kind]))
        row += 4
    return _Template(np.concatenate(unit), np.concatenate(offset), tuple(polys))


def _clip_near(poly_cam: NDArray[np.float64], near: float = NEAR_M) -> NDArray[np.float64]:
    """Sutherland-Hodgman clip of a (K, 3) camera-frame polygon to z >= near; may return (0, 3)."""
    z = poly_cam[:, 2]
    inside = z >= near
    if inside.all():
        return poly_cam
    if not inside.any():
        return poly_cam[:0]
    out = []
    k = len(poly_cam)
    for i in range(k):
        a, b = poly_cam[i], poly_cam[(i + 1) % k]
        ia, ib = inside[i], inside[(i + 1) % k]
        if ia:
            out.append(a)
        if ia != ib:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out)


@dataclass
class _Box:
    """A box to draw, in world coordinates."""

    world_T_box: NDArray[np.float64]  # (4, 4)
    dims: NDArray[np.float64]  # (3,) length, width, height
    colour: NDArray[np.float64]  # (3,) RGB 0..255
    category: str


def _boxes_of(world: WorldState) -> list[_Box]:
    """Vehicles and pedestrians of the world state as boxes."""
    out = []
    for v in world.vehicles:
        c, s = np.cos(v.heading_rad), np.sin(v.heading_rad)
        T = make_rigid(
            np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
            [v.centre_xy_m[0], v.centre_xy_m[1], v.z_m],
        )
        out.append(
            _Box(
                T,
                np.array([v.length_m, v.width_m, v.height_m]),
                np.asarray(v.colour_rgb, float),
                v.category,
            )
        )
    for i, p in enumerate(np.asarray(world.pedestrians).reshape(-1, 2)):
        hue = (i * 47) % 180
        col = cv2.cvtColor(np.uint8([[[hue, 120, 150]]]), cv2.COLOR_HSV2RGB)[0, 0].astype(float)
        out.append(
            _Box(
                make_rigid(np.eye(3), [p[0], p[1], 0.0]),
                np.array([0.45, 0.55, 1.72]),
                col,
                "human.pedestrian",
            )
        )
    return out


# --- the renderer ----------------------------------------------------------------------------------


@dataclass
class _CameraCache:
    """Pose-independent per-pixel data of one camera."""

    ground_xy_ego: NDArray[np.float32]  # (H, W, 2) ground-plane hit of each pixel's ray, ego metres
    w_ground: NDArray[np.float32]  # (H, W) weight of the ground texture (0 on sky)
    w_background: NDArray[np.float32]  # (H, W) 1 - w_ground
    background: NDArray[np.uint8]  # (H, W, 3) sky gradient / haze colour
    rays_ego: NDArray[np.float32]  # (H, W, 3) ray directions in the ego frame (general path)
    fine: NDArray[np.uint8]  # (H, W) 1 where the ground is looked up in the fine texture level
    row_ground: int  # rows above this one are sky only (no texture lookup needed)
    row_fine: int  # rows from this one on have fine-level pixels
    row_coarse_end: int  # rows from this one on are fine level only
    row_clear: int  # rows from this one on have < 2 % haze (texture only, no blending)
    looks: dict[str, _Look] = field(default_factory=dict)  # condition -> sky and haze


@dataclass
class _Look:
    """Sky and haze of one condition for one camera (day: the fields of _CameraCache)."""

    background: NDArray[np.uint8]
    w_ground: NDArray[np.float32]
    w_background: NDArray[np.float32]
    row_clear: int


_HORIZON = np.array([196.0, 206.0, 218.0])
_ZENITH = np.array([92.0, 138.0, 204.0])
#: Sky (horizon, zenith) and haze e-folding distance (m) of the rain and night looks: overcast
#: grey and dense haze in rain; a dark sky at night where unlit ground fades into the dark.
_SKIES = {
    "rain": (np.array([168.0, 171.0, 176.0]), np.array([126.0, 130.0, 138.0]), 140.0),
    "night": (np.array([26.0, 28.0, 38.0]), np.array([5.0, 7.0, 16.0]), 160.0),
}
#: Body shading per condition: (ambient share, directional share, overall gain).
_BODY_LIGHT = {"rain": (0.75, 0.25, 0.78), "night": (1.0, 0.0, 0.13)}


def _rows(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Indices of the rows of a (H, W) mask that have any True."""
    return np.nonzero(mask.any(axis=1))[0]


class CameraRenderer:
    """Renders the six views of a rig (fixed models) for any WorldState."""

    def __init__(
        self,
        models: Iterable[CameraModel],
        lighting: Lighting = Lighting(),
        textures: TextureCache | None = None,
    ) -> None:
        self.models = tuple(models)
        if len(self.models) == 0:
            raise ValueError("CameraRenderer needs at least one CameraModel")
        if len({(m.width, m.height) for m in self.models}) != 1:
            raise ValueError("all cameras of a CameraRenderer must have the same image size")
        self.lighting = lighting
        self.textures = textures if textures is not None else SHARED_TEXTURES
        self._caches = [self._precompute(m, lighting.haze_m) for m in self.models]

    @staticmethod
    def _precompute(m: CameraModel, haze_m: float) -> _CameraCache:
        """Intersect every pixel ray with the ego ground plane z = 0 (done once per camera)."""
        K = m.pix_T_cam
        u, v = np.meshgrid(
            np.arange(m.width, dtype=np.float64), np.arange(m.height, dtype=np.float64)
        )
        d_cam = np.stack(
            [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1
        )
        R, o = m.ego_T_cam[:3, :3], m.ego_T_cam[:3, 3]
        d = d_cam @ R.T  # (H, W, 3) ego-frame directions
        dz = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(dz < -1e-9, -o[2] / dz, np.inf)
        gx = o[0] + s * d[..., 0]
        gy = o[1] + s * d[..., 1]
        dist = np.hypot(gx - o[0], gy - o[1])
        ground = np.isfinite(s) & (dist < MAX_GROUND_M)
        gx = np.where(ground, gx, 0.0)
        gy = np.where(ground, gy, 0.0)
        haze = np.where(ground, 1.0 - np.exp(-np.where(ground, dist, 0.0) / haze_m), 1.0)
        elev = np.arctan2(dz, np.hypot(d[..., 0], d[..., 1]))
        t = np.clip(elev / 0.6, 0.0, 1.0)[..., None]
        sky = _HORIZON * (1 - t) + _ZENITH * t
        fine = ground & (dist < FINE_TEXTURE_RANGE_M)
        coarse = ground & ~fine
        H = m.height
        rg, rf, rc, rh = _rows(ground), _rows(fine), _rows(coarse), _rows(haze >= 0.02)
        row_ground = int(rg[0]) if len(rg) else H
        row_fine = max(row_ground, int(rf[0]) if len(rf) else H)
        row_coarse_end = max(row_fine, int(rc[-1]) + 1 if len(rc) else row_ground)
        row_clear = max(row_ground, int(rh[-1]) + 1 if len(rh) else 0)
        looks = {}
        for cond, (horizon, zenith, haze_c) in _SKIES.items():
            hz = np.where(ground, 1.0 - np.exp(-np.where(ground, dist, 0.0) / haze_c), 1.0)
            rh_c = _rows(hz >= 0.02)
            looks[cond] = _Look(
                background=np.clip(horizon * (1 - t) + zenith * t, 0, 255).astype(np.uint8),
                w_ground=(1.0 - hz).astype(np.float32),
                w_background=hz.astype(np.float32),
                row_clear=max(row_ground, int(rh_c[-1]) + 1 if len(rh_c) else 0),
            )
        return _CameraCache(
            ground_xy_ego=np.stack([gx, gy], axis=-1).astype(np.float32),
            w_ground=(1.0 - haze).astype(np.float32),
            w_background=haze.astype(np.float32),
            background=np.clip(sky, 0, 255).astype(np.uint8),
            rays_ego=(d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32),
            fine=fine.astype(np.uint8),
            row_ground=row_ground,
            row_fine=row_fine,
            row_coarse_end=row_coarse_end,
            row_clear=row_clear,
            looks=looks,
        )

    # -- ground ------------------------------------------------------------------------------------

    @staticmethod
    def _lookup(
        tex: GroundTexture,
        A: NDArray[np.float64],
        ground_xy: NDArray[np.float32],
        condition: str = "day",
    ) -> NDArray[np.uint8]:
        """Texture colours at ego ground points (h, W, 2) given the ego->world 2-D pose ``A`` (3, 3)."""
        M = (tex.px_T_world() @ A)[:2].astype(np.float32)  # ego ground metres -> texel (col, row)
        maps = cv2.transform(ground_xy, M)
        image = tex.variants.get(condition, tex.image)
        border = tuple(int(v) for v in image[0, 0])  # the window's edge is grass (or its look)
        return cv2.remap(
            image,
            maps,
            None,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=border,
        )

    def _ground(
        self,
        i: int,
        textures: tuple[GroundTexture, ...],
        world_T_ego: NDArray[np.float64],
        condition: str = "day",
    ) -> NDArray[np.uint8]:
        """Ground + sky image of camera ``i`` (H, W, 3): fine texture near, coarse far, haze, sky."""
        c = self._caches[i]
        R = world_T_ego[:3, :3]
        planar = abs(R[2, 2] - 1.0) < 1e-9 and abs(world_T_ego[2, 3]) < 1e-9
        if not planar:
            return self._ground_general(i, textures, world_T_ego, condition)
        look = c.looks.get(condition)
        bg, w_g, w_b = (look.background, look.w_ground, look.w_background) if look else (
            c.background, c.w_ground, c.w_background
        )
        fine_tex, coarse_tex = textures[0], textures[-1]
        A = np.array(
            [
                [R[0, 0], R[0, 1], world_T_ego[0, 3]],
                [R[1, 0], R[1, 1], world_T_ego[1, 3]],
                [0, 0, 1],
            ]
        )
        H = c.background.shape[0]
        r0, rf, rc = c.row_ground, c.row_fine, c.row_coarse_end
        r1 = look.row_clear if look else c.row_clear
        out = np.empty_like(c.background)
        out[:r0] = bg[:r0]
        if r0 >= H:
            return out
        g = np.empty_like(out[r0:])  # ground colours of rows r0..H
        if rc > r0:  # coarse rows r0..rc
            g[: rc - r0] = self._lookup(coarse_tex, A, c.ground_xy_ego[r0:rc], condition)
        if rf < H:  # fine rows rf..H; rows rf..rc hold both levels: take fine where it applies
            gf = self._lookup(fine_tex, A, c.ground_xy_ego[rf:], condition)
            if rc > rf:
                dst = g[rf - r0 : rc - r0]
                cv2.copyTo(gf[: rc - rf], c.fine[rf:rc], dst)
            g[max(rc, rf) - r0 :] = gf[max(rc, rf) - rf :]
        if r1 > r0:
            out[r0:r1] = cv2.blendLinear(g[: r1 - r0], bg[r0:r1], w_g[r0:r1], w_b[r0:r1])
        out[r1:] = g[r1 - r0 :]
        return out

    def _ground_general(
        self,
        i: int,
        textures: tuple[GroundTexture, ...],
        world_T_ego: NDArray[np.float64],
        condition: str = "day",
    ) -> NDArray[np.uint8]:
        """Slow path for a non-planar ego pose (pitched / raised): full ray-plane intersection."""
        m, c = self.models[i], self._caches[i]
        haze_m = _SKIES[condition][2] if condition in _SKIES else self.lighting.haze_m
        background = c.looks[condition].background if condition in c.looks else c.background
        world_T_cam = world_T_ego @ m.ego_T_cam
        o = world_T_cam[:3, 3]
        d = c.rays_ego.astype(np.float64) @ world_T_ego[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(d[..., 2] < -1e-9, -o[2] / d[..., 2], np.inf)
        gx, gy = o[0] + s * d[..., 0], o[1] + s * d[..., 1]
        dist = np.hypot(gx - o[0], gy - o[1])
        ground = np.isfinite(s) & (dist < MAX_GROUND_M)
        gx, gy = np.where(ground, gx, o[0]), np.where(ground, gy, o[1])
        haze = np.where(ground, 1.0 - np.exp(-np.where(ground, dist, 0.0) / haze_m), 1.0)
        world_xy = np.stack([gx, gy], axis=-1).astype(np.float32)
        identity = np.eye(3)
        g = self._lookup(textures[-1], identity, world_xy, condition)
        cv2.copyTo(
            self._lookup(textures[0], identity, world_xy, condition),
            (ground & (dist < FINE_TEXTURE_RANGE_M)).astype(np.uint8),
            g,
        )
        return cv2.blendLinear(
            g, background, (1 - haze).astype(np.float32), haze.astype(np.float32)
        )

    # -- boxes -------------------------------------------------------------------------------------

    def _draw_boxes(
        self,
        img: NDArray[np.uint8],
        i: int,
        boxes: list[_Box],
        corners_w: NDArray[np.float64],
        world_T_ego: NDArray[np.float64],
        lighting: Lighting,
        condition: str = "day",
    ) -> None:
        """Paint contact shadows, then boxes far to near, into camera ``i``'s image.

        ``corners_w`` (B, 8, 3): world corners of ``boxes``, shared by all cameras of a frame.
        In rain, faint mirror images of the bodies are blended into the wet ground first; at
        night bodies are dark and lamps are lit.
        """
        if not boxes:
            return
        m = self.models[i]
        K = m.pix_T_cam
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        world_T_cam = world_T_ego @ m.ego_T_cam
        cam_T_world = invert_rigid(world_T_cam)
        cam_pos = world_T_cam[:3, 3]
        sun = lighting.sun_world()
        H, W = m.height, m.width
        # vectorised culling of all boxes: corners in this camera's frame (B, 8, 3)
        cam = corners_w @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        keep = z.max(1) >= NEAR_M
        # outside one side plane of the frustum (works for corners behind the camera too)
        keep &= ~(x > z * (W + 1 - cx) / fx).all(1) & ~(x < z * (-1 - cx) / fx).all(1)
        keep &= ~(y > z * (H + 1 - cy) / fy).all(1) & ~(y < z * (-1 - cy) / fy).all(1)
        items = []
        for bi in np.flatnonzero(keep):
            b = boxes[bi]
            cam_T_box = cam_T_world @ b.world_T_box
            R, t = cam_T_box[:3, :3], cam_T_box[:3, 3]
            # distance from the camera to the closest point of the box (painter's key)
            Rb, tb = b.world_T_box[:3, :3], b.world_T_box[:3, 3]
            pc = Rb.T @ (cam_pos - tb)  # camera position in the box frame
            half = 0.5 * b.dims
            closest = np.clip(pc, [-half[0], -half[1], 0.0], [half[0], half[1], b.dims[2]])
            tpl = _template(b.category)
            verts = (tpl.unit * b.dims + tpl.offset) @ R.T + t  # (N, 3) camera frame
            proj = None
            if verts[:, 2].min() > NEAR_M:  # common case: no clipping, project everything at once
                inv_z = 1.0 / verts[:, 2]
                proj = np.empty((len(verts), 2))
                proj[:, 0] = fx * verts[:, 0] * inv_z + cx
                proj[:, 1] = fy * verts[:, 1] * inv_z + cy
                proj = np.round(np.clip(proj, -1e5, 1e5) * 16).astype(np.int32)
            items.append((float(np.linalg.norm(pc - closest)), b, verts, pc, tpl, proj))
        if not items:
            return
        items.sort(key=lambda it: -it[0])
        if condition == "rain":
            self._draw_reflections(img, items, cam_T_world, fx, fy, cx, cy)
        # contact shadows first: they lie on the ground, under every box
        for _, _, verts, _, tpl, proj in items:
            if proj is not None:
                cv2.fillPoly(img, [proj[8:12].reshape(-1, 1, 2)], _SHADOW, cv2.LINE_8, shift=4)
            else:
                self._fill(img, fx, fy, cx, cy, verts[8:12], _SHADOW)
        amb = lighting.ambient
        gain = 1.0
        if condition in _BODY_LIGHT:
            amb, directional, gain = _BODY_LIGHT[condition]
            amb = amb / (amb + directional)
        head_col, tail_col = _LAMPS.get(condition, _LAMPS["day"])
        for _, b, verts, pc, tpl, proj in items:
            half = 0.5 * b.dims
            sun_box = b.world_T_box[:3, :3].T @ sun
            px, py, pz = float(pc[0]), float(pc[1]), float(pc[2])
            visible = (px > half[0], px < -half[0], py > half[1], py < -half[1], pz > b.dims[2])
            lit = (sun_box[0], -sun_box[0], sun_box[1], -sun_box[1], sun_box[2])
            for face, start, kind in tpl.polys:
                if not visible[face]:
                    continue
                if kind == 0:  # body face
                    shade = amb + (1 - amb) * max(0.0, float(lit[face]))
                    if face == 4:
                        shade = min(1.15, shade + 0.1)
                    col = tuple(float(c) for c in np.minimum(b.colour * shade * gain, 255))
                elif kind == 1:  # glass: dark, a little sky reflection on lit faces
                    refl = (0.55 + 0.45 * max(0.0, float(lit[face]))) * gain
                    col = (38 * refl + 20 * gain, 46 * refl + 22 * gain, 58 * refl + 26 * gain)
                elif kind == 2:  # tyre
                    col = (22.0 * gain, 22.0 * gain, 24.0 * gain)
                else:  # lamps: lit at night, so not shaded
                    col = head_col if kind == 3 else tail_col
                if proj is not None:
                    cv2.fillPoly(
                        img, [proj[start : start + 4].reshape(-1, 1, 2)], col, cv2.LINE_8, shift=4
                    )
                else:
                    self._fill(img, fx, fy, cx, cy, verts[start : start + 4], col)

    def _draw_reflections(
        self,
        img: NDArray[np.uint8],
        items: list,  # noqa: ANN001 (the (key, box, verts, pc, template, proj) tuples above)
        cam_T_world: NDArray[np.float64],
        fx: float,
        fy: float,
        cx: float,
        cy: float,
    ) -> None:
        """Blend the mirror images of the box bodies (z -> -z, side faces) into the wet ground."""
        layer = np.zeros_like(img)
        for _, b, _, pc, tpl, _ in items:
            if float(np.linalg.norm(pc[:2])) > 60.0:
                continue
            half = 0.5 * b.dims
            px, py = float(pc[0]), float(pc[1])
            visible = (px > half[0], px < -half[0], py > half[1], py < -half[1])
            cam_T_box = cam_T_world @ b.world_T_box
            R, t = cam_T_box[:3, :3], cam_T_box[:3, 3]
            for face, (idx, _) in enumerate(_FACES[:4]):
                if not visible[face]:
                    continue
                unit = _UNIT_CORNERS[list(idx)] * [1.0, 1.0, -0.8]
                verts = (unit * b.dims) @ R.T + t
                col = tuple(float(c) * 0.6 for c in b.colour)
                self._fill(layer, fx, fy, cx, cy, verts, col)
        mask = cv2.cvtColor(layer, cv2.COLOR_RGB2GRAY)
        if cv2.countNonZero(mask):
            cv2.copyTo(cv2.addWeighted(img, 0.65, layer, 0.35, 0.0), mask, img)

    def _draw_light_pools(
        self,
        img: NDArray[np.uint8],
        i: int,
        world: WorldState,
        world_T_ego: NDArray[np.float64],
    ) -> None:
        """Add the ground pools of head lamps (ego and every vehicle within 80 m) and tail lamps."""
        m = self.models[i]
        K = m.pix_T_cam
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        cam_T_world = invert_rigid(world_T_ego @ m.ego_T_cam)
        ego_xy = world_T_ego[:2, 3]
        ego_yaw = float(np.arctan2(world_T_ego[1, 0], world_T_ego[0, 0]))
        sources = [(ego_xy + np.array([np.cos(ego_yaw), np.sin(ego_yaw)]) * 3.5, ego_yaw, 1.0, 1.8)]
        for v in world.vehicles:
            c = np.asarray(v.centre_xy_m, float)
            if np.hypot(*(c - ego_xy)) < 80.0 and v.length_m > 1.0:
                d = np.array([np.cos(v.heading_rad), np.sin(v.heading_rad)])
                sources.append((c + d * 0.5 * v.length_m, v.heading_rad, 1.0, v.width_m))
                sources.append((c - d * 0.5 * v.length_m, v.heading_rad + np.pi, 0.0, v.width_m))
        layer = np.zeros_like(img)
        for front_xy, yaw, is_head, width in sources:
            d = np.array([np.cos(yaw), np.sin(yaw)])
            n = np.array([-d[1], d[0]])
            reach, spread, col = (22.0, 4.5, (64.0, 60.0, 46.0)) if is_head else (3.0, 0.6, (40.0, 5.0, 3.0))
            w0 = 0.5 * width
            quad = np.array([
                front_xy + n * w0, front_xy + d * reach + n * (w0 + spread),
                front_xy + d * reach - n * (w0 + spread), front_xy - n * w0,
            ])  # fmt: skip
            pts = np.concatenate([quad, np.full((4, 1), 0.02)], axis=1) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
            self._fill(layer, fx, fy, cx, cy, pts, col)
        cv2.add(img, cv2.blur(layer, (5, 5)) if img.shape[0] >= 64 else layer, dst=img)

    @staticmethod
    def _fill(
        img: NDArray[np.uint8],
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        poly_cam: NDArray[np.float64],
        colour: tuple[float, ...],
    ) -> None:
        """Clip a camera-frame polygon to the near plane, project it and fill it (1/16 px precision)."""
        p = _clip_near(poly_cam)
        if len(p) < 3:
            return
        uv = np.empty((len(p), 2))
        uv[:, 0] = fx * p[:, 0] / p[:, 2] + cx
        uv[:, 1] = fy * p[:, 1] / p[:, 2] + cy
        pts = np.round(np.clip(uv, -1e5, 1e5) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(img, [pts], colour, lineType=cv2.LINE_8, shift=4)

    # -- public ------------------------------------------------------------------------------------

    def render(
        self,
        world: WorldState,
        lighting: Lighting | None = None,
        condition: str = "day",
        appearance: Appearance | None = None,
    ) -> NDArray[np.uint8]:
        """Render all cameras: (n_cams, H, W, 3) uint8 RGB, in the order of ``self.models``.

        ``condition`` (RENDER_CONDITIONS) picks the look: "day" as before; "rain": overcast sky,
        dense haze, wet darker ground with glossy puddles and mirrored vehicles, lower contrast
        and rain streaks; "night": dark sky, moonlight plus street-light pools, lit head and tail
        lamps with their ground pools, and sensor noise. ``appearance``: the ground palette
        (None keeps the texture cache's current one, initially the default palette).
        """
        if condition not in RENDER_CONDITIONS:
            raise ValueError(f"condition must be one of {RENDER_CONDITIONS}, got {condition!r}")
        light = lighting or self.lighting
        world_T_ego = np.asarray(world.ego.world_T_ego, dtype=np.float64)
        textures = self.textures.get(
            world.static_map,
            (float(world_T_ego[0, 3]), float(world_T_ego[1, 3])),
            appearance,
            condition,
        )
        boxes = _boxes_of(world)
        corners_w = (
            np.stack(
                [
                    (_UNIT_CORNERS * b.dims) @ b.world_T_box[:3, :3].T + b.world_T_box[:3, 3]
                    for b in boxes
                ]
            )
            if boxes
            else np.zeros((0, 8, 3))
        )  # (B, 8, 3) world corners of every box of this frame
        H, W = self.models[0].height, self.models[0].width
        out = np.empty((len(self.models), H, W, 3), np.uint8)
        lut = None
        if abs(light.brightness - 1.0) > 1e-6:
            lut = np.clip(np.arange(256) * light.brightness, 0, 255).astype(np.uint8)
        phase = int(round(world.time_s * 10.0))  # per-frame offsets of the noise / streak tiles
        for i in range(len(self.models)):
            img = self._ground(i, textures, world_T_ego, condition)
            if condition == "night":
                self._draw_light_pools(img, i, world, world_T_ego)
            self._draw_boxes(img, i, boxes, corners_w, world_T_ego, light, condition)
            if condition != "day":
                img = _weather_post(img, condition, phase * 7 + i * 131)
            if lut is not None:
                img = cv2.LUT(img, lut)
            out[i] = img
        return out


@lru_cache(maxsize=4)
def _overlay_tiles(h: int, w: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """(2h, 2w, 3) tiles: sensor noise (positive part, negative part) and rain streaks. Fixed
    seed: per frame only the crop offset changes, which keeps the weather looks cheap."""
    rng = np.random.default_rng(777)
    noise = rng.normal(0.0, 7.0, (2 * h, 2 * w, 1)).astype(np.float32)
    noise = noise + rng.normal(0.0, 3.0, (2 * h, 2 * w, 3)).astype(np.float32)  # luma + chroma
    pos = np.clip(noise, 0, 255).astype(np.uint8)
    neg = np.clip(-noise, 0, 255).astype(np.uint8)
    streak = np.zeros((2 * h, 2 * w), np.uint8)
    n = int(0.004 * h * w)
    length = max(3, h // 12)
    x0 = rng.integers(0, 2 * w, n)
    y0 = rng.integers(0, 2 * h, n)
    dx = (rng.uniform(0.1, 0.25, n) * length).astype(int)
    for x, y, d, v in zip(x0, y0, dx, rng.integers(25, 70, n)):
        cv2.line(streak, (int(x), int(y)), (int(x + d), int(y + length)), int(v), 1, cv2.LINE_AA)
    return pos, neg, cv2.merge([streak, streak, streak])


def _weather_post(img: NDArray[np.uint8], condition: str, phase: int) -> NDArray[np.uint8]:
    """Image-space part of a look: rain lowers contrast and adds streaks; night adds sensor noise."""
    h, w = img.shape[:2]
    pos, neg, streak = _overlay_tiles(h, w)
    dy, dx = (phase * 7919) % h, (phase * 104729) % w
    if condition == "rain":
        img = cv2.convertScaleAbs(img, alpha=0.8, beta=22)
        return cv2.add(img, streak[dy : dy + h, dx : dx + w])
    img = cv2.add(img, pos[dy : dy + h, dx : dx + w])
    return cv2.subtract(img, neg[dy : dy + h, dx : dx + w])


def class_texture(
    static_map: StaticMap, centre_xy_m: tuple[float, float], half_size_m: float = 80.0, res_m: float = 0.1
) -> GroundTexture:
    """A world-aligned raster of where each map class is *painted* (bit c = MAP_CLASSES[c]), drawn
    with the widths the ground texture uses (dividers as the painted 0.2 m line / 0.15 m dashes).
    For measuring what the cameras see of each class (benchmarks/thin_classes.py)."""
    c = np.asarray(centre_xy_m, dtype=np.float64)
    ix0, iy0 = np.floor((c - half_size_m) / res_m).astype(np.int64)
    n = int(round(2 * half_size_m / res_m)) + 1
    origin = (float(ix0 * res_m), float(iy0 * res_m))
    img = np.zeros((n, n, 3), np.uint8)
    for bit, name in enumerate(MAP_CLASSES):
        layer = np.zeros((n, n), np.uint8)
        items = getattr(static_map, name)
        if name == "lane_divider":
            items = [d for line in items for d in _dashes(line, 3.0, 6.0)]
        if name in ("lane_divider", "road_divider"):
            pts = [_to_px(q, origin, res_m, 3) for q in items if len(q) >= 2]
            th = max(1, round((0.15 if name == "lane_divider" else 0.2) / res_m))
            if pts:
                cv2.polylines(layer, pts, False, 1, thickness=th, shift=3)
        else:
            pts = [_to_px(q, origin, res_m, 3) for q in items if len(q) >= 3]
            for q in pts:  # one at a time: cv2 XORs overlapping polygons of one call
                cv2.fillPoly(layer, [q], 1, shift=3)
        img[..., 0] |= layer << bit
    return GroundTexture(img, origin, res_m, (float(c[0]), float(c[1])))


def ground_classes(renderer: CameraRenderer, world: WorldState) -> NDArray[np.uint8]:
    """(n_cams, H, W) bit masks of the map classes painted under each pixel (0 on sky; vehicles
    are not drawn, so occluded ground counts as seen)."""
    world_T_ego = np.asarray(world.ego.world_T_ego, dtype=np.float64)
    tex = class_texture(world.static_map, (float(world_T_ego[0, 3]), float(world_T_ego[1, 3])))
    R = world_T_ego[:3, :3]
    A = np.array([[R[0, 0], R[0, 1], world_T_ego[0, 3]], [R[1, 0], R[1, 1], world_T_ego[1, 3]], [0, 0, 1]])
    M = (tex.px_T_world() @ A)[:2].astype(np.float32)
    out = []
    for c in renderer._caches:
        maps = cv2.transform(c.ground_xy_ego, M)
        lab = cv2.remap(tex.image[..., 0], maps, None, cv2.INTER_NEAREST, borderValue=0)
        lab[c.w_ground <= 0] = 0
        out.append(lab)
    return np.stack(out)


def vehicle_pixels(
    model: CameraModel, world_T_ego: NDArray[np.float64], box: VehicleBox
) -> NDArray[np.float64]:
    """(8, 2) predicted pixels of the box corners in ``model`` (NaN behind the camera); for checks."""
    c, s = np.cos(box.heading_rad), np.sin(box.heading_rad)
    world_T_box = make_rigid(
        np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [*box.centre_xy_m, box.z_m]
    )
    corners_world = transform_points(
        world_T_box, _UNIT_CORNERS * [box.length_m, box.width_m, box.height_m]
    )
    cam_T_world = invert_rigid(world_T_ego @ model.ego_T_cam)
    uv, _ = project_points(model.pix_T_cam, cam_T_world, corners_world)
    return uv
