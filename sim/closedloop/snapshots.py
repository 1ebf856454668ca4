"""Pictures of a few closed-loop episodes: what the ego saw, what was true, why it braked.

Why: a suite stores metrics per episode, and a report that shows an episode must show one of the
run it reports, not a demo. The suite asks a few episodes (the first of each cell) to take a
snapshot every :data:`SNAPSHOT_EVERY_S` seconds: the perceived BEV and the ground truth (vehicle
and drivable channels), the front camera as the model saw it (corrupted; only when perception
renders sensors), the speed, the planner's acceleration and the term that set it, and what the
shadow planner on the ground truth would have done. The arrays travel back with the episode
record (a Ray worker may run on another machine) and the suite writes them as one ``.npz`` per
episode; :func:`load_snapshots` reads them for ``reports``.

Sizes: a 30 s episode at 1 Hz is 30 snapshots of 2 x (200 x 200) uint8 + bool planes and a
64 x 128 camera, about 0.3 MB compressed.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import MAP_CLASSES, OUTPUT_CHANNELS, REF_CAMERA_INDEX

#: Time between two snapshots of a recorded episode.
SNAPSHOT_EVERY_S = 1.0
#: Size (H, W) the front camera is stored at.
CAMERA_HW: tuple[int, int] = (64, 128)
#: The BEV channels kept: vehicle and drivable area (what the planner reads most).
CHANNELS: tuple[str, ...] = ("vehicle", "drivable_area")
_CH = [OUTPUT_CHANNELS.index(c) for c in CHANNELS]
_TRUTH_MAP = MAP_CLASSES.index("drivable_area")
#: Format of the files (bumped when the arrays change).
FORMAT = 1


@dataclass(frozen=True)
class Snapshot:
    """One moment of an episode.

    Attributes:
        time_s: episode time.
        speed_mps: ego speed.
        accel_mps2 / reason: the planner's command on the perceived BEV and the term that set it
            (``lead``, ``curve``, ``stop``, ``pedestrian``, ``yield``, ``drivable_end``,
            ``emergency``, ``free``).
        oracle_accel_mps2 / oracle_reason: the shadow planner's on the ground truth.
        perceived: (2, Z, X) float32 probabilities in [0, 1] of CHANNELS.
        truth: (2, Z, X) bool ground truth of CHANNELS.
        camera: (H, W, 3) uint8 front camera as perception saw it, or None.
    """

    time_s: float
    speed_mps: float
    accel_mps2: float
    reason: str
    oracle_accel_mps2: float
    oracle_reason: str
    perceived: NDArray[np.float32]
    truth: NDArray[np.bool_]
    camera: NDArray[np.uint8] | None


class SnapshotTaker:
    """Collects snapshots during an episode (call :meth:`step` once per simulation step)."""

    def __init__(self, dt_s: float, every_s: float = SNAPSHOT_EVERY_S) -> None:
        self.every = max(1, round(every_s / dt_s))
        self._i = 0
        self._rows: list[dict[str, Any]] = []

    def step(self, time_s: float, speed_mps: float, plan: Any, oracle_plan: Any, probs: NDArray[np.floating],
             target: Any, frame: Any) -> None:
        """Keep this step when it falls on the snapshot period (the first step always does)."""
        take = self._i % self.every == 0
        self._i += 1
        if not take:
            return
        cam = None
        if frame is not None and getattr(frame, "images", None) is not None:
            img = np.asarray(frame.images[REF_CAMERA_INDEX], np.uint8)
            cam = cv2.resize(img, (CAMERA_HW[1], CAMERA_HW[0]), interpolation=cv2.INTER_AREA)
        truth = np.stack([np.asarray(target.vehicle) > 0, np.asarray(target.map[_TRUTH_MAP]) > 0])
        self._rows.append({
            "time_s": float(time_s), "speed_mps": float(speed_mps),
            "accel_mps2": float(plan.accel_mps2), "reason": str(plan.reason),
            "oracle_accel_mps2": float(oracle_plan.accel_mps2), "oracle_reason": str(oracle_plan.reason),
            "perceived": np.round(np.clip(np.asarray(probs)[_CH], 0.0, 1.0) * 255).astype(np.uint8),
            "truth": truth, "camera": cam,
        })  # fmt: skip

    def arrays(self) -> dict[str, Any]:
        """The snapshots as plain arrays (what a Ray worker returns and :func:`save_snapshots` writes)."""
        rows = self._rows
        cams = [r["camera"] for r in rows]
        out: dict[str, Any] = {
            "format": FORMAT,
            "channels": list(CHANNELS),
            "scalars": {k: [r[k] for r in rows] for k in ("time_s", "speed_mps", "accel_mps2", "reason", "oracle_accel_mps2", "oracle_reason")},
            "perceived": np.stack([r["perceived"] for r in rows]) if rows else np.zeros((0, 2, 1, 1), np.uint8),
            "truth": np.stack([r["truth"] for r in rows]) if rows else np.zeros((0, 2, 1, 1), bool),
        }
        if rows and all(c is not None for c in cams):
            out["camera"] = np.stack(cams)
        return out


def save_snapshots(path: Path, arrays: dict[str, Any], episode: dict[str, Any]) -> Path:
    """Write one episode's snapshots (``arrays`` from :meth:`SnapshotTaker.arrays`) with the
    episode's identity and outcome (``episode``: JSON-able), through a temporary name, so a killed
    suite never leaves a torn file under the final name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": arrays["format"], "channels": arrays["channels"], "scalars": arrays["scalars"], "episode": episode}
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as fh:
        payload = {"meta": np.frombuffer(json.dumps(meta, default=_json_default).encode(), np.uint8),
                   "perceived": arrays["perceived"], "truth": np.packbits(arrays["truth"], axis=-1),
                   "truth_shape": np.asarray(arrays["truth"].shape, np.int64)}  # fmt: skip
        if "camera" in arrays:
            payload["camera"] = arrays["camera"]
        np.savez_compressed(fh, **payload)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)
    return path


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def load_snapshots(path: Path) -> tuple[dict[str, Any], list[Snapshot]]:
    """(episode record fields, snapshots) of a file :func:`save_snapshots` wrote."""
    with np.load(path) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: episode snapshots of format {meta.get('format')}, this version reads {FORMAT}")
        perceived = z["perceived"].astype(np.float32) / 255.0
        shape = tuple(int(v) for v in z["truth_shape"])
        truth = np.unpackbits(z["truth"], axis=-1, count=shape[-1]).astype(bool).reshape(shape)
        cams = z["camera"] if "camera" in z.files else None
    s = meta["scalars"]
    snaps = [
        Snapshot(
            time_s=float(s["time_s"][i]), speed_mps=float(s["speed_mps"][i]),
            accel_mps2=_num(s["accel_mps2"][i]), reason=str(s["reason"][i]),
            oracle_accel_mps2=_num(s["oracle_accel_mps2"][i]), oracle_reason=str(s["oracle_reason"][i]),
            perceived=perceived[i], truth=truth[i], camera=None if cams is None else cams[i],
        )  # fmt: skip
        for i in range(len(s["time_s"]))
    ]
    return meta["episode"], snaps


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan
