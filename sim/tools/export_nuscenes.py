"""Write a simulated scene as a nuScenes-format dataset (tables, JPEGs, radar .pcd, map expansion).

Why: any nuScenes-based model or tool (the devkit, BEVCar's own loader, :mod:`bevcar.data.nuscenes`)
can then run on simulated scenes unchanged, and the loader can be checked against the simulator.

Usage::

    python -m sim.tools.export_nuscenes --scenario urban_grid --frames 10 --out /tmp/sim_nusc [--seed 0]

Layout written under ``--out`` (``--version`` default ``v1.0-sim``)::

    v1.0-sim/*.json                   the 13 nuScenes tables
    samples/CAM_*/<log>__CAM_*__<t>.jpg        keyframe images (the rendered size)
    samples/RADAR_*/<log>__RADAR_*__<t>.pcd    keyframe radar sweeps (sensor frame, binary PCD)
    sweeps/RADAR_*/<log>__RADAR_*__<t>.pcd     the 4 earlier sweeps of every keyframe
    samples/LIDAR_TOP/<log>__LIDAR_TOP__<t>.pcd.bin
                                               keyframe lidar sweeps (sensor frame, float32
                                               x, y, z, intensity, ring: nuScenes .pcd.bin)
    maps/expansion/<location>.json             the simulated map, expansion format v1.3
    maps/<token>.png                           a 1 x 1 placeholder semantic prior (devkit needs a file)

Choices (documented, because nuScenes tools rely on them):

* **Location.** The devkit's map API accepts only the four nuScenes location names, so the map
  is written under one of them (default ``boston-seaport``: SUMO networks drive on the right, as
  Boston does, while the three Singapore maps are left-hand traffic). Each export is its own
  dataroot, so nothing clashes with real maps. The real scenario name is kept in the log table
  (``logfile`` = ``sim-<scenario>-seed<seed>``, ``vehicle`` = ``sim``) and in the scene name and
  description. Map coordinates are the simulator's world coordinates.
* **Time.** Timestamps are ``TIMESTAMP_BASE_US + round(sim_time_s * 1e6)`` (µs, Unix-like like
  nuScenes, and positive even for the sweeps before the first keyframe).
* **Radar sweeps.** The simulator gives each frame 5 sweeps per radar with time lags; sweep k of a
  keyframe becomes the k-th ``prev`` of its keyframe sample_data, timestamps keyframe - lag, each
  with its own ego pose (the simulator's constant-velocity back-extrapolation along the ego x
  axis). Points go back to each radar's sensor frame with ``ego_T_radar``. With the default
  keyframe interval (0.5 s, nuScenes' 2 Hz) the chains are monotonic in time; much shorter
  intervals interleave timestamps of neighbouring keyframes (the loader still works).
* **Lidar.** One LIDAR_TOP sweep per keyframe (no lidar sweeps between keyframes), cast by
  :mod:`sim.sensors.lidar` (32 beams like the HDL-32E, -30.67 ... +10.67 deg, 1/3 deg azimuth
  steps, 80 m range) against the scene the cameras draw: the ground plane and the vehicle and
  pedestrian boxes (no buildings or kerbs: the renderer has none). It is instantaneous at the
  keyframe, shares the keyframe's ego pose, and its noise comes from
  ``default_rng([seed, k, LIDAR_SEED])``. The calibrated_sensor is the nuScenes n015 vehicle's
  LIDAR_TOP (``sim.sensors.lidar.rig_lidar``), the vehicle of the rig's camera set. About 24,000
  points per sweep on an open road (nuScenes: ~34,000, with buildings and vegetation).
* **Annotations.** Every vehicle within ``annotation_range_m`` of the ego: global box centre
  (ground height + h/2), size w, l, h, yaw quaternion, category from the simulator, visibility
  token from ``sim.sensors.gt.vehicle_visibility`` (levels 1..4), attribute moving/stopped (cycles: with
  rider). ``num_lidar_pts`` counts the points of the keyframe lidar sweep inside the 3-D box and
  ``num_radar_pts`` the returns of the five radars' keyframe sweeps inside it (no filtering), both
  from the float32 values written, so the devkit's ``points_in_box`` on the files gives the same
  counts. Vehicles beyond the lidar's range (or hidden from it) have ``num_lidar_pts`` 0, and
  devkit-based loaders that keep only boxes with points drop them, as on real data.
* **Cameras.** Intrinsics are written at the rendered image size, which is also the stored
  ``width``/``height``; there are no camera sweeps (keyframes only).
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import re
import shutil
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image
from pyquaternion import Quaternion
from shapely.geometry import Polygon

from bevcontract import (
    CAMERA_NAMES,
    CONDITIONS,
    MAP_CLASSES,
    RADAR_NAMES,
    RADAR_SWEEPS,
    SensorFrame,
    invert_rigid,
    make_rigid,
    transform_points,
)
from bevcontract.errors import UsageError, check_out_folder, out_path, run_cli
from bevcontract.pcd import NUSCENES_RADAR_FIELDS, nuscenes_radar_pcd, with_points, write_pcd
from scenarios import load_scenario
from sim.frame_source import checked_scenario
from sim.sensors.gt import vehicle_visibility
from sim.sensors.lidar import LidarConfig, LidarSimulator
from sim.sensors.rig import IMAGE_SIZES, SensorRig, SensorRigConfig
from sim.world.state import StaticMap, VehicleBox, WorldState
from sim.world.sumo import SumoWorld

PROG = "python -m sim.tools.export_nuscenes"

#: The four map names the devkit accepts.
NUSCENES_LOCATIONS: tuple[str, ...] = (
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
)
DEFAULT_LOCATION: str = "boston-seaport"
DEFAULT_VERSION: str = "v1.0-sim"
#: Added to simulation time (µs) for every timestamp: 2020-09-13 12:26:40 UTC.
TIMESTAMP_BASE_US: int = 1_600_000_000_000_000
#: Seed family of the lidar sweeps: frame k of seed s draws from
#: ``default_rng([s, k, LIDAR_SEED])``.
LIDAR_SEED: int = 0x11DA
#: The 23 nuScenes categories (the simulator's are added when they are not among them).
NUSCENES_CATEGORIES: tuple[str, ...] = (
    "animal", "human.pedestrian.adult", "human.pedestrian.child",
    "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.stroller", "human.pedestrian.wheelchair",
    "movable_object.barrier", "movable_object.debris", "movable_object.pushable_pullable",
    "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle",
    "vehicle.trailer", "vehicle.truck",
)  # fmt: skip
NUSCENES_ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider",
    "cycle.without_rider", "pedestrian.sitting_lying_down", "pedestrian.standing",
    "pedestrian.moving",
)  # fmt: skip
VISIBILITY_LEVELS: dict[str, str] = {"1": "v0-40", "2": "v40-60", "3": "v60-80", "4": "v80-100"}
_MARKER = ".bevcar-sim-export"


class ExportError(UsageError):
    """Bad export arguments or an output folder that cannot be written; the message says why."""


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_scene` wrote."""

    out_dir: Path
    version: str
    scene_name: str
    location: str
    sample_tokens: tuple[str, ...]
    n_annotations: int
    n_radar_files: int
    invalid_polygons: int
    n_lidar_points: int = 0
    n_annotations_with_lidar: int = 0


