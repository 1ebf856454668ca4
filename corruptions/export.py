"""A corrupted copy of a nuScenes-format dataset, for models that are not in this project.

``python -m corruptions export --dataroot D --version V --out O --corruption X --severity S``
writes ``O`` with the folder layout and the tables of ``D`` unchanged and, for every keyframe
sample of version ``V``, the six camera images (``samples/CAM_*``) and the radar ``.pcd`` files
the sample accumulates (the keyframe sweep and the 4 previous ones of each radar, as BEVCar reads
them) replaced by their corrupted versions. Any model that reads nuScenes can then be scored on
the corruption with its own tooling, beside the numbers of ``python -m bevcar.robustness``.

How a sample is corrupted: it is read into a :class:`~bevcontract.SensorFrame` (images at
their stored size, radar returns moved to the ego frame at the RADAR_FRONT keyframe, as
``bevcar.data.nuscenes`` does), passed through a
:class:`~corruptions.stream.CorruptionStream` scene by scene in time order (so temporal
corruptions see the previous keyframes), and the changed sensors are written back: images as JPEG
(quality 95), radar returns moved back into each radar's frame at its sweep time and stored with
the original file's PCD header. Files that a corruption leaves unchanged, and everything that is
not a sample image or radar file (tables, maps, camera sweeps), are hard links to the source where
the file system allows it, else copies; a changed file is always written as a new file, so the
source dataset is never modified.

Corruptions that change calibration, pose or time (``camera_extrinsic``, ``radar_time_shift``,
...) cannot be stored per sample in nuScenes tables, which share calibrations between samples:
they are refused with one line. ``O/corruption.json`` records what was applied.

Why a staging folder: the copy is written into ``.O.partial`` beside ``O`` and renamed to ``O``
when complete, so a killed export never leaves a folder that a devkit would load as a finished
(but partly clean) dataset. The rerun removes the partial copy a killed export left and starts
again.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    CAMERA_NAMES,
    RADAR_FIELDS,
    RADAR_NAMES,
    RADAR_SWEEPS,
    RadarPoints,
    SensorFrame,
    invert_rigid,
    make_rigid,
)
from bevcontract.errors import FileFormatError, UsageError, check_out_folder
from bevcontract.pcd import PcdFile, read_pcd, with_points, write_pcd

from .base import Corruption, check_seed, check_severity
from .registry import get_corruption
from .stream import CorruptionStream

#: Tables the export reads (all others are copied as they are).
READ_TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")
JPEG_QUALITY = 95
#: What ``corruption.json`` says about its writer.
WRITER = "python -m corruptions export"


def _write_new(path: Path, data: bytes) -> None:
    """Write ``data`` as a new file at ``path`` (never through a hard link to the source)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


# --- reading samples ----------------------------------------------------------------------------


def _rigid(record: Mapping[str, Any]) -> NDArray[np.float64]:
    """4x4 parent_T_child of a record with ``translation`` and w, x, y, z ``rotation``."""
    w, x, y, z = (float(v) for v in record["rotation"])
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return make_rigid(rot, np.asarray(record["translation"], dtype=np.float64))


@dataclass
class Tables:
    """The tables of one version, indexed by token."""

    root: Path
    version: str
    scenes: list[dict[str, Any]]
    sample: dict[str, dict[str, Any]]
    sample_data: dict[str, dict[str, Any]]
    calibrated_sensor: dict[str, dict[str, Any]]
    ego_pose: dict[str, dict[str, Any]]
    sensor: dict[str, dict[str, Any]]
    #: sample token -> {channel: sample_data token of its keyframe}
    keyframes: dict[str, dict[str, str]] = field(default_factory=dict)

    @classmethod
    def load(cls, root: Path, version: str) -> Tables:
        raw: dict[str, list[dict[str, Any]]] = {}
        for name in READ_TABLES:
            path = root / version / f"{name}.json"
            try:
                raw[name] = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError, UnicodeDecodeError):
                raise FileFormatError(f"{path} is missing or not JSON; pass a complete nuScenes version folder") from None
        t = cls(
            root, version, raw["scene"],
            *({r["token"]: r for r in raw[n]} for n in READ_TABLES[1:]),
        )  # fmt: skip
        for sd in raw["sample_data"]:
            if sd.get("is_key_frame"):
                cs = t.calibrated_sensor[sd["calibrated_sensor_token"]]
                channel = t.sensor[cs["sensor_token"]]["channel"]
                t.keyframes.setdefault(sd["sample_token"], {})[channel] = sd["token"]
        return t

    def scene_samples(self) -> Iterator[tuple[str, list[str]]]:
        """(scene name, sample tokens in time order) of every scene."""
        for scene in sorted(self.scenes, key=lambda s: s["name"]):
            tokens, tok = [], scene["first_sample_token"]
            while tok:
                tokens.append(tok)
                tok = self.sample[tok]["next"]
            yield scene["name"], tokens


