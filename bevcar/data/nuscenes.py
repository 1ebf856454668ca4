"""nuScenes -> the data contract: SensorFrame and BEVTarget exactly as BEVCar's loader builds them.

Why: the testbed compares the network on simulated and on real nuScenes frames, so both sources
must go through one contract and the nuScenes side must match the official pipeline
(``nuscenes_data.py`` of robot-learning-freiburg/BEVCar; docs/data-contract.md, "Loading
nuScenes") item by item:

* **Samples**: ``train`` / ``val`` are the devkit's scene splits (``mini_train`` / ``mini_val`` for
  ``v1.0-mini``), samples sorted by (scene token, timestamp) as the official ``NuscData`` does.
  ``drn`` is the day/rain/night evaluation order: the official ``val_all`` list (111 day, 24 rain,
  15 night scenes, shipped as ``bevcar/data/drn_split.json``), samples of each scene following
  ``next`` from ``first_sample_token``. ``all`` is every scene of the version (by name, ``next``
  order), e.g. for a simulated export; a list of scene names also works.
* **Condition**: from the DRN lists by scene name. A scene that is not listed (train scenes,
  simulated scenes) gets ``default_condition`` ("day" unless you pass another one): the official
  code has no condition for them at all.
* **Images**: the six cameras in CAMERA_NAMES order at their stored resolution (the network's
  collate resizes with PIL nearest); ``pix_T_cam`` is the calibrated intrinsic scaled to the
  stored (or the requested ``image_hw``) size the official way (fx, cx by sx; fy, cy by sy).
* **Radar**: all five radars, the keyframe sweep plus up to 4 previous ones along ``prev``,
  filters disabled, ``remove_close(2.2)`` in the sensor frame, every sweep moved to the ego frame
  at the RADAR_FRONT keyframe time, the time lag appended (19 rows). Velocities stay in each
  radar's frame. Points are concatenated in the official radar order (BACK_RIGHT, BACK_LEFT,
  FRONT, FRONT_LEFT, FRONT_RIGHT), sweep by sweep.
* **Vehicles**: every annotation whose category contains ``'vehicle'``, moved with the LIDAR_TOP
  keyframe ego pose into the reference camera (CAM_FRONT); the 4 corners with the smallest camera
  y, reordered (1st, 2nd, 4th, 3rd), truncated to int32 and ``cv2.fillPoly``'d; ``valid`` is 0 over
  boxes with visibility token ``'1'``. ``corner_order="cyclic"`` draws the top face in its true
  cyclic order instead (no "bow-tie" quadrilaterals).
* **Map**: ``NuScenesMap.get_map_mask`` with ``patch_box = (cam_x, cam_y, 100, 100)``,
  ``patch_angle`` = heading of the reference camera's x axis (degrees), canvas 200 x 200, layers
  in MAP_CLASSES order.

Frames: ``frame_id`` is the sample token, ``timestamp_us`` the sample timestamp, ``world_T_ego``
the LIDAR_TOP keyframe ego pose (the pose the GT uses), ``meta`` holds the scene name, location,
log file and description.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.splits import create_splits_scenes
from PIL import Image
from pyquaternion import Quaternion

from bevcontract import (
    CAMERA_NAMES,
    CONDITIONS,
    DEFAULT_GRID,
    MAP_CLASSES,
    RADAR_FIELDS,
    RADAR_NAMES,
    RADAR_SWEEPS,
    REF_CAMERA_INDEX,
    BEVGrid,
    BEVTarget,
    Condition,
    RadarPoints,
    SensorFrame,
    invert_rigid,
    make_rigid,
)
from bevcontract.errors import FileFormatError

#: The 13 tables every nuScenes version folder holds.
NUSCENES_TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)  # fmt: skip
#: Radar channel order of the official ``get_radar_data`` (the order points are concatenated in).
OFFICIAL_RADAR_ORDER: tuple[str, ...] = (
    "RADAR_BACK_RIGHT",
    "RADAR_BACK_LEFT",
    "RADAR_FRONT",
    "RADAR_FRONT_LEFT",
    "RADAR_FRONT_RIGHT",
)
#: Points closer than this in |x| and |y| of the sensor frame are removed (official min_distance).
RADAR_MIN_DISTANCE_M: float = 2.2
#: The states ``RadarPointCloud.disable_filters()`` keeps (passed per call here, so loading never
#: changes the devkit's class-level filter state that other code may rely on).
_ALL_INVALID_STATES = list(range(18))
_ALL_DYNPROP_STATES = list(range(8))
_ALL_AMBIG_STATES = list(range(5))
#: Object-frame corner signs of Simple-BEV's ``get_xyzlist_from_lenlist`` (length, width, height).
_CORNER_SIGNS = np.array(
    [
        [1, 1, 1], [1, 1, -1], [-1, 1, -1], [-1, 1, 1],
        [1, -1, 1], [1, -1, -1], [-1, -1, -1], [-1, -1, 1],
    ],
    dtype=np.float64,
)  # fmt: skip
#: Top-face corner indices (z = +h/2) in cyclic order, for ``corner_order="cyclic"``.
_TOP_FACE_CYCLIC = (0, 4, 7, 3)
SPLITS: tuple[str, ...] = ("train", "val", "drn", "all")
CornerOrder = Literal["official", "cyclic"]


# --- errors -----------------------------------------------------------------------------------------


class NuScenesDataError(FileFormatError):
    """Bad input to the nuScenes loader; the message names the problem and the fix."""


class DatarootError(NuScenesDataError):
    """The dataroot is missing or does not look like a nuScenes root."""


class VersionError(NuScenesDataError):
    """The requested version folder is missing or incomplete."""


class SplitError(NuScenesDataError):
    """The split name is unknown for this version, or it selects no sample."""


class MapExpansionError(NuScenesDataError):
    """The map expansion JSON of a scene's location is missing."""