def token(*parts: object) -> str:
    """A deterministic 32-hex token (nuScenes tokens look like this) from its key parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def quaternion_wxyz(rotation: NDArray[np.floating]) -> list[float]:
    """w, x, y, z quaternion of a 3x3 rotation (nuScenes order)."""
    q = Quaternion(matrix=np.asarray(rotation, dtype=np.float64), atol=1e-6)
    return [float(v) for v in q.elements]


def yaw_quaternion_wxyz(yaw_rad: float) -> list[float]:
    """w, x, y, z quaternion of a rotation about z (box headings)."""
    return [float(np.cos(yaw_rad / 2)), 0.0, 0.0, float(np.sin(yaw_rad / 2))]


# --- radar .pcd ----------------------------------------------------------------------------------------


def write_radar_pcd(path: Path, points_sensor: NDArray[np.floating]) -> None:
    """Write (N, 18) returns (sensor frame, RADAR_FIELDS[:18] order) as a devkit-readable PCD
    (an empty sweep the nuScenes way: one all-NaN point)."""
    write_pcd(path, with_points(nuscenes_radar_pcd(), points_sensor))


def sweep_lags_s(
    frame: SensorFrame, period_s: float, n_sweeps: int = RADAR_SWEEPS
) -> NDArray[np.float64]:
    """(5, n_sweeps) time lag of every radar sweep behind the keyframe, read from the returns.

    A sweep without returns gets its radar's phase (from its other sweeps) plus k periods; a radar
    without any return gets phase 0. That is exact for the simulator's timing model.
    """
    t = frame.radar.field("time").astype(np.float64)
    lags = np.zeros((len(RADAR_NAMES), n_sweeps))
    for r in range(len(RADAR_NAMES)):
        mine = frame.radar.sensor == r
        phases = [
            float(np.median(t[mine & (frame.radar.sweep == k)])) - k * period_s
            for k in range(n_sweeps)
            if np.any(mine & (frame.radar.sweep == k))
        ]
        phase = float(np.median(phases)) if phases else 0.0
        for k in range(n_sweeps):
            sel = mine & (frame.radar.sweep == k)
            lags[r, k] = float(np.median(t[sel])) if np.any(sel) else phase + k * period_s
    lags[RADAR_NAMES.index("RADAR_FRONT"), 0] = 0.0  # the RADAR_FRONT keyframe defines time zero
    return lags


# --- map expansion --------------------------------------------------------------------------------------


def map_expansion(smap: StaticMap, name: str) -> tuple[dict[str, Any], int]:
    """(expansion JSON v1.3 holding the 7 BEVCar layers of ``smap``, number of invalid polygons).

    Polygon layers become polygon records (no holes); dividers become line records. The devkit
    skips invalid polygons of every layer but drivable_area, so the count is reported.
    """
    nodes: list[dict[str, Any]] = []
    polygons: list[dict[str, Any]] = []
    lines: list[dict[str, Any]] = []
    layers: dict[str, list[dict[str, Any]]] = {c: [] for c in MAP_CLASSES}
    invalid = 0

    def add_nodes(kind: str, i: int, pts: NDArray[np.float64]) -> list[str]:
        toks = []
        for j, (x, y) in enumerate(np.asarray(pts, dtype=np.float64)[:, :2]):
            tok = token(name, "node", kind, i, j)
            nodes.append({"token": tok, "x": float(x), "y": float(y)})
            toks.append(tok)
        return toks

    for layer in MAP_CLASSES:
        for i, item in enumerate(getattr(smap, layer)):
            pts = np.asarray(item, dtype=np.float64)
            rec_tok = token(name, layer, i)
            if layer in ("road_divider", "lane_divider"):
                if len(pts) < 2:
                    continue
                line_tok = token(name, "line", layer, i)
                lines.append({"token": line_tok, "node_tokens": add_nodes(layer, i, pts)})
                rec: dict[str, Any] = {"token": rec_tok, "line_token": line_tok}
                if layer == "road_divider":
                    rec["road_segment_token"] = None
                else:
                    rec["lane_divider_segments"] = []
                layers[layer].append(rec)
                continue
            if len(pts) < 3:
                continue
            invalid += int(not Polygon(pts[:, :2]).is_valid)
            poly_tok = token(name, "polygon", layer, i)
            polygons.append(
                {"token": poly_tok, "exterior_node_tokens": add_nodes(layer, i, pts), "holes": []}
            )
            if layer == "drivable_area":
                layers[layer].append({"token": rec_tok, "polygon_tokens": [poly_tok]})
            elif layer == "stop_line":
                layers[layer].append(
                    {
                        "token": rec_tok,
                        "polygon_token": poly_tok,
                        "stop_line_type": "STOP_SIGN",
                        "ped_crossing_tokens": [],
                        "traffic_light_tokens": [],
                        "road_block_token": None,
                    }
                )
            elif layer == "ped_crossing":
                layers[layer].append(
                    {"token": rec_tok, "polygon_token": poly_tok, "road_segment_token": None}
                )
            elif layer == "carpark_area":
                layers[layer].append(
                    {
                        "token": rec_tok,
                        "polygon_token": poly_tok,
                        "orientation": 0.0,
                        "road_block_token": None,
                    }
                )
            else:
                layers[layer].append({"token": rec_tok, "polygon_token": poly_tok})
    b = smap.bounds_xy_m
    return (
        {
            "version": "1.3",
            "canvas_edge": [float(max(b[2], 1.0)), float(max(b[3], 1.0))],
            "polygon": polygons,
            "line": lines,
            "node": nodes,
            **layers,
            "road_segment": [],
            "road_block": [],
            "lane": [],
            "traffic_light": [],
            "lane_connector": [],
            "arcline_path_3": {},
            "connectivity": {},
        },
        invalid,
    )


# --- the scene ------------------------------------------------------------------------------------------


def _attribute(box: VehicleBox) -> str:
    """nuScenes attribute name of a vehicle box (moving / stopped, cycles with rider)."""
    if box.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider"
    return "vehicle.moving" if float(np.hypot(*box.velocity_xy_mps)) > 0.5 else "vehicle.stopped"


#: A nuScenes version folder name: ``v1.0-trainval``, ``v1.0-mini``, ``v1.0-sim`` (no path parts).
VERSION_PATTERN = re.compile(r"v\d+\.\d+-[A-Za-z0-9_]+")


def check_version(version: str) -> str:
    """Refuse a version that is not a plain nuScenes version folder name (the devkit joins it to
    the dataroot, so ``..`` or ``/`` would write elsewhere)."""
    if not VERSION_PATTERN.fullmatch(version):
        raise ExportError(
            f"--version {version!r} is not a nuScenes version name; use the form v1.0-NAME, e.g. {DEFAULT_VERSION}"
        )
    return version


def check_out(out_dir: Path, version: str, overwrite: bool) -> None:
    """Refuse an ``out_dir`` that cannot take this export (read-only: nothing is written here)."""
    check_out_folder(out_dir)
    if (out_dir / version).exists():
        if not overwrite:
            raise ExportError(
                f"{str(out_dir / version)!r} exists: pass overwrite=True (--overwrite) or another --out"
            )
        if not (out_dir / _MARKER).exists():
            raise ExportError(
                f"{str(out_dir)!r} holds a {version} folder that this exporter did not write: "
                "refusing to delete it; choose another --out"
            )


def _prepare_out(out_dir: Path, version: str, overwrite: bool) -> None:
    """Create ``out_dir``; refuse to write over an existing export unless ``overwrite``."""
    check_out(out_dir, version, overwrite)
    killed = (out_dir / _MARKER).exists() and not (out_dir / version).exists()  # a killed export's files
    if (out_dir / version).exists() or killed:  # check_out passed: overwrite is set, or the files are ours
        for sub in (version, f".{version}.partial", "samples", "sweeps", "maps"):
            if (out_dir / sub).exists():
                shutil.rmtree(out_dir / sub)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / _MARKER).write_text("written by sim.tools.export_nuscenes\n")


class _Tables:
    """The 13 nuScenes tables of one export being filled, with deterministic tokens."""

    def __init__(self, ns: str, logfile: str) -> None:
        self.ns, self.logfile = ns, logfile
        self.rows: dict[str, list[dict[str, Any]]] = {name: [] for name in _TABLE_NAMES}
        self._category: dict[str, str] = {}
        self._calibrated: dict[tuple[Any, ...], str] = {}
        self._filenames: set[str] = set()
        for name in NUSCENES_CATEGORIES:
            self.category(name)
        self.attribute = {a: token("attribute", a) for a in NUSCENES_ATTRIBUTES}
        self.rows["attribute"] = [
            {"token": v, "name": k, "description": k} for k, v in self.attribute.items()
        ]
        self.rows["visibility"] = [
            {"token": k, "level": v, "description": f"visibility of whole object is {v[1:]} %"}
            for k, v in VISIBILITY_LEVELS.items()
        ]
        self.sensor = {c: token("sensor", c) for c in _CHANNELS}
        self.rows["sensor"] = [
            {"token": self.sensor[c], "channel": c, "modality": m} for c, m in _CHANNELS.items()
        ]
        #: sample_data records per channel in time order (prev/next linked by :meth:`finish`)
        self.chains: dict[str, list[dict[str, Any]]] = {c: [] for c in _CHANNELS}
        self.annotations: dict[str, list[dict[str, Any]]] = {}  # per instance, in time order
        self.instances: dict[str, dict[str, Any]] = {}

    def category(self, name: str) -> str:
        """Token of category ``name`` (added when the simulator uses a non-nuScenes one)."""
        if name not in self._category:
            self._category[name] = token("category", name)
            self.rows["category"].append(
                {"token": self._category[name], "name": name, "description": f"{name} (simulated)"}
            )
        return self._category[name]

    def calibrated(
        self, channel: str, ego_T_sensor: NDArray[np.float64], K: NDArray[np.float64] | None
    ) -> str:
        """Token of the calibrated_sensor record (one per distinct calibration of a channel)."""
        key = (
            channel,
            tuple(np.round(ego_T_sensor, 12).ravel()),
            None if K is None else tuple(np.asarray(K).ravel()),
        )
        if key not in self._calibrated:
            self._calibrated[key] = token(
                self.ns, "calibrated_sensor", channel, len(self._calibrated)
            )
            self.rows["calibrated_sensor"].append(
                {
                    "token": self._calibrated[key],
                    "sensor_token": self.sensor[channel],
                    "translation": [float(v) for v in ego_T_sensor[:3, 3]],
                    "rotation": quaternion_wxyz(ego_T_sensor[:3, :3]),
                    "camera_intrinsic": [] if K is None else np.asarray(K).tolist(),
                }
            )
        return self._calibrated[key]

    def ego_pose(self, key: str, ts_us: int, world_T_ego: NDArray[np.float64]) -> str:
        """Add an ego_pose record; returns its token."""
        tok = token(self.ns, "ego_pose", key)
        self.rows["ego_pose"].append(
            {
                "token": tok,
                "timestamp": int(ts_us),
                "rotation": quaternion_wxyz(world_T_ego[:3, :3]),
                "translation": [float(v) for v in world_T_ego[:3, 3]],
            }
        )
        return tok

    def filename(self, folder: str, channel: str, ts_us: int, ext: str) -> str:
        """A nuScenes-style relative file name, unique within the export."""
        base = f"{folder}/{channel}/{self.logfile}__{channel}__{ts_us}"
        name, n = f"{base}.{ext}", 1
        while name in self._filenames:
            name, n = f"{base}-{n}.{ext}", n + 1
        self._filenames.add(name)
        return name

    def sample_data(
        self,
        channel: str,
        key: tuple[int, int],
        sample_tok: str,
        pose_tok: str,
        ts_us: int,
        filename: str,
        calibrated_tok: str,
        hw: tuple[int, int] = (0, 0),
    ) -> None:
        """Append a sample_data record to ``channel``'s chain (``key`` = (frame, sweep))."""
        self.chains[channel].append(
            {
                "token": token(self.ns, "sample_data", channel, *key),
                "sample_token": sample_tok,
                "ego_pose_token": pose_tok,
                "calibrated_sensor_token": calibrated_tok,
                "timestamp": int(ts_us),
                "fileformat": "jpg" if filename.endswith(".jpg") else "pcd",
                "is_key_frame": key[1] == 0,
                "height": int(hw[0]),
                "width": int(hw[1]),
                "filename": filename,
                "prev": "",
                "next": "",
            }
        )

    def finish(self) -> None:
        """Link prev/next of sample_data and annotation chains; fill the instance records."""
        for recs in self.chains.values():
            for a, b in itertools.pairwise(recs):
                a["next"], b["prev"] = b["token"], a["token"]
            self.rows["sample_data"].extend(recs)
        for inst_tok, anns in self.annotations.items():
            for a, b in itertools.pairwise(anns):
                a["next"], b["prev"] = b["token"], a["token"]
            inst = self.instances[inst_tok]
            inst.update(
                nbr_annotations=len(anns),
                first_annotation_token=anns[0]["token"],
                last_annotation_token=anns[-1]["token"],
            )
            self.rows["instance"].append(inst)


