"""Lossless .npz round trip of a SensorFrame (for ``gallery --frame`` and for caching inputs).

Arrays are stored as-is (no pickling; ``allow_pickle=False`` on load); ``meta`` is stored as JSON,
with numpy arrays / scalars in it converted to lists / Python numbers.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bevcar.contract import RadarPoints, SensorFrame

FORMAT_VERSION = 1


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def save_frame(path: str | Path, frame: SensorFrame) -> Path:
    """Write ``frame`` to ``path`` (.npz, compressed); returns the path written."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        format_version=np.int64(FORMAT_VERSION),
        images=frame.images,
        pix_T_cam=frame.pix_T_cam,
        ego_T_cam=frame.ego_T_cam,
        radar_points=frame.radar.points,
        radar_sensor=frame.radar.sensor,
        radar_sweep=frame.radar.sweep,
        ego_T_radar=frame.ego_T_radar,
        world_T_ego=frame.world_T_ego,
        timestamp_us=np.int64(frame.timestamp_us),
        frame_id=np.array(frame.frame_id),
        condition=np.array(frame.condition),
        meta_json=np.array(json.dumps(_jsonable(frame.meta))),
    )
    return path


def load_frame(path: str | Path) -> SensorFrame:
    """Read a frame written by :func:`save_frame` (validated against the contract)."""
    with np.load(Path(path), allow_pickle=False) as z:
        version = int(z["format_version"])
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{path}: frame format version {version}, this code reads {FORMAT_VERSION}"
            )
        frame = SensorFrame(
            images=z["images"],
            pix_T_cam=z["pix_T_cam"],
            ego_T_cam=z["ego_T_cam"],
            radar=RadarPoints(z["radar_points"], z["radar_sensor"], z["radar_sweep"]),
            ego_T_radar=z["ego_T_radar"],
            world_T_ego=z["world_T_ego"],
            timestamp_us=int(z["timestamp_us"]),
            frame_id=str(z["frame_id"]),
            condition=str(z["condition"]),  # type: ignore[arg-type]
            meta=json.loads(str(z["meta_json"])),
        )
    return frame.validate()