@dataclass
class SampleFiles:
    """Where a sample's sensors live: image files per camera, PCD files per (radar, sweep)."""

    images: list[Path]
    radar: dict[tuple[int, int], tuple[Path, NDArray[np.float64]]]  #: -> (file, ego_key_T_sensor)
    pcds: dict[tuple[int, int], PcdFile]


def read_sample(t: Tables, token: str, scene: str) -> tuple[SensorFrame, SampleFiles]:
    """A keyframe sample as a SensorFrame and the files it came from."""
    keys = t.keyframes.get(token, {})
    missing = [c for c in (*CAMERA_NAMES, *RADAR_NAMES) if c not in keys]
    if missing:
        raise FileFormatError(f"{t.root / t.version}: sample {token} has no keyframe of {missing}")
    images, img_paths, pix, ego_T_cam = [], [], [], []
    for cam in CAMERA_NAMES:
        sd = t.sample_data[keys[cam]]
        path = t.root / sd["filename"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileFormatError(f"{path}: not a readable image")
        images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        img_paths.append(path)
        cs = t.calibrated_sensor[sd["calibrated_sensor_token"]]
        pix.append(np.asarray(cs["camera_intrinsic"], dtype=np.float64))
        ego_T_cam.append(_rigid(cs))
    if len({im.shape for im in images}) != 1:
        raise FileFormatError(f"sample {token}: the six images differ in size; the export needs one size")
    key_sd = t.sample_data[keys["RADAR_FRONT"]]
    world_T_key = _rigid(t.ego_pose[key_sd["ego_pose_token"]])
    key_T_world = invert_rigid(world_T_key)
    pts, sensor, sweep = [], [], []
    radar_files: dict[tuple[int, int], tuple[Path, NDArray[np.float64]]] = {}
    pcds: dict[tuple[int, int], PcdFile] = {}
    ego_T_radar = []
    for r, name in enumerate(RADAR_NAMES):
        sd = t.sample_data[keys[name]]
        ego_T_radar.append(_rigid(t.calibrated_sensor[sd["calibrated_sensor_token"]]))
        for k in range(RADAR_SWEEPS):
            path = t.root / sd["filename"]
            pcd = read_pcd(path)
            vals = np.stack([pcd.points[f].astype(np.float64) for f in pcd.points.dtype.names or ()], 1)
            vals = vals[np.isfinite(vals[:, 0])]  # the all-NaN point of an empty sweep
            key_T_sensor = key_T_world @ _rigid(t.ego_pose[sd["ego_pose_token"]]) @ _rigid(
                t.calibrated_sensor[sd["calibrated_sensor_token"]]
            )
            xyz = vals[:, :3] @ key_T_sensor[:3, :3].T + key_T_sensor[:3, 3]
            lag_s = np.full((len(vals), 1), (key_sd["timestamp"] - sd["timestamp"]) / 1e6)
            pts.append(np.concatenate([xyz, vals[:, 3 : len(RADAR_FIELDS) - 1], lag_s], 1))
            sensor.append(np.full(len(vals), r, np.int8))
            sweep.append(np.full(len(vals), k, np.int8))
            radar_files[(r, k)] = (path, key_T_sensor)
            pcds[(r, k)] = pcd
            if not sd["prev"]:
                break
            sd = t.sample_data[sd["prev"]]
    sample = t.sample[token]
    frame = SensorFrame(
        images=np.stack(images),
        pix_T_cam=np.stack(pix),
        ego_T_cam=np.stack(ego_T_cam),
        radar=RadarPoints(np.concatenate(pts).astype(np.float32), np.concatenate(sensor), np.concatenate(sweep)),
        ego_T_radar=np.stack(ego_T_radar),
        world_T_ego=world_T_key,
        timestamp_us=int(sample["timestamp"]),
        frame_id=token,
        meta={"scene": scene, "source": "nuscenes"},
    )
    return frame.validate(), SampleFiles(img_paths, radar_files, pcds)


# --- writing ------------------------------------------------------------------------------------


def link_tree(src: Path, dst: Path) -> int:
    """Hard-link (else copy) every file of ``src`` into ``dst``; returns the number of files."""
    n = 0
    for dirpath, _, files in os.walk(src):
        here = Path(dirpath)
        target = dst / here.relative_to(src)
        target.mkdir(parents=True, exist_ok=True)
        for f in files:
            try:
                os.link(here / f, target / f)
            except OSError:
                shutil.copy2(here / f, target / f)
            n += 1
    return n


def _check_unstorable(clean: SensorFrame, out: SensorFrame, name: str) -> None:
    """Refuse a corruption whose effect the dataset's shared tables cannot hold per sample."""
    for field_name in ("pix_T_cam", "ego_T_cam", "ego_T_radar", "world_T_ego"):
        if not np.array_equal(getattr(clean, field_name), getattr(out, field_name)):
            raise UsageError(
                f"--corruption {name} changes {field_name}, which nuScenes tables share between samples; "
                "export image or radar corruptions, or evaluate this one with python -m bevcar.robustness"
            )
    if clean.timestamp_us != out.timestamp_us or out.image_hw != clean.image_hw:
        raise UsageError(f"--corruption {name} changes the timestamp or image size, which a dataset copy cannot hold")


def write_sample(clean: SensorFrame, out: SensorFrame, files: SampleFiles, dst_of: Any, written: set[Path]) -> dict[str, int]:
    """Write the sensors ``out`` changed; returns counts of images and radar files written."""
    n = {"images": 0, "radar_files": 0, "shared_radar_files": 0}
    for i, path in enumerate(files.images):
        if out.images[i] is clean.images[i] or np.array_equal(out.images[i], clean.images[i]):
            continue
        ok, buf = cv2.imencode(path.suffix or ".jpg", cv2.cvtColor(out.images[i], cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])  # fmt: skip
        if not ok:
            raise FileFormatError(f"could not encode {path.name}")
        _write_new(dst_of(path), buf.tobytes())
        n["images"] += 1
    if out.radar is clean.radar:
        return n
    for (r, k), (path, key_T_sensor) in files.radar.items():
        before = (clean.radar.sensor == r) & (clean.radar.sweep == k)
        after = (out.radar.sensor == r) & (out.radar.sweep == k)
        pts = out.radar.points[after].astype(np.float64)
        if before.sum() == after.sum() and np.array_equal(clean.radar.points[before], out.radar.points[after]):
            continue
        dst = dst_of(path)
        if dst in written:  # a sweep inside two samples' windows: the earlier sample's version stays
            n["shared_radar_files"] += 1
            continue
        sensor_T_key = invert_rigid(key_T_sensor)
        vals = pts[:, : len(RADAR_FIELDS) - 1].copy()
        vals[:, :3] = pts[:, :3] @ sensor_T_key[:3, :3].T + sensor_T_key[:3, 3]
        write_pcd(dst, with_points(files.pcds[(r, k)], vals))
        written.add(dst)
        n["radar_files"] += 1
    return n


def check_export_args(dataroot: Path, version: str, out: Path, corruption: str, severity: int, seed: int) -> Corruption:
    """Every check of ``export`` before anything is written; returns the corruption."""
    c = get_corruption(corruption)
    check_severity(c, severity)
    check_seed(seed)
    if not dataroot.is_dir():
        raise UsageError(f"--dataroot {str(dataroot)!r} is not a folder; pass the folder that holds {version}/, samples/ and sweeps/")
    missing = [t for t in READ_TABLES if not (dataroot / version / f"{t}.json").is_file()]
    if missing:
        found = sorted(p.name for p in dataroot.iterdir() if p.is_dir() and p.name.startswith("v"))
        raise UsageError(
            f"--version {version!r}: {dataroot / version} lacks the tables {missing} (version folders here: {found or 'none'})"
        )
    check_out_folder(out)
    src, dst = dataroot.resolve(), out.resolve()
    if dst == src or src in dst.parents or dst in src.parents:
        raise UsageError(f"--out {str(out)!r} overlaps --dataroot; write the copy next to the dataset, not inside it")
    if out.is_dir() and any(out.iterdir()):
        raise UsageError(f"--out {str(out)!r} is not empty; pass a new or empty folder")
    staging = staging_folder(out)
    if staging.exists() and not (staging / PARTIAL_MARKER).is_file():
        raise UsageError(f"{str(staging)!r} (the export's staging folder) exists and is not a partial export; move it away")
    return c


#: Written first into the staging folder: what makes a leftover folder safe to remove.
PARTIAL_MARKER = ".partial-export.json"


def staging_folder(out: Path) -> Path:
    """Where the copy is written before it is renamed to ``out`` (same folder: same file system)."""
    out = Path(os.path.abspath(out))
    return out.parent / f".{out.name}.partial"


def export_corrupted(
    dataroot: str | Path, version: str, out: str | Path, corruption: str, severity: int, seed: int = 0,
    log: Any = print,
) -> dict[str, Any]:  # fmt: skip
    """Write the corrupted copy (see the module doc); returns what ``corruption.json`` records."""
    root, dst_root = Path(dataroot), Path(out)
    c = check_export_args(root, version, dst_root, corruption, severity, seed)
    tables = Tables.load(root, version)
    scenes = list(tables.scene_samples())
    if not any(tokens for _, tokens in scenes):
        raise FileFormatError(f"{root / version} holds no samples")
    # one sample before any write: a corruption the tables cannot hold is refused up front
    scene0, tokens0 = next((s, t) for s, t in scenes if t)
    first, _ = read_sample(tables, tokens0[0], scene0)
    _check_unstorable(first, c(first, severity, seed=seed), c.name)
    final_root, dst_root = dst_root, staging_folder(dst_root)
    if dst_root.exists():  # left by a killed export (check_export_args saw its marker)
        log(f"removing the partial copy a killed export left in {dst_root}")
        shutil.rmtree(dst_root)
    dst_root.mkdir(parents=True)
    (dst_root / PARTIAL_MARKER).write_text(json.dumps({"out": str(final_root), "pid": os.getpid()}) + "\n")
    n_files = link_tree(root, dst_root)

    def dst_of(path: Path) -> Path:
        return dst_root / path.relative_to(root)

    counts = {"samples": 0, "images": 0, "radar_files": 0, "shared_radar_files": 0}
    written: set[Path] = set()
    stream = CorruptionStream(c, severity, seed=seed)
    for scene, tokens in scenes:
        stream.reset()
        for token in tokens:
            frame, files = read_sample(tables, token, scene)
            corrupted = stream(frame)
            _check_unstorable(frame, corrupted, c.name)
            for k, v in write_sample(frame, corrupted, files, dst_of, written).items():
                counts[k] += v
            counts["samples"] += 1
        log(f"{scene}: {len(tokens)} samples")
    record = {
        "writer": WRITER, "corruption": c.name, "severity": int(severity), "seed": int(seed),
        "source_dataroot": str(root.resolve()), "version": version, "files": n_files, **counts,
    }  # fmt: skip
    (dst_root / "corruption.json").write_text(json.dumps(record, indent=1) + "\n")
    (dst_root / PARTIAL_MARKER).unlink()
    if final_root.is_dir():
        final_root.rmdir()  # empty (checked up front): the complete copy takes its place
    os.replace(dst_root, final_root)
    return record
