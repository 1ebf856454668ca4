"""Lossless .npz round trip of a SensorFrame (for ``gallery --frame`` and for caching inputs).

Arrays are stored as-is (no pickling; ``allow_pickle=False`` on load); ``meta`` is stored as JSON,
with numpy arrays / scalars in it converted to lists / Python numbers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bevcontract import SensorFrame, frame_fields, frame_from_fields
from bevcontract.errors import FileFormatError

FORMAT_VERSION = 1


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
        **frame_fields(frame),
    )
    return path


def load_frame(path: str | Path) -> SensorFrame:
    """Read a frame written by :func:`save_frame` (validated against the contract)."""
    if not Path(path).is_file():
        raise FileFormatError(f"frame file {str(path)!r} does not exist (write one with save_frame)")
    try:
        z = np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError) as err:
        raise FileFormatError(f"{path} is not a frame .npz written by save_frame ({err})") from None
    with z:
        if "format_version" not in z.files:
            raise FileFormatError(f"{path} is not a frame .npz written by save_frame (no format_version)")
        version = int(z["format_version"])
        if version != FORMAT_VERSION:
            raise FileFormatError(
                f"{path}: frame format version {version}, this code reads {FORMAT_VERSION}; "
                "write the frame again with this version's save_frame"
            )
        frame = frame_from_fields(z, z["images"])
    return frame.validate()