# --- the day/rain/night split -----------------------------------------------------------------------


@lru_cache(maxsize=1)
def load_drn_split() -> dict[str, tuple[str, ...]]:
    """The official DRN scene lists {"day": (...111), "rain": (...24), "night": (...15)}.

    Read from the package copy of ``drn-split.json`` so it works from any install location.
    """
    text = resources.files("bevcar").joinpath("data/drn_split.json").read_text()
    cats = json.loads(text)["categories"]
    return {c: tuple(cats[c]) for c in CONDITIONS}


def drn_val_scenes() -> list[str]:
    """The official ordered ``val_all`` list: day scenes, then rain, then night (150 names)."""
    split = load_drn_split()
    return [s for c in CONDITIONS for s in split[c]]


def drn_condition(scene_name: str, default: Condition = "day") -> Condition:
    """Condition of a scene by the DRN lists; ``default`` for scenes the lists do not name."""
    for cond, names in load_drn_split().items():
        if scene_name in names:
            return cond  # type: ignore[return-value]
    return default


# --- dataset checks and scene selection ---------------------------------------------------------------


def check_dataroot(dataroot: str | os.PathLike[str], version: str) -> Path:
    """Return the dataroot as a Path after checking it holds a complete ``version`` folder.

    Why: the devkit fails late with bare AssertionErrors or KeyErrors; this names the fix.
    """
    root = Path(dataroot).expanduser()
    if not root.is_dir():
        raise DatarootError(
            f"nuScenes dataroot {str(root)!r} does not exist or is not a folder: pass the folder "
            "that holds the version folder (e.g. v1.0-trainval/), samples/, sweeps/ and maps/"
        )
    table_root = root / version
    if not table_root.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v"))
        raise VersionError(
            f"nuScenes version {version!r} not found under {str(root)!r} (version folders found: "
            f"{found or 'none'}): pass one of those as version, or download/extract {version} there"
        )
    missing = [t for t in NUSCENES_TABLES if not (table_root / f"{t}.json").is_file()]
    if missing:
        raise VersionError(
            f"nuScenes version folder {str(table_root)!r} lacks the tables {missing}: re-extract "
            f"the {version} metadata archive (all 13 tables: {list(NUSCENES_TABLES)})"
        )
    return root


def split_scene_names(
    version: str, split: str | Sequence[str], available: Sequence[str]
) -> list[str]:
    """Ordered scene names of ``split`` that exist in a version holding the ``available`` scenes.

    ``train``/``val`` map to ``mini_train``/``mini_val`` on ``v1.0-mini``; other devkit split
    names (``test``, ``mini_val``, ``train_detect``, ...) are accepted as is.
    """
    have = set(available)
    if not isinstance(split, str):
        names = list(split)
        unknown = [n for n in names if n not in have]
        if unknown:
            raise SplitError(
                f"scenes {unknown[:5]} are not in version {version!r}: pick names from its "
                f"scene table ({len(have)} scenes, e.g. {sorted(have)[:3]})"
            )
    elif split == "all":
        names = sorted(have)
    elif split == "drn":
        names = [n for n in drn_val_scenes() if n in have]
    else:
        devkit = create_splits_scenes()
        key = split
        if version.endswith("-mini") and split in ("train", "val"):
            key = f"mini_{split}"
        if key not in devkit:
            raise SplitError(
                f"unknown split {split!r}: use one of {list(SPLITS)}, a devkit split "
                f"({sorted(devkit)}) or a list of scene names"
            )
        names = [n for n in devkit[key] if n in have]
    if not names:
        raise SplitError(
            f"split {split!r} selects no scene of version {version!r} ({len(have)} scenes there): "
            "the official train/val/drn splits need v1.0-trainval or v1.0-mini; "
            "for other exports (e.g. simulated scenes) use split='all' or a list of scene names"
        )
    return names


