"""Core types of the corruption package: the Corruption record, errors, seeding, image helpers.

Seeding policy (docs/corruptions.md, "Seeding")
-----------------------------------------------
Every random draw comes from a ``numpy.random.Generator`` built by :func:`make_rng` from
``SeedSequence([run_seed, H(family), H(key), H(sensor)])`` where ``H`` is a BLAKE2b hash of the
UTF-8 string (stable across processes; Python's salted ``hash()`` is never used), ``family`` is the
corruption's registry name, ``key`` the frame id (or the scene key for per-scene decisions such as
which camera crashed) and ``sensor`` the channel name (or ``"frame"`` for frame-level parameters
such as the rain slant shared by all six cameras).

**Severity is deliberately not part of the seed** (common random numbers): a corruption draws the
same uniforms / textures at every level and thresholds or scales them by the level, so levels are
nested (points dropped at level s are also dropped at s+1, the cameras lost at s are lost at s+1)
and distortion curves are monotone rather than noisy. Results therefore do not depend on call
order, worker count or process.

Frames of reference: camera corruptions work on uint8 RGB HWC images of any size; radar corruptions
document their frame (ego frame at the keyframe, or the radar sensor frame at the keyframe obtained
through ``ego_T_radar``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import SensorFrame
from bevcontract.errors import ConfigError

#: Severity levels of every graded corruption.
SEVERITIES: tuple[int, ...] = (1, 2, 3, 4, 5)

#: Native nuScenes image size; pixel parameters in the tables are given at this size.
NATIVE_HW: tuple[int, int] = (900, 1600)

#: Processing stages: a composite given as "a+b" is applied in stage order (docs/corruptions.md).
STAGE_SCENE = 0  # weather / illumination of the scene (rain, fog, snow)
STAGE_OPTICS = 1  # lens dirt, motion blur, calibration
STAGE_EXPOSURE = 2  # brightness, over-exposure, low light (adds sensor noise)
STAGE_COMPRESSION = 3  # colour quantisation, JPEG
STAGE_TRANSPORT = 4  # camera/radar drop, frozen frames, latency
STAGE_RADAR = 5  # radar measurement errors (independent of the camera chain)


class CorruptionError(ConfigError):
    """Unknown corruption name, bad severity or bad seed; the message lists the valid values."""


@dataclass(frozen=True)
class Context:
    """Per-call inputs besides frame and severity.

    Attributes:
        seed: the run seed (non-negative int).
        history: previous *clean* frames of the same scene, most recent first (``history[0]`` is
            the frame before the current one). Only temporal corruptions read it; see
            :class:`corruptions.stream.CorruptionStream`.
    """

    seed: int = 0
    history: Sequence[SensorFrame] = ()


CorruptionFn = Callable[[SensorFrame, int, Context], SensorFrame]


@dataclass(frozen=True)
class Corruption:
    """A named, graded map ``SensorFrame -> SensorFrame``.

    Attributes:
        name: registry name (also the seed family).
        group: "camera", "camera_failure", "radar" or "combined".
        description: what the algorithm does (one line).
        simulates: the physical condition it stands for.
        fn: the implementation ``fn(frame, severity, ctx)``; called only with a checked severity.
        severities: the valid levels.
        stage: processing stage, used to order composites (STAGE_* constants).
        graded: False for binary conditions where every level gives the same output.
        needs_history: True when it reads ``ctx.history`` (temporal corruptions).
        params: per-severity parameter table, for ``list`` and docs.
        anchor: where the parameters come from.
    """

    name: str
    group: str
    description: str
    simulates: str
    fn: CorruptionFn
    severities: tuple[int, ...] = SEVERITIES
    stage: int = STAGE_SCENE
    graded: bool = True
    needs_history: bool = False
    params: Mapping[str, tuple[Any, ...]] = field(default_factory=dict)
    anchor: str = "ours"

    def __call__(
        self,
        frame: SensorFrame,
        severity: int,
        *,
        seed: int = 0,
        history: Sequence[SensorFrame] = (),
    ) -> SensorFrame:
        """Apply at ``severity``; the input frame is never modified."""
        check_severity(self, severity)
        check_seed(seed)
        return self.fn(frame, int(severity), Context(seed=int(seed), history=history))


def check_severity(corruption: Corruption, severity: int) -> None:
    """Raise CorruptionError unless ``severity`` is one of ``corruption.severities``."""
    if isinstance(severity, bool) or not isinstance(severity, (int, np.integer)):
        raise CorruptionError(
            f"severity of {corruption.name!r} must be an int in {list(corruption.severities)}, "
            f"got {severity!r}"
        )
    if int(severity) not in corruption.severities:
        raise CorruptionError(
            f"severity {severity} out of range for {corruption.name!r}; valid: "
            f"{list(corruption.severities)}"
        )


def check_seed(seed: int) -> None:
    """Raise CorruptionError unless ``seed`` is a non-negative int (SeedSequence entropy)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CorruptionError(f"seed must be a non-negative int, got {seed!r}")


