"""PNG grids (corruption x severity) of a camera view and of the radar points in BEV.

Input: a given frame and its history, e.g. the simulator's demo drive, which ``python -m
corruptions gallery`` passes in (this package never imports the simulator: it sits below it), else
the synthetic drive of :mod:`corruptions.demo_frame`. ``--frame PATH`` loads a saved .npz
(corruptions.io); temporal corruptions then have no history and are shown unchanged (labelled).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from bevcontract import CAMERA_NAMES, RADAR_NAMES, SensorFrame, invert_rigid

from .base import Corruption
from .demo_frame import demo_sequence
from .registry import all_corruptions, get_corruption

TILE_W = 320
LABEL_W = 190
HEADER_H = 24
BEV_PX = 240
BEV_RANGE_M = 60.0
#: RGB colours of the five radars in BEV plots.
RADAR_COLOURS = ((230, 60, 60), (60, 200, 60), (70, 110, 240), (230, 200, 40), (200, 70, 220))


#: Gallery frames are 224 x 448 (tiles are 320 px wide; keeps the demo render quick), with 10
#: previous frames (1 s) of history for the temporal corruptions.
GALLERY_HW: tuple[int, int] = (224, 448)
HISTORY_FRAMES = 10


def default_frame_and_history(
    height: int = GALLERY_HW[0], width: int = GALLERY_HW[1]
) -> tuple[SensorFrame, tuple[SensorFrame, ...], str]:
    """(frame, history most recent first, label) of the synthetic drive of corruptions.demo_frame."""
    seq = demo_sequence(HISTORY_FRAMES + 1, height, width)
    return seq[-1], tuple(reversed(seq[:-1])), "corruptions.demo_frame"


def resolve_names(names: Sequence[str]) -> list[Corruption]:
    """The corruptions that ``names`` (e.g. ``--only night,fog``) ask for, through the registry.

    Aliases resolve to their target (``night`` -> ``low_light``), per-sensor variants
    (``camera_crash:CAM_FRONT``) and composites (``night+rain``) to their own record, and a name
    given twice (``night,low_light``) counts once. Registered corruptions come in catalog order,
    the others after them in the order given. An unknown name raises the registry's
    :class:`~corruptions.base.CorruptionError` (a boundary error), which names it and lists the
    valid names.
    """
    wanted: dict[str, Corruption] = {}
    for n in names:
        c = get_corruption(n)
        wanted.setdefault(c.name, c)
    catalog = [c for c in all_corruptions() if c.name in wanted]
    known = {c.name for c in catalog}
    return catalog + [c for name, c in wanted.items() if name not in known]


def _label(img: NDArray[np.uint8], text: str, org: tuple[int, int], scale: float = 0.45) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _camera_tile(frame: SensorFrame, cam: int, overlay_radar: bool) -> NDArray[np.uint8]:
    img = frame.images[cam]
    h, w = img.shape[:2]
    th = round(TILE_W * h / w)
    tile = cv2.resize(img, (TILE_W, th), interpolation=cv2.INTER_AREA)
    if overlay_radar and len(frame.radar):
        # project the (true) radar points with the frame's (possibly perturbed) calibration
        cam_T_ego = invert_rigid(frame.ego_T_cam[cam])
        p = frame.radar.points[:, :3].astype(np.float64) @ cam_T_ego[:3, :3].T + cam_T_ego[:3, 3]
        p = p[p[:, 2] > 0.5]
        uv = p @ frame.pix_T_cam[cam].T
        uv = uv[:, :2] / uv[:, 2:3] * (TILE_W / w)
        for u, v in uv:
            if 0 <= u < TILE_W and 0 <= v < th:
                cv2.circle(tile, (int(u), int(v)), 2, (255, 0, 255), -1)
    return np.ascontiguousarray(tile)


def bev_image(
    frame: SensorFrame, size_px: int = BEV_PX, range_m: float = BEV_RANGE_M
) -> NDArray[np.uint8]:
    """(size, size, 3) top view of the radar points (ego x up, y left), coloured by radar."""
    img = np.full((size_px, size_px, 3), 24, np.uint8)
    s = size_px / (2 * range_m)
    c = size_px / 2
    for r in (25.0, 50.0):
        cv2.circle(img, (int(c), int(c)), int(r * s), (70, 70, 70), 1, cv2.LINE_AA)
    cv2.rectangle(
        img,
        (int(c - 1 * s), int(c - 2.5 * s)),
        (int(c + 1 * s), int(c + 2.5 * s)),
        (200, 200, 200),
        -1,
    )
    pts = frame.radar.points
    if len(pts):
        col = (c - pts[:, 1] * s).astype(int)
        row = (c - pts[:, 0] * s).astype(int)
        ok = (col >= 0) & (col < size_px) & (row >= 0) & (row < size_px)
        for r_, c_, sid in zip(row[ok], col[ok], frame.radar.sensor[ok]):
            cv2.circle(img, (int(c_), int(r_)), 1, RADAR_COLOURS[int(sid)], -1)
    _label(img, f"{len(pts)} pts", (4, size_px - 6), 0.4)
    return img


def _grid(
    rows: list[tuple[str, list[NDArray[np.uint8]]]], header: Sequence[str], title: str
) -> NDArray[np.uint8]:
    th, tw = rows[0][1][0].shape[:2]
    out = np.full((HEADER_H * 2 + th * len(rows), LABEL_W + tw * len(header), 3), 40, np.uint8)
    _label(out, title, (6, 17), 0.5)
    for j, h in enumerate(header):
        _label(out, h, (LABEL_W + j * tw + 6, HEADER_H * 2 - 6))
    for i, (name, tiles) in enumerate(rows):
        y = HEADER_H * 2 + i * th
        _label(out, name, (6, y + th // 2), 0.45)
        for j, t in enumerate(tiles):
            out[y : y + th, LABEL_W + j * tw : LABEL_W + (j + 1) * tw] = t
    return out


def _camera_renderer(cam: int, name: str) -> Callable[[SensorFrame], NDArray[np.uint8]]:
    """Tile renderer for one camera; the extrinsic row overlays the projected radar points."""
    overlay = name == "camera_extrinsic"
    return lambda f: _camera_tile(f, cam, overlay)


def _row(
    c: Corruption,
    frame: SensorFrame,
    history: tuple[SensorFrame, ...],
    render: Callable[[SensorFrame], NDArray[np.uint8]],
    seed: int,
) -> list[NDArray[np.uint8]]:
    tiles = [render(frame)]
    for s in (1, 2, 3, 4, 5):
        if s in c.severities:
            out = c(frame, s, seed=seed, history=history)
            tile = render(out).copy()
            log = out.meta.get("corruptions", [{}])[-1]
            if "fallback" in log:
                _label(tile, log["fallback"], (4, 16), 0.4)
        else:
            tile = np.zeros_like(tiles[0])
        tiles.append(tile)
    return tiles


def write_gallery(
    out_dir: str | Path,
    frame: SensorFrame | None = None,
    history: Sequence[SensorFrame] = (),
    camera: str = "CAM_FRONT",
    seed: int = 0,
    names: Sequence[str] | None = None,
    label: str = "given frame",
) -> list[Path]:
    """Write the gallery PNGs to ``out_dir``; returns the files written.

    Files: camera_photometric.png, camera_failures.png, combined.png (camera view; the
    camera_extrinsic row overlays the radar points projected with the corrupted calibration),
    radar_bev.png, and six_cameras_s3.png (all six views at severity 3 for the weather /
    exposure corruptions, to check that the frame-level conditions match across cameras).
    ``names`` limits the rows to those corruptions (resolved by :func:`resolve_names`: aliases,
    per-sensor variants, composites); a grid none of them belongs to is not written.
    """
    out_dir = Path(out_dir)
    # resolved (aliases, variants, composites) and checked before the folder is created
    cs = all_corruptions() if names is None else resolve_names(names)
    out_dir.mkdir(parents=True, exist_ok=True)
    if frame is None:
        frame, history, label = default_frame_and_history()
    history = tuple(history)
    cam = CAMERA_NAMES.index(camera)
    header = ["clean", "s1", "s2", "s3", "s4", "s5"]
    written: list[Path] = []

    sub = f"{camera}, frame {frame.frame_id} ({label}), seed {seed}"
    groups = (
        ("camera_photometric", [c for c in cs if c.group == "camera"]),
        ("camera_failures", [c for c in cs if c.group == "camera_failure"]),
        ("combined", [c for c in cs if c.group == "combined"]),
    )
    for fname, members in groups:
        if not members:
            continue
        rows = []
        for c in members:
            view = cam
            if c.name == "frozen_frame":  # show the stuck camera, whichever it is
                log = c(frame, 1, seed=seed, history=history).meta["corruptions"][-1]
                view = CAMERA_NAMES.index(log["cameras"][0])
            label = (
                c.name if view == cam else f"{c.name} ({CAMERA_NAMES[view].replace('CAM_', '')})"
            )
            rows.append((label, _row(c, frame, history, _camera_renderer(view, c.name), seed)))
        path = out_dir / f"{fname}.png"
        cv2.imwrite(
            str(path), cv2.cvtColor(_grid(rows, header, f"{fname}: {sub}"), cv2.COLOR_RGB2BGR)
        )
        written.append(path)
    radar_cs = [
        c
        for c in cs
        if c.group == "radar" or c.name in ("side_failure", "snow_multimodal", "rain_multimodal")
    ]
    if radar_cs:
        rows = [(c.name, _row(c, frame, history, bev_image, seed)) for c in radar_cs]
        legend = ", ".join(f"{n}" for n in RADAR_NAMES)
        path = out_dir / "radar_bev.png"
        grid = _grid(
            rows,
            header,
            f"radar BEV (+-{BEV_RANGE_M:.0f} m, x up): {frame.frame_id}; colours {legend}",
        )
        cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
        written.append(path)
    weather = [c for c in cs if c.group in ("camera", "combined") and c.name != "side_failure"]
    if weather:
        rows = []
        for c in weather:
            out = c(frame, 3, seed=seed, history=history)
            rows.append((c.name, [_camera_tile(out, i, False) for i in range(len(CAMERA_NAMES))]))
        path = out_dir / "six_cameras_s3.png"
        grid = _grid(
            rows,
            [n.replace("CAM_", "") for n in CAMERA_NAMES],
            f"all cameras at severity 3: {frame.frame_id}",
        )
        cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
        written.append(path)
    return written