_TABLE_NAMES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)  # fmt: skip
_CHANNELS: dict[str, str] = {
    **{c: "camera" for c in CAMERA_NAMES},
    **{r: "radar" for r in RADAR_NAMES},
    "LIDAR_TOP": "lidar",
}


def _write_cameras(
    tables: _Tables, out: Path, i: int, frame: SensorFrame, sample_tok: str, pose_tok: str,
    key_ts_us: int, jpeg_quality: int,
) -> None:  # fmt: skip
    """Keyframe JPEGs (4:4:4 chroma, to keep the JPEG loss small) and their sample_data."""
    for c, name in enumerate(CAMERA_NAMES):
        fn = tables.filename("samples", name, key_ts_us, "jpg")
        (out / fn).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(frame.images[c]).save(out / fn, quality=jpeg_quality, subsampling=0)
        cal = tables.calibrated(name, frame.ego_T_cam[c], frame.pix_T_cam[c])
        tables.sample_data(name, (i, 0), sample_tok, pose_tok, key_ts_us, fn, cal, frame.image_hw)


def _write_radars(
    tables: _Tables, out: Path, i: int, world: WorldState, frame: SensorFrame, sample_tok: str,
    key_pose_tok: str, key_ts_us: int, sweep_period_s: float,
) -> tuple[int, NDArray[np.float64]]:  # fmt: skip
    """Every radar's 5 sweeps as .pcd files in its sensor frame.

    Sweep k of radar r was taken ``lag_s`` before the keyframe by an ego shifted back along its
    x axis by ``speed * lag_s`` (the simulator's model); that pose gets its own ego_pose record.
    Returns (number of files, (M, 3) global positions of the keyframe sweeps' returns of all five
    radars, read back from the float32 values written, as the devkit places them).
    """
    lags_s = sweep_lags_s(frame, sweep_period_s)
    speed_mps = float(world.ego.speed_mps)
    world_T_ego = np.asarray(frame.world_T_ego, dtype=np.float64)
    pts_all = frame.radar.points.astype(np.float64)
    n_files = 0
    key_world: list[NDArray[np.float64]] = []
    for r, name in enumerate(RADAR_NAMES):
        ego_T_radar = np.asarray(frame.ego_T_radar[r], dtype=np.float64)
        cal = tables.calibrated(name, ego_T_radar, None)
        for k in reversed(range(RADAR_SWEEPS)):  # oldest first: the chain is in time order
            lag_s = float(lags_s[r, k])
            ts_us = key_ts_us - round(lag_s * 1e6)
            keyego_T_ego = make_rigid(np.eye(3), np.array([-speed_mps * lag_s, 0.0, 0.0]))
            if lag_s == 0.0:
                pose_tok = key_pose_tok
            else:
                pose_tok = tables.ego_pose(f"radar{i}-{r}-{k}", ts_us, world_T_ego @ keyego_T_ego)
            sel = (frame.radar.sensor == r) & (frame.radar.sweep == k)
            pts = pts_all[sel, : len(NUSCENES_RADAR_FIELDS)].copy()
            radar_T_keyego = invert_rigid(keyego_T_ego @ ego_T_radar)
            pts[:, :3] = pts[:, :3] @ radar_T_keyego[:3, :3].T + radar_T_keyego[:3, 3]
            fn = tables.filename("samples" if k == 0 else "sweeps", name, ts_us, "pcd")
            write_radar_pcd(out / fn, pts)
            n_files += 1
            tables.sample_data(name, (i, k), sample_tok, pose_tok, ts_us, fn, cal)
            if k == 0:
                world_T_radar = world_T_ego @ keyego_T_ego @ ego_T_radar
                key_world.append(transform_points(world_T_radar, pts[:, :3].astype(np.float32)))
    return n_files, np.concatenate(key_world) if key_world else np.zeros((0, 3))


