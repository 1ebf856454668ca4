"""Synthetic datasets on disk: writer, reader and ``python -m sim.tools.dataset``.

Why: training and evaluating the network needs frames that are rendered once and read many
times, in a format that is plain numpy (no pickle) and versioned.

Format (``FORMAT_NAME`` version ``FORMAT_VERSION``)
-------------------------------------------------
::

    OUT/index.json           {"format", "version", "image_codec", "image_hw", "camera_names",
                              "radar_fields", "n_frames", "frames": [{"file", "frame_id",
                              "scenario", "seed", "step", "sim_time_s", "condition"}, ...], "args"}
    OUT/frames/000000.npz    one np.savez_compressed archive per frame (np.load(allow_pickle=False))

Keys of a frame archive:

* ``image_0`` .. ``image_5``: 1-D uint8, the encoded PNG/JPEG of each camera (RGB content,
  CAMERA_NAMES order), or ``images`` (6, H, W, 3) uint8 when ``image_codec == "raw"``;
* ``pix_T_cam`` (6, 3, 3), ``ego_T_cam`` (6, 4, 4), ``ego_T_radar`` (5, 4, 4), ``world_T_ego`` (4, 4)
  float64;
* ``radar_points`` (N, 19) float32 in RADAR_FIELDS order, ``radar_sensor`` (N,) int8,
  ``radar_sweep`` (N,) int8 (see bevcontract.RadarPoints for frames and units);
* ``timestamp_us`` int64, ``frame_id``, ``condition``, ``meta_json`` (0-d unicode strings);
* ``target_vehicle`` (200, 200), ``target_map`` (7, 200, 200), ``target_valid`` (200, 200) uint8 and,
  when the producer knows it, ``target_visibility`` (200, 200) uint8.

Usage::

    python -m sim.tools.dataset --scenarios urban_grid,highway --frames 50 --seed 0 --out /data/sim_v1
    python -m sim.tools.dataset --demo --frames 4 --out /tmp/demo_ds
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Self

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    CAMERA_NAMES,
    RADAR_FIELDS,
    BEVTarget,
    SensorFrame,
    frame_fields,
    frame_from_fields,
    json_default,
)
from bevcontract.errors import FileFormatError, UsageError, check_out_folder, out_path, run_cli
from scenarios import Scenario
from sim.frame_source import checked_scenario
from sim.sensors.camera import RigJitter
from sim.sensors.demo import advance_world, demo_world
from sim.sensors.gt import rasterize_target
from sim.sensors.rig import IMAGE_SIZES, SensorRig, SensorRigConfig
from sim.world.state import WorldState
from sim.world.sumo import SumoWorld

FORMAT_NAME: str = "bevcar-sim-frames"
FORMAT_VERSION: int = 1
IMAGE_CODECS: tuple[str, ...] = ("png", "jpg", "raw")
PROG = "python -m sim.tools.dataset"


class DatasetFormatError(FileFormatError):
    """A dataset folder or frame file does not follow the format; the message says what to do."""


# --- one frame ------------------------------------------------------------------------------------


def _encode_image(rgb: NDArray[np.uint8], codec: str, jpeg_quality: int) -> NDArray[np.uint8]:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if codec == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {rgb.shape} image as {codec}")
    return buf.reshape(-1)


def frame_arrays(
    frame: SensorFrame, target: BEVTarget, image_codec: str = "png", jpeg_quality: int = 95
) -> dict[str, NDArray[Any]]:
    """The archive content of one frame (see the module docstring)."""
    if image_codec not in IMAGE_CODECS:
        raise ValueError(f"image_codec must be one of {IMAGE_CODECS}, got {image_codec!r}")
    out: dict[str, NDArray[Any]] = {}
    if image_codec == "raw":
        out["images"] = np.ascontiguousarray(frame.images, np.uint8)
    else:
        for i in range(frame.images.shape[0]):
            out[f"image_{i}"] = _encode_image(frame.images[i], image_codec, jpeg_quality)
    out.update(frame_fields(frame))
    out.update(
        target_vehicle=np.asarray(target.vehicle, np.uint8),
        target_map=np.asarray(target.map, np.uint8),
        target_valid=np.asarray(target.valid, np.uint8),
    )
    if target.visibility is not None:
        out["target_visibility"] = np.asarray(target.visibility, np.uint8)
    return out


def write_frame(
    path: Path,
    frame: SensorFrame,
    target: BEVTarget,
    image_codec: str = "png",
    jpeg_quality: int = 95,
) -> None:
    """Write one frame archive (``.npz``)."""
    np.savez_compressed(path, **frame_arrays(frame, target, image_codec, jpeg_quality))


def read_frame(path: Path | str) -> tuple[SensorFrame, BEVTarget]:
    """Read one frame archive back into contract objects."""
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DatasetFormatError(
            f"{path} is not a readable frame archive ({e}); re-create it with sim.tools.dataset"
        ) from e
    with z:
        if "images" in z.files:
            images = np.asarray(z["images"], np.uint8)
        else:
            keys = sorted(
                (k for k in z.files if k.startswith("image_")), key=lambda k: int(k.split("_")[1])
            )
            if len(keys) != len(CAMERA_NAMES):
                raise DatasetFormatError(
                    f"{path}: expected {len(CAMERA_NAMES)} images, found {len(keys)}"
                )
            decoded = []
            for k in keys:
                bgr = cv2.imdecode(z[k], cv2.IMREAD_COLOR)
                if bgr is None:
                    raise DatasetFormatError(f"{path}: {k} is not a decodable PNG/JPEG")
                decoded.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            images = np.stack(decoded)
        frame = frame_from_fields(z, images)
        target = BEVTarget(
            vehicle=z["target_vehicle"],
            map=z["target_map"],
            valid=z["target_valid"],
            visibility=z["target_visibility"] if "target_visibility" in z.files else None,
        )
    return frame, target


# --- a dataset folder -----------------------------------------------------------------------------


class DatasetWriter:
    """Appends frames to ``out/frames`` and writes ``out/index.json`` on :meth:`close`."""

    def __init__(
        self,
        out: Path | str,
        image_codec: str = "png",
        jpeg_quality: int = 95,
        overwrite: bool = False,
        args: dict[str, Any] | None = None,
    ) -> None:
        if image_codec not in IMAGE_CODECS:
            raise ValueError(f"image_codec must be one of {IMAGE_CODECS}, got {image_codec!r}")
        self.out = Path(out)
        if (self.out / "index.json").exists() and not overwrite:
            raise FileExistsError(
                f"{self.out} already holds a dataset (index.json); pick a new --out or pass --overwrite"
            )
        (self.out / "frames").mkdir(parents=True, exist_ok=True)
        self.image_codec = image_codec
        self.jpeg_quality = jpeg_quality
        self.args = args or {}
        self.entries: list[dict[str, Any]] = []
        self.image_hw: tuple[int, int] | None = None

    def add(self, frame: SensorFrame, target: BEVTarget, **info: Any) -> Path:
        """Write one frame; ``info`` (scenario, seed, step, ...) goes into its index entry."""
        frame.validate()
        target.validate()
        if self.image_hw is None:
            self.image_hw = frame.image_hw
        elif frame.image_hw != self.image_hw:
            raise ValueError(
                f"all frames of a dataset need one image size; got {frame.image_hw} after {self.image_hw}"
            )
        rel = f"frames/{len(self.entries):06d}.npz"
        write_frame(self.out / rel, frame, target, self.image_codec, self.jpeg_quality)
        entry = {
            "file": rel,
            "frame_id": frame.frame_id,
            "condition": frame.condition,
            "sim_time_s": frame.meta.get("sim_time_s"),
        }
        entry.update(info)
        self.entries.append(entry)
        return self.out / rel

    def close(self) -> Path:
        """Write the index (atomically) and return its path."""
        index = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "image_codec": self.image_codec,
            "image_hw": list(self.image_hw) if self.image_hw else None,
            "camera_names": list(CAMERA_NAMES),
            "radar_fields": list(RADAR_FIELDS),
            "n_frames": len(self.entries),
            "frames": self.entries,
            "args": self.args,
        }
        tmp = self.out / "index.json.tmp"
        tmp.write_text(json.dumps(index, indent=1, default=json_default))
        tmp.replace(self.out / "index.json")
        return self.out / "index.json"

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FrameDataset:
    """Read a folder written by :class:`DatasetWriter`: ``len(ds)``, ``ds[i] -> (SensorFrame, BEVTarget)``."""

    def __init__(self, path: Path | str) -> None:
        self.root = Path(path)
        index_path = self.root / "index.json"
        if not index_path.is_file():
            raise DatasetFormatError(
                f"{self.root} has no index.json; create a dataset with `python -m sim.tools.dataset`"
            )
        index = json.loads(index_path.read_text())
        if index.get("format") != FORMAT_NAME:
            raise DatasetFormatError(
                f"{index_path}: format {index.get('format')!r} is not {FORMAT_NAME!r}"
            )
        if index.get("version") != FORMAT_VERSION:
            raise DatasetFormatError(
                f"{index_path}: format version {index.get('version')} is not supported (this reader reads "
                f"version {FORMAT_VERSION}); regenerate the dataset with this version of sim.tools.dataset"
            )
        self.index = index
        self.entries: list[dict[str, Any]] = list(index["frames"])

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> tuple[SensorFrame, BEVTarget]:
        n = len(self.entries)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for a dataset of {n} frames")
        return read_frame(self.root / self.entries[i]["file"])

    def __iter__(self) -> Iterator[tuple[SensorFrame, BEVTarget]]:
        for i in range(len(self)):
            yield self[i]

    def info(self, i: int) -> dict[str, Any]:
        """The index entry of frame ``i`` (scenario, seed, step, frame_id, ...)."""
        return dict(self.entries[i])


# --- CLI ------------------------------------------------------------------------------------------


def _parse_scenarios(text: str) -> list[tuple[str, Scenario]]:
    """``--scenarios A,B``: each name, YAML or .net.xml loaded and checked (before any write)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise UsageError(
            "--scenarios is empty; give comma-separated names, e.g. --scenarios urban_grid,highway"
        )
    return [(n, checked_scenario(n)) for n in names]


