"""Binary PCD files as nuScenes stores radar sweeps: the one reader and writer of the testbed.

Why by hand: the devkit reads PCDs (``RadarPointCloud.from_file``) but filters returns on read
and writes none; the corrupted-dataset export (``corruptions/export.py``) must rewrite a sweep
with every return and the source file's own header, and the simulator's export
(``sim/tools/export_nuscenes.py``) must write new sweeps the devkit reads. Both go through here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcontract.errors import FileFormatError

#: PCD (TYPE, SIZE) -> numpy dtype (little endian, as nuScenes writes them).
PCD_TYPES: dict[tuple[str, int], str] = {
    ("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
    ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
}  # fmt: skip
#: The 18 fields of a nuScenes radar sweep: name, size in bytes, type (devkit ``RadarPointCloud``
#: layout; the first 18 of bevcontract.RADAR_FIELDS).
NUSCENES_RADAR_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("x", 4, "F"), ("y", 4, "F"), ("z", 4, "F"), ("dyn_prop", 1, "I"), ("id", 2, "I"),
    ("rcs", 4, "F"), ("vx", 4, "F"), ("vy", 4, "F"), ("vx_comp", 4, "F"), ("vy_comp", 4, "F"),
    ("is_quality_valid", 1, "I"), ("ambig_state", 1, "I"), ("x_rms", 1, "I"), ("y_rms", 1, "I"),
    ("invalid_state", 1, "I"), ("pdh0", 1, "I"), ("vx_rms", 1, "I"), ("vy_rms", 1, "I"),
)  # fmt: skip


@dataclass
class PcdFile:
    """A binary PCD: header lines (ending with ``DATA binary``), structured points, trailing bytes."""

    header: list[str]
    points: NDArray[Any]  #: structured array, one field per PCD field
    tail: bytes = b""


def read_pcd(path: Path) -> PcdFile:
    """Read a binary PCD (the nuScenes radar format) without filtering any return."""
    data = Path(path).read_bytes()
    marker = data.find(b"DATA binary\n")
    if marker < 0:
        raise FileFormatError(f"{path}: not a binary PCD file (no 'DATA binary' line)")
    header = data[:marker].decode("ascii", errors="replace").splitlines() + ["DATA binary"]
    keys = {line.split(" ", 1)[0]: line.split()[1:] for line in header if line and not line.startswith("#")}
    try:
        dtype = np.dtype(
            [(name, PCD_TYPES[(typ, int(size))]) for name, size, typ in zip(keys["FIELDS"], keys["SIZE"], keys["TYPE"], strict=True)]
        )
        n = int(keys["POINTS"][0])
    except (KeyError, ValueError, IndexError):
        raise FileFormatError(f"{path}: PCD header lacks FIELDS/SIZE/TYPE/POINTS or uses other types") from None
    start = marker + len(b"DATA binary\n")
    end = start + n * dtype.itemsize
    if len(data) < end:
        raise FileFormatError(f"{path}: PCD holds fewer bytes than its {n} points need")
    return PcdFile(header, np.frombuffer(data, dtype, count=n, offset=start).copy(), data[end:])


def nuscenes_radar_pcd() -> PcdFile:
    """An empty radar sweep with the nuScenes header; the devkit's reader asserts that data
    follow the last point, so a newline ends the file."""
    f = NUSCENES_RADAR_FIELDS
    header = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(name for name, _, _ in f),
        "SIZE " + " ".join(str(size) for _, size, _ in f),
        "TYPE " + " ".join(typ for _, _, typ in f),
        "COUNT " + " ".join("1" for _ in f),
        "WIDTH 0",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        "POINTS 0",
        "DATA binary",
    ]
    return PcdFile(header, np.zeros(0, np.dtype([(name, PCD_TYPES[(typ, size)]) for name, size, typ in f])), b"\n")


def with_points(like: PcdFile, values: NDArray[np.floating]) -> PcdFile:
    """``like`` holding (N, F) ``values`` instead, in its field order and types (integers
    rounded, NaN -> 0); an empty sweep is one all-NaN point, the nuScenes way (the devkit reads
    it as empty)."""
    names = like.points.dtype.names or ()
    vals = np.asarray(values, dtype=np.float64).reshape(-1, len(names))
    if len(vals) == 0:
        vals = np.full((1, len(names)), np.nan)
    out = np.zeros(len(vals), like.points.dtype)
    for i, name in enumerate(names):
        col = vals[:, i]
        out[name] = col if out.dtype[name].kind == "f" else np.rint(np.nan_to_num(col, nan=0.0))
    header = []
    for line in like.header:
        key = line.split(" ", 1)[0]
        header.append(f"{key} {len(out)}" if key in ("WIDTH", "POINTS") else ("HEIGHT 1" if key == "HEIGHT" else line))
    return PcdFile(header, out, like.tail)


def write_pcd(path: Path, pcd: PcdFile) -> None:
    """Write ``pcd`` as a new file at ``path`` (atomically, never through a hard link to a source)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(("\n".join(pcd.header[:-1]) + "\nDATA binary\n").encode("ascii") + pcd.points.tobytes() + pcd.tail)
    os.replace(tmp, path)