def _write_lidar(
    tables: _Tables, out: Path, lidar: LidarSimulator, world: WorldState, frame: SensorFrame,
    sample_tok: str, pose_tok: str, key_ts_us: int, rng: np.random.Generator,
    key: tuple[int, int], cal_tok: str,
) -> NDArray[np.float64]:  # fmt: skip
    """The keyframe LIDAR_TOP sweep as a nuScenes .pcd.bin (float32 x, y, z, intensity, ring in
    the sensor frame); returns the (N, 3) global positions of the points as written."""
    pts = lidar.simulate(world, rng)
    fn = tables.filename("samples", "LIDAR_TOP", key_ts_us, "pcd.bin")
    (out / fn).parent.mkdir(parents=True, exist_ok=True)
    pts.astype("<f4").tofile(out / fn)
    tables.sample_data("LIDAR_TOP", key, sample_tok, pose_tok, key_ts_us, fn, cal_tok)
    world_T_lidar = np.asarray(frame.world_T_ego, np.float64) @ lidar.ego_T_lidar
    return transform_points(world_T_lidar, pts[:, :3])


def _add_annotations(
    tables: _Tables, i: int, world: WorldState, frame: SensorFrame, sample_tok: str,
    annotation_range_m: float, lidar_world: NDArray[np.float64], radar_world: NDArray[np.float64],
) -> None:  # fmt: skip
    """One sample_annotation per vehicle near the ego, with the simulator's visibility level and
    the keyframe lidar and radar points (global positions) inside its box."""
    world_T_ego = np.asarray(frame.world_T_ego, dtype=np.float64)
    ego_xy = world_T_ego[:2, 3]
    boxes = [
        v
        for v in world.vehicles
        if float(np.hypot(v.centre_xy_m[0] - ego_xy[0], v.centre_xy_m[1] - ego_xy[1]))
        < annotation_range_m
    ]
    if not boxes:
        return
    levels = vehicle_visibility(world, boxes)
    for box, level in zip(boxes, levels, strict=True):
        inst_tok = token(tables.ns, "instance", box.vid)
        if inst_tok not in tables.instances:
            tables.instances[inst_tok] = {
                "token": inst_tok,
                "category_token": tables.category(box.category),
                "nbr_annotations": 0,
                "first_annotation_token": "",
                "last_annotation_token": "",
            }
            tables.annotations[inst_tok] = []
        ann: dict[str, Any] = {
            "token": token(tables.ns, "sample_annotation", i, box.vid),
            "sample_token": sample_tok,
            "instance_token": inst_tok,
            "visibility_token": str(int(level)),
            "attribute_tokens": [tables.attribute[_attribute(box)]],
            "translation": [
                float(box.centre_xy_m[0]),
                float(box.centre_xy_m[1]),
                float(box.z_m + box.height_m / 2.0),
            ],
            "size": [float(box.width_m), float(box.length_m), float(box.height_m)],
            "rotation": yaw_quaternion_wxyz(box.heading_rad),
            "prev": "",
            "next": "",
            "num_lidar_pts": _points_in_box(lidar_world, box),
            "num_radar_pts": _points_in_box(radar_world, box),
        }
        tables.annotations[inst_tok].append(ann)  # per instance, for the prev/next chain
        tables.rows["sample_annotation"].append(ann)  # in the simulator's drawing order