def level(table: Sequence[Any], severity: int) -> Any:
    """The entry of a 5-level parameter table for ``severity`` 1..5 (index severity - 1)."""
    return table[severity - 1]


# --- seeding ------------------------------------------------------------------------------------


def stable_hash(text: str) -> int:
    """64-bit BLAKE2b hash of a string: identical in every process (unlike ``hash()``)."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def make_rng(seed: int, family: str, key: str, sensor: str = "frame") -> np.random.Generator:
    """Generator for (run seed, corruption family, frame or scene key, sensor); see module doc."""
    entropy = [int(seed), stable_hash(family), stable_hash(key), stable_hash(sensor)]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))


def scene_key(frame: SensorFrame) -> str:
    """Key for per-scene decisions: ``meta['scene']`` / ``meta['scene_token']``, else frame id.

    Persistent failures (crashed camera, dead radar, miscalibration) are drawn once per scene so a
    drive sees the same failure throughout; frames without scene metadata fall back to per-frame.
    """
    for k in ("scene", "scene_token", "scene_name"):
        v = frame.meta.get(k)
        if v is not None:
            return f"scene:{v}"
    return f"frame:{frame.frame_id}"


def record(
    frame: SensorFrame, name: str, severity: int, seed: int, **realised: Any
) -> dict[str, Any]:
    """New ``meta`` dict with one entry appended to ``meta['corruptions']`` (the run manifest)."""
    meta = dict(frame.meta)
    log = list(meta.get("corruptions", []))
    log.append({"name": name, "severity": int(severity), "seed": int(seed), **realised})
    meta["corruptions"] = log
    return meta


# --- image helpers ------------------------------------------------------------------------------


def to_float(images: NDArray[np.uint8]) -> NDArray[np.float32]:
    """uint8 [0, 255] -> float32 [0, 1] (a new array)."""
    y = images.astype(np.float32)
    y *= np.float32(1.0 / 255.0)
    return y


def to_uint8(x: NDArray[np.floating]) -> NDArray[np.uint8]:
    """float [0, 1] -> uint8 with round-then-clip (never truncation; docs/corruptions.md).

    cv2.convertScaleAbs rounds to nearest (ties to even, like np.rint) and saturates at 255; the
    clip at 0 first makes its absolute value a no-op. 3x faster than the numpy chain.
    """
    y = np.maximum(x, 0.0, dtype=np.float32)
    shape = y.shape
    flat = y.reshape(-1, shape[-1]) if y.ndim != 2 else y
    return cv2.convertScaleAbs(flat, alpha=255.0).reshape(shape)


def expand3(m: NDArray[np.float32]) -> NDArray[np.float32]:
    """(H, W) float32 -> (H, W, 3) copy; contiguous 3-channel masks make blends ~3x faster."""
    return cv2.cvtColor(np.ascontiguousarray(m, dtype=np.float32), cv2.COLOR_GRAY2RGB)


def pixel_scale(hw: tuple[int, int]) -> float:
    """Factor from native-1600x900 pixel sizes to an ``hw`` image: sqrt of the area ratio.

    Blur radii, streak lengths and drop sizes in the tables are native pixels; on a 448x896 image
    they shrink by sqrt((448*896)/(900*1600)) = 0.528, so the corruption looks the same relative to
    the scene at any resolution (docs/corruptions.md, "Conventions").
    """
    h, w = hw
    return float(np.sqrt((h * w) / (NATIVE_HW[0] * NATIVE_HW[1])))