# --- pieces of one sample -------------------------------------------------------------------------------


def pose_matrix(record: dict[str, Any]) -> NDArray[np.float64]:
    """4x4 ``parent_T_child`` of a nuScenes record with ``translation`` and w,x,y,z ``rotation``."""
    return make_rigid(Quaternion(record["rotation"]).rotation_matrix, record["translation"])


def load_cameras(
    nusc: NuScenes, sample: dict[str, Any], image_hw: tuple[int, int] | None = None
) -> tuple[NDArray[np.uint8], NDArray[np.float64], NDArray[np.float64]]:
    """Return (images (6, H, W, 3), pix_T_cam (6, 3, 3), ego_T_cam (6, 4, 4)) of a keyframe.

    Images stay at their stored size unless ``image_hw`` asks for another one (PIL nearest, as the
    official loader). The calibrated intrinsic refers to the ``sample_data`` width/height, so it
    is scaled to the delivered size (a no-op on unmodified nuScenes).
    """
    images, Ks, Es = [], [], []
    for name in CAMERA_NAMES:
        sd = nusc.get("sample_data", sample["data"][name])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        with Image.open(Path(nusc.dataroot) / sd["filename"]) as im:
            img = im.convert("RGB")
            w_ref = int(sd.get("width") or img.width)
            h_ref = int(sd.get("height") or img.height)
            if image_hw is not None and (img.height, img.width) != tuple(image_hw):
                img = img.resize((int(image_hw[1]), int(image_hw[0])), Image.Resampling.NEAREST)
            arr = np.asarray(img, dtype=np.uint8)
        sx, sy = arr.shape[1] / w_ref, arr.shape[0] / h_ref
        K = np.asarray(cs["camera_intrinsic"], dtype=np.float64).copy()
        K[0, 0], K[0, 2] = K[0, 0] * sx, K[0, 2] * sx
        K[1, 1], K[1, 2] = K[1, 1] * sy, K[1, 2] * sy
        images.append(arr)
        Ks.append(K)
        Es.append(pose_matrix(cs))
    shapes = {a.shape for a in images}
    if len(shapes) != 1:
        raise NuScenesDataError(
            f"sample {sample['token']}: the six camera images differ in size ({sorted(shapes)}): "
            "pass image_hw=(H, W) to resize them to one size"
        )
    return np.stack(images), np.stack(Ks), np.stack(Es)