def export_scene(
    steps: Sequence[tuple[WorldState, SensorFrame]],
    out_dir: str | Path,
    *,
    scenario_name: str,
    seed: int = 0,
    version: str = DEFAULT_VERSION,
    location: str = DEFAULT_LOCATION,
    scene_name: str | None = None,
    sweep_period_s: float = 1.0 / 13.0,
    jpeg_quality: int = 95,
    annotation_range_m: float = 100.0,
    overwrite: bool = False,
    lidar: LidarConfig = LidarConfig(),
) -> ExportSummary:
    """Write the keyframes ``steps`` (world state and the frame rendered from it) as one scene.

    ``sweep_period_s`` must be the radar model's sweep period (``RadarConfig.sweep_period_s``);
    it places sweeps that have no returns. The map comes from the first step's world. The LIDAR_TOP
    keyframe sweeps are cast here from each step's world (``lidar``; ``seed`` seeds their noise).
    """
    if not steps:
        raise ExportError("export_scene needs at least one (WorldState, SensorFrame) step")
    if location not in NUSCENES_LOCATIONS:
        raise ExportError(
            f"location {location!r} is not a nuScenes map name; the devkit accepts only "
            f"{list(NUSCENES_LOCATIONS)}"
        )
    check_version(version)
    conditions = sorted({f.condition for _, f in steps})
    if any(c not in CONDITIONS for c in conditions):
        raise ExportError(f"frame conditions must be among {CONDITIONS}, got {conditions}")
    for _, frame in steps:
        frame.validate()
    out = Path(out_dir)
    _prepare_out(out, version, overwrite)
    scene_name = scene_name or f"sim-{scenario_name}-seed{seed}"
    logfile = f"sim-{scenario_name}-seed{seed}"
    tables = _Tables(f"{version}/{scene_name}", logfile)
    ns = tables.ns
    log_tok, scene_tok, map_tok = token(ns, "log"), token(ns, "scene"), token(ns, "map")
    sample_toks = [token(ns, "sample", i) for i in range(len(steps))]
    lidar_sim = LidarSimulator(config=lidar)
    lidar_cal = tables.calibrated("LIDAR_TOP", lidar_sim.ego_T_lidar, None)
    n_radar_files = n_lidar_points = 0
    for i, (world, frame) in enumerate(steps):
        key_ts_us = TIMESTAMP_BASE_US + int(frame.timestamp_us)
        s_tok = sample_toks[i]
        tables.rows["sample"].append(
            {
                "token": s_tok,
                "timestamp": key_ts_us,
                "prev": sample_toks[i - 1] if i > 0 else "",
                "next": sample_toks[i + 1] if i + 1 < len(steps) else "",
                "scene_token": scene_tok,
            }
        )
        key_pose = tables.ego_pose(f"key{i}", key_ts_us, np.asarray(frame.world_T_ego, np.float64))
        _write_cameras(tables, out, i, frame, s_tok, key_pose, key_ts_us, jpeg_quality)
        lidar_world = _write_lidar(
            tables, out, lidar_sim, world, frame, s_tok, key_pose, key_ts_us,
            np.random.default_rng([seed, i, LIDAR_SEED]), (i, 0), lidar_cal,
        )  # fmt: skip
        n_lidar_points += len(lidar_world)
        n_files, radar_world = _write_radars(
            tables, out, i, world, frame, s_tok, key_pose, key_ts_us, sweep_period_s
        )
        n_radar_files += n_files
        _add_annotations(
            tables, i, world, frame, s_tok, annotation_range_m, lidar_world, radar_world
        )
    tables.finish()

    tables.rows["log"] = [
        {
            "token": log_tok,
            "logfile": logfile,
            "vehicle": "sim",
            "date_captured": _date_of(TIMESTAMP_BASE_US + int(steps[0][1].timestamp_us)),
            "location": location,
        }
    ]
    tables.rows["scene"] = [
        {
            "token": scene_tok,
            "log_token": log_tok,
            "nbr_samples": len(steps),
            "first_sample_token": sample_toks[0],
            "last_sample_token": sample_toks[-1],
            "name": scene_name,
            "description": (
                f"Simulated scenario {scenario_name}, seed {seed}, condition "
                f"{'/'.join(conditions)}; map stored as location {location}"
            ),
        }
    ]
    png = f"maps/{map_tok}.png"
    (out / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((1, 1), np.uint8)).save(out / png)
    tables.rows["map"] = [
        {"token": map_tok, "log_tokens": [log_tok], "category": "semantic_prior", "filename": png}
    ]
    expansion, invalid = map_expansion(steps[0][0].static_map, f"{scenario_name}-{seed}")
    (out / "maps" / "expansion" / f"{location}.json").write_text(json.dumps(expansion))
    # The tables go to a staging folder renamed into place at the end: a killed export leaves no
    # version folder, so no devkit loads it as complete (and the rerun starts again, see _prepare_out).
    staging = out / f".{version}.partial"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    for name, rows in tables.rows.items():
        (staging / f"{name}.json").write_text(json.dumps(rows, indent=0))
    if (out / version).exists():
        shutil.rmtree(out / version)
    os.replace(staging, out / version)
    return ExportSummary(
        out_dir=out,
        version=version,
        scene_name=scene_name,
        location=location,
        sample_tokens=tuple(sample_toks),
        n_annotations=len(tables.rows["sample_annotation"]),
        n_radar_files=n_radar_files,
        invalid_polygons=invalid,
        n_lidar_points=n_lidar_points,
        n_annotations_with_lidar=sum(
            a["num_lidar_pts"] > 0 for a in tables.rows["sample_annotation"]
        ),
    )


