"""Camera sensor failures (docs/corruptions.md): drop, loss, frozen frames, lens dirt, calibration.

Persistent failures (which camera crashed, which one is stuck, the extrinsic error) are drawn per
*scene* (``base.scene_key``: ``meta['scene']`` if present, else the frame id), transient ones
(frame loss, dirt texture) per frame. Selections are nested over severity: one random permutation
(or one uniform per camera) is drawn independently of the level and thresholded by it.

Temporal failures (``frozen_frame``, ``camera_latency``) read previous frames from
``ctx.history`` (most recent first, same scene, clean). Use
:class:`corruptions.stream.CorruptionStream` to keep that history over a frame stream; a frame
with no usable history is returned unchanged and the fallback is logged in ``meta['corruptions']``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import CAMERA_NAMES, RADAR_NAMES, SensorFrame

from .base import (
    Context,
    CorruptionFn,
    expand3,
    level,
    make_rng,
    pixel_scale,
    record,
    scene_key,
    to_float,
    to_uint8,
)

# --- F1 camera crash, F2 frame lost -------------------------------------------------------------


def _scene_permutation(ctx: Context, name: str, frame: SensorFrame, n: int) -> list[int]:
    """A per-scene random permutation of range(n); its first k entries are the level-k choice."""
    return [int(i) for i in make_rng(ctx.seed, name, scene_key(frame), "frame").permutation(n)]


def _black(images: NDArray[np.uint8], cams: Sequence[int]) -> NDArray[np.uint8]:
    out = images.copy()
    for i in cams:
        out[i] = 0
    return out


def camera_crash(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """k = severity distinct cameras black for the whole scene (F1).

    Fixes RoboBEV's CameraCrash, which draws indices with replacement (fewer distinct cameras than
    requested) and one set for the whole dataset; :func:`camera_crash_robobev` reproduces it.
    """
    name = "camera_crash"
    cams = _scene_permutation(ctx, name, frame, len(CAMERA_NAMES))[:severity]
    dropped = [CAMERA_NAMES[i] for i in sorted(cams)]
    return frame.replace(
        images=_black(frame.images, cams),
        meta=record(frame, name, severity, ctx.seed, cameras=dropped),
    )


#: RoboBEV's CameraCrash draws ``severity`` camera indices (at most 5) with replacement.
CRASH_ROBOBEV_MAX_DRAWS = 5
#: Seed key of RoboBEV's crash draw: it picks the cameras once (per corruption object, i.e. per
#: run), not per scene or frame.
CRASH_ROBOBEV_KEY = "run"


def camera_crash_robobev_draws(seed: int) -> list[int]:
    """The camera indices RoboBEV's CameraCrash would draw for a run: 5 draws with replacement.

    Level k uses the first k draws, so levels are nested; the distinct cameras among k draws are
    6 (1 - (5/6)^k) on average (1.83 / 3.11 / 3.59 for RoboBEV's 2 / 4 / 5), not k.
    """
    rng = make_rng(seed, "camera_crash_robobev", CRASH_ROBOBEV_KEY, "frame")
    return [int(i) for i in rng.integers(0, len(CAMERA_NAMES), CRASH_ROBOBEV_MAX_DRAWS)]


def camera_crash_robobev(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """RoboBEV's CameraCrash as it runs (F1, benchmark variant): k = severity draws with
    replacement, one set for the whole run (every scene and frame), the drawn cameras black."""
    name = "camera_crash_robobev"
    draws = camera_crash_robobev_draws(ctx.seed)[:severity]
    cams = sorted(set(draws))
    return frame.replace(
        images=_black(frame.images, cams),
        meta=record(
            frame, name, severity, ctx.seed,
            cameras=[CAMERA_NAMES[i] for i in cams], draws=[CAMERA_NAMES[i] for i in draws],
        ),  # fmt: skip
    )


def make_camera_crash_single(channel: str) -> CorruptionFn:
    """The deterministic variant ``camera_crash:<CHANNEL>``: that camera black, every level."""
    idx = CAMERA_NAMES.index(channel)

    def fn(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
        return frame.replace(
            images=_black(frame.images, [idx]),
            meta=record(frame, f"camera_crash:{channel}", severity, ctx.seed, cameras=[channel]),
        )

    return fn


def frame_lost(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Each camera black independently with p = severity / 6 in this frame (F2, RoboBEV FrameLost).

    One uniform per (frame, camera), shared across levels, so the lost set grows with severity.
    """
    name = "frame_lost"
    p = severity / 6.0
    lost = [
        i
        for i in range(len(CAMERA_NAMES))
        if make_rng(ctx.seed, name, frame.frame_id, CAMERA_NAMES[i]).random() < p
    ]
    return frame.replace(
        images=_black(frame.images, lost),
        meta=record(frame, name, severity, ctx.seed, cameras=[CAMERA_NAMES[i] for i in lost]),
    )


# --- F3 frozen frame / camera latency -----------------------------------------------------------

#: Staleness in seconds: [1, 2, 3, 6, 12] camera sweeps at 12 Hz (docs/corruptions.md, F3).
FROZEN_LAG_S = (1 / 12, 2 / 12, 3 / 12, 6 / 12, 1.0)


def usable_history(frame: SensorFrame, history: Sequence[SensorFrame]) -> list[SensorFrame]:
    """The prefix of ``history`` that belongs to the frame's scene and is older than the frame."""
    out: list[SensorFrame] = []
    key = scene_key(frame)
    has_scene = not key.startswith("frame:")
    for h in history:
        if has_scene and scene_key(h) != key:
            break
        if h.timestamp_us >= frame.timestamp_us:
            break
        out.append(h)
    return out


def pick_stale(
    frame: SensorFrame, history: Sequence[SensorFrame], lag_s: float
) -> tuple[SensorFrame | None, float]:
    """History frame whose time is closest to ``now - lag_s`` (at least one frame back).

    Returns (frame or None when there is no usable history, realised lag in seconds). When the
    chain is shorter than the lag the oldest frame is used (docs/corruptions.md, "Temporal
    corruptions and the history").
    """
    hist = usable_history(frame, history)
    if not hist:
        return None, 0.0
    target = frame.timestamp_us - lag_s * 1e6
    best = min(hist, key=lambda h: abs(h.timestamp_us - target))
    return best, (frame.timestamp_us - best.timestamp_us) / 1e6


def _stale_cameras(
    frame: SensorFrame, severity: int, ctx: Context, name: str, cams: list[int]
) -> SensorFrame:
    stale, lag = pick_stale(frame, ctx.history, level(FROZEN_LAG_S, severity))
    names = [CAMERA_NAMES[i] for i in sorted(cams)]
    if stale is None or stale.images.shape != frame.images.shape:
        reason = "no history" if stale is None else "history image size differs"
        return frame.replace(
            meta=record(frame, name, severity, ctx.seed, cameras=names, fallback=reason)
        )
    imgs = frame.images.copy()
    for i in cams:
        imgs[i] = stale.images[i]
    return frame.replace(
        images=imgs,
        meta=record(
            frame, name, severity, ctx.seed, cameras=names, lag_s=lag, source_frame=stale.frame_id
        ),
    )


def frame_lost_hold(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """frame_lost where the pipeline repeats the last received image instead of black (F2 variant).

    Uses frame_lost's draws (same cameras lost at the same level); the lost cameras show the
    previous frame's image (``history[0]``), or black when there is no history (logged).
    """
    p = severity / 6.0
    lost = [
        i
        for i in range(len(CAMERA_NAMES))
        if make_rng(ctx.seed, "frame_lost", frame.frame_id, CAMERA_NAMES[i]).random() < p
    ]
    names = [CAMERA_NAMES[i] for i in lost]
    hist = usable_history(frame, ctx.history)
    if not hist or hist[0].images.shape != frame.images.shape:
        meta = record(
            frame, "frame_lost_hold", severity, ctx.seed, cameras=names, fallback="no history"
        )
        return frame.replace(images=_black(frame.images, lost), meta=meta)
    imgs = frame.images.copy()
    for i in lost:
        imgs[i] = hist[0].images[i]
    meta = record(
        frame, "frame_lost_hold", severity, ctx.seed, cameras=names, source_frame=hist[0].frame_id
    )
    return frame.replace(images=imgs, meta=meta)


def frozen_frame(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """One stuck camera (chosen per scene) shows an image ``lag`` old, poses stay current (F3)."""
    name = "frozen_frame"
    cam = _scene_permutation(ctx, name, frame, len(CAMERA_NAMES))[0]
    return _stale_cameras(frame, severity, ctx, name, [cam])


def camera_latency(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """All six cameras deliver images ``lag`` old with current poses (F3)."""
    return _stale_cameras(frame, severity, ctx, "camera_latency", list(range(len(CAMERA_NAMES))))


# --- F4 lens occlusion --------------------------------------------------------------------------

LENS_DIRT_COVERAGE = (0.05, 0.10, 0.20, 0.35, 0.50)
LENS_WATER_DROPS = (10, 25, 50, 100, 200)
LENS_WATER_RADIUS_PX = (10.0, 40.0)  # native px
LENS_WATER_BLUR_PX = 8.0  # native px
_LOWRES = 8  # dirt / water blur layers are computed at 1/8 resolution


def _lowres_blur(x: NDArray[np.float32], sigma_px: float) -> NDArray[np.float32]:
    h, w = x.shape[:2]
    f = max(int(min(_LOWRES, sigma_px / 1.5)), 1)
    small = cv2.resize(x, (max(w // f, 1), max(h // f, 1)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), max(sigma_px / f, 0.3), borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def dirt_mask(
    hw: tuple[int, int], coverage: float, rng: np.random.Generator
) -> NDArray[np.float32]:
    """(H, W) soft dirt mask covering ~``coverage`` of the image.

    Two octaves of coarse Gaussian noise (cells ~1/16 and ~1/32 of the width, independent of
    resolution) form a smooth field; its (1 - coverage) quantile, taken on a 1/8-resolution copy
    (cheap; nested masks over severity because the field does not depend on the level), is the
    blob boundary. The full-resolution field (bicubic) is passed through a smoothstep of
    +-0.15 field std around it, giving soft, defocused blob edges without blockiness.
    """
    h, w = hw
    lh, lw = max(h // _LOWRES, 4), max(w // _LOWRES, 4)
    coarse = []
    for cells, amp in ((16, 1.0), (32, 0.5)):
        gw, gh = cells, max(round(cells * h / w), 2)
        coarse.append((amp, rng.standard_normal((gh, gw)).astype(np.float32)))
    low = sum(a * cv2.resize(g, (lw, lh), interpolation=cv2.INTER_CUBIC) for a, g in coarse)
    thr = float(np.quantile(low, 1.0 - coverage))
    delta = 0.15 * float(low.std()) + 1e-6
    full = sum(a * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC) for a, g in coarse)
    t = np.clip((full - (thr - delta)) / (2.0 * delta), 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).astype(np.float32)


def lens_dirt_images(
    images: NDArray[np.uint8], severity: int, rngs: list[np.random.Generator]
) -> NDArray[np.uint8]:
    """Mud / dust on the lens (F4): out = x (1 - a m) + a m (0.8 dirt + 0.2 blur(x)).

    The dirt is far out of focus, hence the soft mask and the heavily blurred scene behind it;
    opacity a ~ U(0.85, 1), colour dark brown-gray, per camera.
    """
    cov = level(LENS_DIRT_COVERAGE, severity)
    hw = images.shape[1:3]
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        rng = rngs[i]
        alpha = np.float32(rng.uniform(0.85, 1.0))
        colour = np.array([0.30, 0.24, 0.18]) * rng.uniform(0.6, 1.2) + rng.uniform(-0.03, 0.03, 3)
        m = expand3(alpha * dirt_mask(hw, cov, rng))
        x = to_float(images[i])
        dirt = _lowres_blur(x, 40.0 * pixel_scale(hw))
        dirt *= np.float32(0.2)
        dirt += (np.float32(0.8) * colour).astype(np.float32)
        dirt -= x
        dirt *= m
        x += dirt
        out[i] = to_uint8(x)
    return out


def lens_dirt(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Dirt / mud on every lens with independent masks (F4)."""
    return _per_lens(frame, severity, ctx, "lens_dirt", lens_dirt_images)


def _per_lens(
    frame: SensorFrame,
    severity: int,
    ctx: Context,
    name: str,
    images_fn: Callable[[NDArray[np.uint8], int, list[np.random.Generator]], NDArray[np.uint8]],
) -> SensorFrame:
    """Apply a lens corruption with one generator per camera (independent masks per lens)."""
    rngs = [make_rng(ctx.seed, name, frame.frame_id, c) for c in CAMERA_NAMES[: frame.images.shape[0]]]
    imgs = images_fn(frame.images, severity, rngs)
    return frame.replace(images=imgs, meta=record(frame, name, severity, ctx.seed))


def lens_water_images(
    images: NDArray[np.uint8], severity: int, rngs: list[np.random.Generator]
) -> NDArray[np.uint8]:
    """Water drops on the lens (F4): inside each drop a blurred (8 native px), 5 % brighter image.

    Drops (radius U(10, 40) native px) are drawn for the level-5 count and the first n(s) used.
    """
    n = level(LENS_WATER_DROPS, severity)
    h, w = images.shape[1:3]
    ps = pixel_scale((h, w))
    out = np.empty_like(images)
    for i in range(images.shape[0]):
        rng = rngs[i]
        n_max = LENS_WATER_DROPS[-1]
        centres = rng.random((n_max, 2)) * np.array([w, h])
        radii = rng.uniform(*LENS_WATER_RADIUS_PX, n_max) * ps
        mask = np.zeros((h, w), np.uint8)
        for j in range(n):
            cv2.circle(
                mask,
                (int(centres[j, 0]), int(centres[j, 1])),
                max(round(radii[j]), 1),
                255,
                -1,
                cv2.LINE_AA,
            )
        m = expand3(cv2.GaussianBlur(to_float(mask), (0, 0), max(2.0 * ps, 0.5)))
        x = to_float(images[i])
        drop = _lowres_blur(x, LENS_WATER_BLUR_PX * ps)
        drop *= np.float32(1.05)
        np.minimum(drop, 1.0, out=drop)
        drop -= x
        drop *= m
        x += drop
        out[i] = to_uint8(x)
    return out


def lens_water(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Water drops on every lens (F4)."""
    return _per_lens(frame, severity, ctx, "lens_water", lens_water_images)


# --- F5 extrinsic miscalibration ----------------------------------------------------------------

EXTRINSIC_ROT_DEG = (0.25, 0.5, 1.0, 2.0, 3.0)
EXTRINSIC_TRANS_M = (0.01, 0.02, 0.05, 0.10, 0.20)


def axis_angle_matrix(axis: NDArray[np.floating], angle_rad: float) -> NDArray[np.float64]:
    """Rotation matrix exp([axis]x * angle) (Rodrigues) for a unit axis."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * (k @ k)


def camera_extrinsic(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Every camera's stored ego_T_cam perturbed on SE(3) by a fixed magnitude, per scene (F5).

    ego_T_cam' = ego_T_cam [R_delta | t_delta] with a random unit axis / direction per camera and
    magnitudes theta, tau from the table (rotation on SO(3), translation in metres;
    docs/corruptions.md, F5).
    Images, radar and ground truth are untouched. The true calibration is kept in
    ``meta['ego_T_cam_true']`` (nested lists, JSON-able) because GT and radar must stay in the true
    reference-camera frame
    (docs/corruptions.md, F5): a consumer building ``cam0_T_camXs`` should use
    inv(ego_T_cam_true[ref]) @ ego_T_cam'[X].
    """
    name = "camera_extrinsic"
    theta = math.radians(level(EXTRINSIC_ROT_DEG, severity))
    tau = level(EXTRINSIC_TRANS_M, severity)
    ego_T_cam = np.array(frame.ego_T_cam, dtype=np.float64, copy=True)
    for i, cam in enumerate(CAMERA_NAMES):
        rng = make_rng(ctx.seed, name, scene_key(frame), cam)
        axis = rng.standard_normal(3)
        direction = rng.standard_normal(3)
        delta = np.eye(4)
        delta[:3, :3] = axis_angle_matrix(axis, theta)
        delta[:3, 3] = tau * direction / np.linalg.norm(direction)
        ego_T_cam[i] = ego_T_cam[i] @ delta
    meta = record(frame, name, severity, ctx.seed, rot_deg=math.degrees(theta), trans_m=tau)
    meta.setdefault("ego_T_cam_true", np.asarray(frame.ego_T_cam, dtype=np.float64).tolist())
    return frame.replace(ego_T_cam=ego_T_cam, meta=meta)


# --- K5 side failure (cameras and radars of one side) -------------------------------------------

SIDE_SENSORS = {
    "left": (("CAM_FRONT_LEFT", "CAM_BACK_LEFT"), ("RADAR_FRONT_LEFT", "RADAR_BACK_LEFT")),
    "right": (("CAM_FRONT_RIGHT", "CAM_BACK_RIGHT"), ("RADAR_FRONT_RIGHT", "RADAR_BACK_RIGHT")),
}


def side_failure(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
    """Cameras and radars of one side (drawn per scene) fail together: binary (K5)."""
    name = "side_failure"
    side = "left" if make_rng(ctx.seed, name, scene_key(frame), "frame").random() < 0.5 else "right"
    cams, radars = SIDE_SENSORS[side]
    imgs = _black(frame.images, [CAMERA_NAMES.index(c) for c in cams])
    dead = np.isin(frame.radar.sensor, [RADAR_NAMES.index(r) for r in radars])
    return frame.replace(
        images=imgs,
        radar=frame.radar.select(~dead),
        meta=record(
            frame, name, severity, ctx.seed, side=side, cameras=list(cams), radars=list(radars)
        ),
    )