def load_radar(
    nusc: NuScenes,
    sample: dict[str, Any],
    n_sweeps: int = RADAR_SWEEPS,
    min_distance_m: float = RADAR_MIN_DISTANCE_M,
) -> tuple[RadarPoints, NDArray[np.float64]]:
    """Return (accumulated returns, ego_T_radar (5, 4, 4) of the keyframe sweeps), official recipe.

    Sweep k of each radar is the k-th ``prev`` of its keyframe sample_data; the chain ends early
    where ``prev`` is empty, exactly like the official ``get_radar_data``.
    """
    ref_sd = nusc.get("sample_data", sample["data"]["RADAR_FRONT"])
    ref_time_s = 1e-6 * ref_sd["timestamp"]
    egoref_T_world = invert_rigid(pose_matrix(nusc.get("ego_pose", ref_sd["ego_pose_token"])))
    ego_T_radar = np.zeros((len(RADAR_NAMES), 4, 4))
    blocks, sensors, sweeps = [], [], []
    for channel in OFFICIAL_RADAR_ORDER:
        r = RADAR_NAMES.index(channel)
        sd = nusc.get("sample_data", sample["data"][channel])
        ego_T_radar[r] = pose_matrix(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
        for k in range(n_sweeps):
            pc = RadarPointCloud.from_file(
                str(Path(nusc.dataroot) / sd["filename"]),
                invalid_states=_ALL_INVALID_STATES,
                dynprop_states=_ALL_DYNPROP_STATES,
                ambig_states=_ALL_AMBIG_STATES,
            )
            pc.remove_close(min_distance_m)
            world_T_ego = pose_matrix(nusc.get("ego_pose", sd["ego_pose_token"]))
            ego_T_sensor = pose_matrix(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
            pc.transform(egoref_T_world @ world_T_ego @ ego_T_sensor)
            lag_s = ref_time_s - 1e-6 * sd["timestamp"]
            n = pc.nbr_points()
            blocks.append(np.concatenate([pc.points, np.full((1, n), lag_s)], axis=0).T)
            sensors.append(np.full(n, r, np.int8))
            sweeps.append(np.full(n, k, np.int8))
            if sd["prev"] == "":
                break
            sd = nusc.get("sample_data", sd["prev"])
    if not blocks:
        return RadarPoints.empty(), ego_T_radar
    pts = np.concatenate(blocks).astype(np.float32).reshape(-1, len(RADAR_FIELDS))
    return RadarPoints(pts, np.concatenate(sensors), np.concatenate(sweeps)), ego_T_radar


def vehicle_masks(
    nusc: NuScenes,
    sample: dict[str, Any],
    ref_T_world: NDArray[np.float64],
    grid: BEVGrid = DEFAULT_GRID,
    corner_order: CornerOrder = "official",
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """Return (vehicle, valid, visibility) (Z, X) uint8 masks of one keyframe (``get_seg_bev``).

    ``ref_T_world`` maps global coordinates into the reference camera frame (built from the
    LIDAR_TOP keyframe ego pose). ``visibility`` holds the nuScenes level 1..4 per vehicle cell.
    """
    vehicle = np.zeros((grid.Z, grid.X), np.uint8)
    valid = np.ones((grid.Z, grid.X), np.uint8)
    visibility = np.zeros((grid.Z, grid.X), np.uint8)
    mem_T_ref = grid.mem_T_ref()
    polys, invisible = [], []
    for tok in sample["anns"]:
        ann = nusc.get("sample_annotation", tok)
        if "vehicle" not in ann["category_name"]:
            continue
        w, l, h = ann["size"]
        corners_obj = _CORNER_SIGNS * (np.array([l, w, h]) / 2.0)
        world_T_obj = make_rigid(Quaternion(ann["rotation"]).rotation_matrix, ann["translation"])
        ref_T_obj = ref_T_world @ world_T_obj
        corners_ref = corners_obj @ ref_T_obj[:3, :3].T + ref_T_obj[:3, 3]
        mem = corners_ref @ mem_T_ref[:3, :3].T + mem_T_ref[:3, 3]
        if corner_order == "official":
            top = np.argsort(corners_ref[:, 1], kind="stable")[:4][[0, 1, 3, 2]]
        else:
            top = np.array(_TOP_FACE_CYCLIC)
        pts = np.stack([mem[top, 0], mem[top, 2]], axis=1).astype(np.int32)
        level = int(ann["visibility_token"]) if str(ann["visibility_token"]).isdigit() else 4
        cv2.fillPoly(vehicle, [pts], (1,))
        cv2.fillPoly(visibility, [pts], (level,))
        polys.append(pts)
        invisible.append(str(ann["visibility_token"]) == "1")
    for pts, inv in zip(polys, invisible, strict=True):
        if inv:
            cv2.fillPoly(valid, [pts], (0,))
    return vehicle, valid, visibility


def _mask_for_lines_all_parts(lines: Any, mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The devkit's ``mask_for_lines`` for Shapely 2 (multi-part lines are no longer iterable).

    Same drawing as the devkit (truncated vertices, ``cv2.polylines`` 2 px): every LineString part
    is drawn; other parts (points of a line touching the patch edge) are skipped.
    """
    parts = getattr(lines, "geoms", [lines])
    for part in parts:
        if part.geom_type != "LineString" or part.is_empty:
            continue
        coords = np.asarray(list(part.coords), np.int32).reshape((-1, 2))
        cv2.polylines(mask, [coords], False, (1,), 2)
    return mask


def open_map(dataroot: str | os.PathLike[str], location: str) -> NuScenesMap:
    """Load the map expansion of ``location``, made safe for Shapely 2 (see below).

    The devkit's ``mask_for_lines`` iterates a MultiLineString directly, which Shapely 2 refuses;
    this instance gets a drop-in replacement that draws the same pixels (per-instance, the devkit
    class is not touched).
    """
    path = Path(dataroot) / "maps" / "expansion" / f"{location}.json"
    if not path.is_file():
        raise MapExpansionError(
            f"map expansion {str(path)!r} is missing: extract nuScenes-map-expansion-v1.3 into "
            f"{str(Path(dataroot) / 'maps')!r}, or pass load_map=False to get empty map targets"
        )
    nmap = NuScenesMap(dataroot=str(dataroot), map_name=location)
    if int(shapely.__version__.split(".")[0]) >= 2:
        nmap.explorer.mask_for_lines = _mask_for_lines_all_parts  # type: ignore[method-assign]
    return nmap


def map_masks(
    nmap: NuScenesMap, world_T_ref: NDArray[np.float64], grid: BEVGrid = DEFAULT_GRID
) -> NDArray[np.uint8]:
    """(7, Z, X) uint8 map masks of the patch around the reference camera (``fetch_nusc_map2``).

    The patch is centred on the grid centre (the camera for the default grid), rotated by the
    heading of the camera's x axis, so rows grow with camera-forward and columns with camera-right.
    """
    right = world_T_ref[:2, 0] / max(float(np.hypot(*world_T_ref[:2, 0])), 1e-12)
    forward = np.array([-right[1], right[0]])
    lo, hi = grid.min_m, grid.max_m
    x_c, z_c = (lo[0] + hi[0]) / 2.0, (lo[2] + hi[2]) / 2.0
    centre = world_T_ref[:2, 3] + right * x_c + forward * z_c
    angle_deg = float(np.degrees(np.arctan2(world_T_ref[1, 0], world_T_ref[0, 0])))
    patch_box = (float(centre[0]), float(centre[1]), float(hi[2] - lo[2]), float(hi[0] - lo[0]))
    masks = nmap.get_map_mask(patch_box, angle_deg, list(MAP_CLASSES), canvas_size=(grid.Z, grid.X))
    return (np.asarray(masks) > 0).astype(np.uint8)


# --- the dataset ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleInfo:
    """Where one item of the dataset comes from."""

    token: str
    scene_name: str
    index_in_scene: int
    condition: Condition


class NuScenesFrames:
    """A nuScenes version/split as a sequence of (SensorFrame, BEVTarget) pairs (see module doc).

    Args:
        dataroot: folder with ``<version>/``, ``samples/``, ``sweeps/`` and ``maps/``.
        version: e.g. ``v1.0-trainval``, ``v1.0-mini`` or a simulated export's ``v1.0-sim``.
        split: ``train``, ``val``, ``drn``, ``all``, a devkit split name or a list of scene names.
        image_hw: deliver images resized (PIL nearest) to (H, W); None keeps the stored size.
        corner_order: ``official`` (topk-by-camera-y, BEVCar's labels) or ``cyclic``.
        default_condition: condition of scenes the DRN lists do not name.
        load_map: False skips the map expansion (map targets all zero).
        nusc: an already loaded NuScenes of the same dataroot/version (loading trainval is slow).
    """

    def __init__(
        self,
        dataroot: str | os.PathLike[str],
        version: str = "v1.0-trainval",
        split: str | Sequence[str] = "val",
        image_hw: tuple[int, int] | None = None,
        *,
        corner_order: CornerOrder = "official",
        default_condition: Condition = "day",
        load_map: bool = True,
        grid: BEVGrid = DEFAULT_GRID,
        n_sweeps: int = RADAR_SWEEPS,
        nusc: NuScenes | None = None,
        verbose: bool = False,
    ) -> None:
        if image_hw is not None and (len(image_hw) != 2 or min(image_hw) < 1):
            raise NuScenesDataError(
                f"image_hw must be (H, W) with positive sizes, got {image_hw!r}"
            )
        if corner_order not in ("official", "cyclic"):
            raise NuScenesDataError(
                f"corner_order must be 'official' or 'cyclic', got {corner_order!r}"
            )
        if default_condition not in CONDITIONS:
            raise NuScenesDataError(
                f"default_condition must be one of {CONDITIONS}, got {default_condition!r}"
            )
        self.dataroot = check_dataroot(dataroot, version)
        self.version = version
        self.split = split
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.corner_order: CornerOrder = corner_order
        self.grid = grid
        self.n_sweeps = int(n_sweeps)
        self.load_map = load_map
        if nusc is None:
            nusc = NuScenes(version=version, dataroot=str(self.dataroot), verbose=verbose)
        self.nusc = nusc
        scenes = {s["name"]: s for s in nusc.scene}
        names = split_scene_names(version, split, list(scenes))
        self.items: list[SampleInfo] = []
        if isinstance(split, str) and split not in ("drn", "all"):
            self._add_official_sorted(names, scenes, default_condition)
        else:
            for name in names:
                self._add_scene_chain(scenes[name], default_condition)
        if not self.items:
            raise SplitError(
                f"split {split!r} of version {version!r} has scenes {names[:3]}... but no samples: "
                "check the sample table of the version folder"
            )
        self._maps: dict[str, NuScenesMap] = {}

    def _add_official_sorted(
        self, names: list[str], scenes: dict[str, dict[str, Any]], default: Condition
    ) -> None:
        """Official train/val order: samples of the chosen scenes sorted by (scene token, time)."""
        tok2name = {scenes[n]["token"]: n for n in names}
        samples = [s for s in self.nusc.sample if s["scene_token"] in tok2name]
        samples.sort(key=lambda s: (s["scene_token"], s["timestamp"]))
        index: dict[str, int] = {}
        for s in samples:
            name = tok2name[s["scene_token"]]
            k = index.get(name, 0)
            index[name] = k + 1
            self.items.append(SampleInfo(s["token"], name, k, drn_condition(name, default)))

    def _add_scene_chain(self, scene: dict[str, Any], default: Condition) -> None:
        """DRN order within a scene: follow ``next`` from ``first_sample_token``."""
        tok, k = scene["first_sample_token"], 0
        cond = drn_condition(scene["name"], default)
        while tok:
            self.items.append(SampleInfo(tok, scene["name"], k, cond))
            tok = self.nusc.get("sample", tok)["next"]
            k += 1

    def __len__(self) -> int:
        return len(self.items)

    @property
    def sample_tokens(self) -> list[str]:
        """Sample tokens in dataset order."""
        return [it.token for it in self.items]

    def _map_of(self, location: str) -> NuScenesMap:
        if location not in self._maps:
            self._maps[location] = open_map(self.dataroot, location)
        return self._maps[location]

    def frame(self, i: int) -> SensorFrame:
        """The SensorFrame of item ``i`` (no targets)."""
        return self._load(i, with_target=False)[0]

    def __getitem__(self, i: int) -> tuple[SensorFrame, BEVTarget]:
        frame, target = self._load(i, with_target=True)
        assert target is not None
        return frame, target

    def _load(self, i: int, with_target: bool) -> tuple[SensorFrame, BEVTarget | None]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} samples")
        info = self.items[i]
        nusc = self.nusc
        sample = nusc.get("sample", info.token)
        scene = nusc.get("scene", sample["scene_token"])
        log = nusc.get("log", scene["log_token"])
        images, pix_T_cam, ego_T_cam = load_cameras(nusc, sample, self.image_hw)
        radar, ego_T_radar = load_radar(nusc, sample, self.n_sweeps)
        pose_sd = nusc.get(
            "sample_data", sample["data"].get("LIDAR_TOP", sample["data"]["CAM_FRONT"])
        )
        world_T_ego = pose_matrix(nusc.get("ego_pose", pose_sd["ego_pose_token"]))
        frame = SensorFrame(
            images=images,
            pix_T_cam=pix_T_cam,
            ego_T_cam=ego_T_cam,
            radar=radar,
            ego_T_radar=ego_T_radar,
            world_T_ego=world_T_ego,
            timestamp_us=int(sample["timestamp"]),
            frame_id=info.token,
            condition=info.condition,
            meta={
                "source": "nuscenes",
                "version": self.version,
                "scene_name": info.scene_name,
                "scene_token": scene["token"],
                "scene_description": scene.get("description", ""),
                "sample_index_in_scene": info.index_in_scene,
                "location": log["location"],
                "log_file": log.get("logfile", ""),
            },
        )
        if not with_target:
            return frame, None
        world_T_ref = world_T_ego @ ego_T_cam[REF_CAMERA_INDEX]
        ref_T_world = invert_rigid(world_T_ref)
        vehicle, valid, visibility = vehicle_masks(
            nusc, sample, ref_T_world, self.grid, self.corner_order
        )
        if self.load_map:
            maps = map_masks(self._map_of(log["location"]), world_T_ref, self.grid)
        else:
            maps = np.zeros((len(MAP_CLASSES), self.grid.Z, self.grid.X), np.uint8)
        return frame, BEVTarget(vehicle=vehicle, map=maps, valid=valid, visibility=visibility)