def _points_in_box(pts_world: NDArray[np.float64], box: VehicleBox) -> int:
    """Number of points inside the 3-D box (bounds included, as the devkit's ``points_in_box``)."""
    if len(pts_world) == 0:
        return 0
    c, s = np.cos(box.heading_rad), np.sin(box.heading_rad)
    d = pts_world[:, :2] - np.asarray(box.centre_xy_m)
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    z = pts_world[:, 2] - box.z_m
    inside = (np.abs(along) <= box.length_m / 2) & (np.abs(across) <= box.width_m / 2)
    return int(np.sum(inside & (z >= 0.0) & (z <= box.height_m)))


def _date_of(ts_us: int) -> str:
    return datetime.fromtimestamp(ts_us / 1e6, tz=UTC).strftime("%Y-%m-%d")


# --- simulation -----------------------------------------------------------------------------------------


def simulate_scene(
    scenario: str,
    n_frames: int,
    seed: int = 0,
    *,
    size: str = "network",
    keyframe_interval_s: float = 0.5,
    warmup_s: float = 1.0,
    condition: str = "day",
) -> list[tuple[WorldState, SensorFrame]]:
    """Run ``scenario`` in SUMO and render ``n_frames`` keyframes ``keyframe_interval_s`` apart.

    Each frame's radar noise comes from ``default_rng([seed, k])``, so a run is reproducible.
    """
    if n_frames < 1:
        raise ExportError(f"n_frames must be >= 1, got {n_frames}")
    scn = load_scenario(scenario)
    stride = max(1, round(keyframe_interval_s / scn.step_length_s))
    warmup = max(0, round(warmup_s / scn.step_length_s))
    rig = SensorRig(SensorRigConfig.named(size, condition=condition), episode_seed=seed)
    out: list[tuple[WorldState, SensorFrame]] = []
    with SumoWorld(scn) as sim:
        world = sim.reset(seed)
        for _ in range(warmup):
            world = sim.step()
        for k in range(n_frames):
            if k > 0:
                for _ in range(stride):
                    if sim.done:
                        return out
                    world = sim.step()
            frame = rig.render(
                world,
                f"{scn.name}-s{seed}-{k:05d}",
                np.random.default_rng([seed, k]),
                meta={"scenario": scn.name},
            )
            out.append((world, frame))
    return out