def _run(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Render synthetic frames + BEV targets to disk.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--scenarios", default="", help="comma-separated scenario names or YAML paths")
    ap.add_argument(
        "--demo", action="store_true", help="use the hand-built demo world (no SUMO)"
    )
    ap.add_argument("--frames", type=int, required=True, help="frames to write per scenario")
    ap.add_argument(
        "--seed", type=int, default=0, help="base seed: SUMO reset, rig jitter, radar noise"
    )
    ap.add_argument("--out", type=out_path, required=True, help="output folder (index.json + frames/)")
    ap.add_argument("--stride", type=int, default=5, help="simulation steps between written frames")
    ap.add_argument(
        "--warmup", type=int, default=10, help="simulation steps before the first frame"
    )
    ap.add_argument(
        "--size", default="network", choices=sorted(IMAGE_SIZES), help="rendered image size"
    )
    ap.add_argument(
        "--image-codec", default="png", choices=IMAGE_CODECS, help="how images are stored"
    )
    ap.add_argument(
        "--jpeg-quality", type=int, default=95, help="JPEG quality when --image-codec jpg"
    )
    ap.add_argument("--jitter", action="store_true", help="per-episode calibration jitter (seeded)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    args = ap.parse_args(argv)
    # every check before anything is written to --out
    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if args.stride < 1:
        raise UsageError(f"--stride must be >= 1, got {args.stride}")
    if args.warmup < 0:
        raise UsageError(f"--warmup must be >= 0, got {args.warmup}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    if not 1 <= args.jpeg_quality <= 100:
        raise UsageError(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    if args.demo and args.scenarios:
        raise UsageError("give --scenarios or --demo, not both")
    if not args.demo and not args.scenarios:
        raise UsageError("give --scenarios A,B (or --demo for the hand-built world)")
    check_out_folder(args.out)
    if (args.out / "index.json").exists() and not args.overwrite:
        raise UsageError(
            f"{args.out} already holds a dataset (index.json); pick a new --out or pass --overwrite"
        )
    jobs: list[tuple[str, Scenario | None]] = (
        [("demo", None)] if args.demo else list(_parse_scenarios(args.scenarios))
    )
    cfg = SensorRigConfig.named(args.size, jitter=RigJitter() if args.jitter else None)
    writer = DatasetWriter(
        args.out,
        args.image_codec,
        args.jpeg_quality,
        args.overwrite,
        args={k: str(v) for k, v in vars(args).items()},
    )
    rig = SensorRig(cfg, episode_seed=args.seed)
    with writer:
        for j, (name, scn) in enumerate(jobs):
            episode_seed = args.seed + j
            rig.new_episode(episode_seed)
            if scn is None:
                worlds: Iterator[WorldState] = (
                    advance_world(demo_world(), 0.5 * k) for k in range(args.frames)
                )
                sim = None
            else:
                sim = SumoWorld(scn)
                worlds = _sumo_worlds(sim, episode_seed, args.frames, args.stride, args.warmup)
            try:
                for k, world in enumerate(worlds):
                    frame = rig.render(
                        world,
                        f"{Path(name).stem}-s{episode_seed}-{k:05d}",
                        np.random.default_rng([args.seed, j, k]),
                        meta={"scenario": name},
                    )
                    target = rasterize_target(world, frame.ego_T_ref())
                    step = k if args.demo else args.warmup + k * args.stride
                    writer.add(frame, target, scenario=name, seed=episode_seed, step=step)
                    print(f"{name}: frame {k + 1}/{args.frames}", flush=True)
            finally:
                if sim is not None:
                    sim.close()
    print(f"wrote {len(writer.entries)} frames to {args.out}")
    return 0


def _sumo_worlds(sim: SumoWorld, seed: int, n: int, stride: int, warmup: int) -> Iterator[WorldState]:
    """Every ``stride``-th world state after ``warmup`` steps, ``n`` of them."""
    world = sim.reset(seed)
    for _ in range(warmup):
        world = sim.step()
    for k in range(n):
        if k > 0:
            for _ in range(stride):
                if getattr(sim, "done", False):
                    print(f"episode ended early: {k} of {n} frames", flush=True)
                    return
                world = sim.step()
        yield world


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim.tools.dataset``; bad input prints one line and exits 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    sys.exit(main())