def _run(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Simulate a scenario and write it as a nuScenes-format dataset.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--scenario", required=True, help="scenario name or YAML path")
    ap.add_argument("--frames", type=int, required=True, help="keyframes to write")
    ap.add_argument("--out", type=out_path, required=True, help="dataroot to write")
    ap.add_argument("--seed", type=int, default=0, help="SUMO seed and radar noise seed")
    ap.add_argument("--version", default=DEFAULT_VERSION, help="version folder name")
    ap.add_argument("--location", default=DEFAULT_LOCATION, choices=NUSCENES_LOCATIONS,
                    help="devkit map name the simulated map is stored under")  # fmt: skip
    ap.add_argument("--size", default="native", choices=sorted(IMAGE_SIZES), help="image size")
    ap.add_argument("--keyframe-interval-s", type=float, default=0.5, help="time between keyframes")
    ap.add_argument("--warmup-s", type=float, default=1.0, help="simulated time before frame 0")
    ap.add_argument("--condition", default="day", choices=CONDITIONS, help="scene condition")
    ap.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality")
    ap.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    args = ap.parse_args(argv)
    # every check before anything is simulated or written
    if args.frames < 1:
        raise UsageError(f"--frames must be >= 1, got {args.frames}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    if not (math.isfinite(args.keyframe_interval_s) and args.keyframe_interval_s > 0):
        raise UsageError(f"--keyframe-interval-s must be > 0, got {args.keyframe_interval_s}")
    if not (math.isfinite(args.warmup_s) and args.warmup_s >= 0):
        raise UsageError(f"--warmup-s must be >= 0, got {args.warmup_s}")
    if not 1 <= args.jpeg_quality <= 100:
        raise UsageError(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    check_version(args.version)
    check_out(args.out, args.version, args.overwrite)
    checked_scenario(args.scenario)
    steps = simulate_scene(
        args.scenario,
        args.frames,
        args.seed,
        size=args.size,
        keyframe_interval_s=args.keyframe_interval_s,
        warmup_s=args.warmup_s,
        condition=args.condition,
    )
    summary = export_scene(
        steps,
        args.out,
        scenario_name=Path(args.scenario).stem,
        seed=args.seed,
        version=args.version,
        location=args.location,
        jpeg_quality=args.jpeg_quality,
        overwrite=args.overwrite,
    )
    print(
        f"wrote {len(summary.sample_tokens)} samples, {summary.n_annotations} annotations "
        f"({summary.n_annotations_with_lidar} with lidar points), {summary.n_radar_files} radar "
        f"files, {summary.n_lidar_points} lidar points of scene {summary.scene_name} to "
        f"{summary.out_dir} (version {summary.version}, map as {summary.location})"
    )
    if summary.invalid_polygons:
        print(
            f"note: {summary.invalid_polygons} invalid map polygons; the devkit skips those "
            "outside drivable_area",
            file=sys.stderr,
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim.tools.export_nuscenes``; bad input prints one line, exit 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    sys.exit(main())
