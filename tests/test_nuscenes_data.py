"""nuScenes export of simulated scenes and the nuScenes loader, checked against the simulator.

A short simulated scene (SUMO's urban_grid) is written
with ``sim.tools.export_nuscenes`` and read back through ``bevcar.data.nuscenes``; frames and targets
must equal what the simulator gives directly (images up to JPEG loss, geometry to float
tolerance, vehicle masks exactly, map masks up to 1-px edge rasterisation, see
``test_map_masks_match_up_to_edge_pixels``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.splits import create_splits_scenes
import torch
from shapely.geometry import LineString, MultiLineString

from bevcar import robustness
from bevcontract import (
    RADAR_FIELD_INDEX,
    RADAR_NAMES,
    RADAR_SWEEPS,
    RadarPoints,
    invert_rigid,
    transform_points,
)
from bevcar.data.nuscenes import (
    DatarootError,
    NuScenesDataError,
    NuScenesFrames,
    SplitError,
    VersionError,
    _mask_for_lines_all_parts,
    drn_condition,
    drn_val_scenes,
    load_drn_split,
    split_scene_names,
)
from bevcar.data.pipeline import collate, collate_targets
from bevcar.network.config import get_config
from bevcar.network.losses import FOCAL_ALPHA, POS_WEIGHT, bevcar_loss
from bevcar.network.model import BEVCar
from bevcar.predictor import batch_to_tensors
from bevcar.provenance import load_with_provenance
from bevcar.train import main as train_main
from bevcar.training import seed_everything
from metrics.iou import IoUAccumulator
from sim.tools.export_nuscenes import (
    TIMESTAMP_BASE_US,
    ExportError,
    export_scene,
    main,
    simulate_scene,
    write_radar_pcd,
)
from sim.sensors.gt import rasterize_target

N_FRAMES = 3


def _simulated_steps() -> tuple[list[tuple[Any, Any]], str]:
    """(steps, scenario name) of SUMO's urban_grid."""
    return simulate_scene("urban_grid", N_FRAMES, 0, size="tiny"), "urban_grid"


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Simulate, export, load (official and cyclic corner order) and rasterise the sim targets."""
    steps, scenario = _simulated_steps()
    root = tmp_path_factory.mktemp("sim_nusc")
    summary = export_scene(steps, root, scenario_name=scenario, seed=0)
    ds = NuScenesFrames(root, "v1.0-sim", "all")
    ds_cyclic = NuScenesFrames(root, "v1.0-sim", "all", corner_order="cyclic", nusc=ds.nusc)
    sim_targets = [rasterize_target(w, f.ego_T_ref()) for w, f in steps]
    sim_official = [
        rasterize_target(w, f.ego_T_ref(), official_corner_order=True) for w, f in steps
    ]
    return {
        "root": root,
        "steps": steps,
        "summary": summary,
        "loaded": [ds[i] for i in range(len(ds))],
        "cyclic": [ds_cyclic[i][1] for i in range(len(ds_cyclic))],
        "sim_targets": sim_targets,
        "sim_official": sim_official,
        "ds": ds,
    }


# --- round trip against the simulator -------------------------------------------------------------------


def test_frames_match_simulator(exported: dict[str, Any]) -> None:
    steps, loaded = exported["steps"], exported["loaded"]
    assert len(loaded) == len(steps) == N_FRAMES
    for (_, sim), (frame, target) in zip(steps, loaded, strict=True):
        frame.validate()
        target.validate()
        assert frame.images.shape == sim.images.shape
        err = np.abs(frame.images.astype(np.int16) - sim.images.astype(np.int16))
        assert err.mean() < 2.0 and err.max() < 60  # JPEG q95, 4:4:4
        np.testing.assert_allclose(frame.pix_T_cam, sim.pix_T_cam, atol=1e-9)
        np.testing.assert_allclose(frame.ego_T_cam, sim.ego_T_cam, atol=1e-9)
        np.testing.assert_allclose(frame.ego_T_radar, sim.ego_T_radar, atol=1e-9)
        np.testing.assert_allclose(frame.world_T_ego, sim.world_T_ego, atol=1e-9)
        assert frame.timestamp_us - TIMESTAMP_BASE_US == sim.timestamp_us
        assert frame.condition == "day"  # simulated scenes are not in the DRN lists
        assert frame.meta["location"] == exported["summary"].location
        assert frame.meta["scene_name"] == exported["summary"].scene_name
    assert [f.frame_id for f, _ in loaded] == list(exported["summary"].sample_tokens)


def _sorted(rp: RadarPoints) -> NDArray[np.float64]:
    """(N, 21) points + sensor + sweep, in (sensor, sweep, cluster id) order (unique per sweep)."""
    order = np.lexsort((rp.field("id"), rp.sweep, rp.sensor))
    return np.concatenate(
        [rp.points[order], rp.sensor[order, None], rp.sweep[order, None]], axis=1
    ).astype(np.float64)


def test_radar_matches_simulator(exported: dict[str, Any]) -> None:
    for (_, sim), (frame, _) in zip(exported["steps"], exported["loaded"], strict=True):
        assert len(frame.radar) == len(sim.radar) > 0
        a, b = _sorted(frame.radar), _sorted(sim.radar)
        xyz = slice(0, 3)
        # xyz went through float32 sensor-frame coordinates, the time lag through µs timestamps
        np.testing.assert_allclose(a[:, xyz], b[:, xyz], atol=1e-4)
        t = RADAR_FIELD_INDEX["time"]
        np.testing.assert_allclose(a[:, t], b[:, t], atol=2e-6)
        rest = [i for i in range(a.shape[1]) if i not in (0, 1, 2, t)]
        # velocities stay in the radar frame, so they survive unchanged
        np.testing.assert_allclose(a[:, rest], b[:, rest], atol=1e-6)
        assert set(np.unique(frame.radar.sweep)) <= set(range(RADAR_SWEEPS))


def test_vehicle_masks_match_simulator(exported: dict[str, Any]) -> None:
    """Same boxes, same truncation: the masks agree pixel for pixel in both corner orders."""
    for k, (_, target) in enumerate(exported["loaded"]):
        sim, sim_off, cyc = (
            exported["sim_targets"][k],
            exported["sim_official"][k],
            exported["cyclic"][k],
        )
        assert sim.vehicle.sum() > 0
        np.testing.assert_array_equal(cyc.vehicle, sim.vehicle)
        np.testing.assert_array_equal(cyc.valid, sim.valid)
        np.testing.assert_array_equal(cyc.visibility, sim.visibility)
        np.testing.assert_array_equal(target.vehicle, sim_off.vehicle)
        np.testing.assert_array_equal(target.valid, sim_off.valid)


def test_map_masks_match_up_to_edge_pixels(exported: dict[str, Any]) -> None:
    """The devkit clips every polygon / line to the patch before rounding (polygons) or truncating
    (lines) its vertices; sim.sensors.gt rounds the original vertices and lets cv2 clip. Long edges that
    leave the patch therefore land up to 1 px apart: every differing pixel must lie on an edge of
    both masks, and the interiors must agree."""
    ring = np.ones((3, 3), np.uint8)
    for k, (_, target) in enumerate(exported["loaded"]):
        sim = exported["sim_targets"][k]
        assert sim.map[0].sum() > 0
        for c in range(sim.map.shape[0]):
            a, b = target.map[c], sim.map[c]
            diff = a != b
            for m in (a, b):
                edge = (cv2.dilate(m, ring) > 0) & ~(cv2.erode(m, ring) > 0)
                assert not np.any(diff & ~edge), f"class {c}: a difference away from the edges"
        if sim.map[0].sum():
            assert (target.map[0] != sim.map[0]).sum() < 0.05 * sim.map[0].sum()


# --- the export in nuScenes terms ------------------------------------------------------------------------


def test_export_is_nuscenes_shaped(exported: dict[str, Any]) -> None:
    """Radar prev chains of 4 sweeps with the sim's lags; chains ordered in time; a readable map."""
    nusc = exported["ds"].nusc
    for sample in nusc.sample:
        for name in RADAR_NAMES:
            sd = nusc.get("sample_data", sample["data"][name])
            n = 0
            while sd["prev"] and n < RADAR_SWEEPS - 1:
                prev = nusc.get("sample_data", sd["prev"])
                assert prev["timestamp"] < sd["timestamp"]
                assert prev["next"] == sd["token"]
                sd, n = prev, n + 1
            assert n == RADAR_SWEEPS - 1
    assert len(nusc.sample_annotation) == exported["summary"].n_annotations > 0
    assert {a["visibility_token"] for a in nusc.sample_annotation} <= {"1", "2", "3", "4"}


def test_devkit_multisweep_agrees(exported: dict[str, Any]) -> None:
    """The devkit's own sweep accumulation (RADAR_FRONT, 5 sweeps) finds the same points."""
    nusc = exported["ds"].nusc
    frame = exported["loaded"][-1][0]
    sample = nusc.get("sample", frame.frame_id)
    RadarPointCloud.disable_filters()
    try:
        pc, times = RadarPointCloud.from_file_multisweep(
            nusc, sample, "RADAR_FRONT", "RADAR_FRONT", nsweeps=RADAR_SWEEPS, min_distance=2.2
        )
    finally:
        RadarPointCloud.default_filters()
    mine = frame.radar.select(frame.radar.sensor == RADAR_NAMES.index("RADAR_FRONT"))
    xyz = transform_points(invert_rigid(frame.ego_T_radar[0]), mine.points[:, :3])
    theirs = np.concatenate([pc.points[:3].T, times.T], axis=1)
    ours = np.concatenate([xyz, mine.field("time")[:, None]], axis=1)
    assert len(theirs) == len(ours) > 0
    np.testing.assert_allclose(_rows_sorted(theirs), _rows_sorted(ours), atol=1e-4)


def _rows_sorted(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows in lexicographic order of their (rounded) values, for order-free comparison."""
    return a[np.lexsort(np.round(a.T[::-1], 3))]


def test_pcd_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    pts = np.zeros((7, 18))
    pts[:, :2] = rng.normal(0, 30, (7, 2))
    pts[:, 3:5] = rng.integers(0, 8, (7, 2))
    pts[:, 5:10] = rng.normal(0, 5, (7, 5))
    pts[:, 10:] = rng.integers(0, 18, (7, 8))
    pts[:, 11] = rng.integers(0, 5, 7)  # ambig_state codes are 0..4
    write_radar_pcd(tmp_path / "a.pcd", pts)
    pc = RadarPointCloud.from_file(
        str(tmp_path / "a.pcd"),
        invalid_states=list(range(18)),
        dynprop_states=list(range(8)),
        ambig_states=list(range(5)),
    )
    np.testing.assert_allclose(pc.points.T, pts, atol=1e-5)
    write_radar_pcd(tmp_path / "empty.pcd", np.zeros((0, 18)))
    assert RadarPointCloud.from_file(str(tmp_path / "empty.pcd")).nbr_points() == 0


def test_image_hw_resizes_and_scales_intrinsics(exported: dict[str, Any]) -> None:
    ds = NuScenesFrames(
        exported["root"], "v1.0-sim", "all", image_hw=(56, 112), nusc=exported["ds"].nusc
    )
    frame = ds.frame(0)
    full = exported["loaded"][0][0]
    assert frame.image_hw == (56, 112)
    sx, sy = 112 / full.image_hw[1], 56 / full.image_hw[0]
    np.testing.assert_allclose(frame.pix_T_cam[:, 0, [0, 2]], full.pix_T_cam[:, 0, [0, 2]] * sx)
    np.testing.assert_allclose(frame.pix_T_cam[:, 1, [1, 2]], full.pix_T_cam[:, 1, [1, 2]] * sy)


def test_cli_writes_a_loadable_dataset(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    args = ["--scenario", "highway", "--frames", "1", "--out", str(out), "--size", "tiny"]
    assert main(args) == 0
    assert main(args) == 2  # refuses to overwrite without --overwrite
    assert main([*args, "--overwrite", "--seed", "1"]) == 0
    frame, target = NuScenesFrames(out, "v1.0-sim", "all")[0]
    assert frame.meta["log_file"] == "sim-highway-seed1"
    assert target.map[0].sum() > 0


def test_export_rejects_bad_arguments(tmp_path: Path, exported: dict[str, Any]) -> None:
    with pytest.raises(ExportError, match="at least one"):
        export_scene([], tmp_path, scenario_name="x")
    with pytest.raises(ExportError, match="not a nuScenes map name"):
        export_scene(exported["steps"][:1], tmp_path, scenario_name="x", location="mars")
    with pytest.raises(ExportError, match="exists"):
        export_scene(exported["steps"][:1], exported["root"], scenario_name="x")


# --- errors and splits -----------------------------------------------------------------------------------


def test_bad_dataroot_version_and_split(tmp_path: Path, exported: dict[str, Any]) -> None:
    with pytest.raises(DatarootError, match="does not exist") as e:
        NuScenesFrames(tmp_path / "nope", "v1.0-mini", "val")
    assert isinstance(e.value, ValueError)
    with pytest.raises(VersionError, match=r"v1\.0-sim"):  # names the version folders it found
        NuScenesFrames(exported["root"], "v1.0-trainval", "val")
    (tmp_path / "v1.0-mini").mkdir()
    with pytest.raises(VersionError, match="lacks the tables"):
        NuScenesFrames(tmp_path, "v1.0-mini", "val")
    nusc = exported["ds"].nusc
    with pytest.raises(SplitError, match="selects no scene"):
        NuScenesFrames(exported["root"], "v1.0-sim", "val", nusc=nusc)
    with pytest.raises(SplitError, match="unknown split"):
        NuScenesFrames(exported["root"], "v1.0-sim", "everything", nusc=nusc)
    with pytest.raises(NuScenesDataError, match="image_hw"):
        NuScenesFrames(exported["root"], "v1.0-sim", "all", image_hw=(0, 4), nusc=nusc)


def test_drn_split_lists() -> None:
    split = load_drn_split()
    assert {c: len(v) for c, v in split.items()} == {"day": 111, "rain": 24, "night": 15}
    order = drn_val_scenes()
    assert order[:111] == list(split["day"]) and order[-15:] == list(split["night"])
    assert set(order) == set(create_splits_scenes()["val"]) and len(order) == 150
    assert drn_condition("scene-0103") == "day" and drn_condition("scene-1059") == "night"
    assert drn_condition("scene-0625") == "rain" and drn_condition("sim-x", "rain") == "rain"
    mini = split_scene_names("v1.0-mini", "val", ["scene-0103", "scene-0916", "scene-0061"])
    assert mini == ["scene-0103", "scene-0916"]
    assert split_scene_names("v1.0-trainval", "drn", list(reversed(order))) == order
    with pytest.raises(SplitError):
        split_scene_names("v1.0-trainval", ["scene-9999"], order)


def test_multiline_mask_matches_devkit_drawing() -> None:
    """The Shapely-2 replacement draws each part exactly as the devkit draws a single line."""
    parts = [[(1.2, 3.7), (50.9, 60.1)], [(100.5, 10.2), (180.0, 190.9), (20.0, 199.0)]]
    got = _mask_for_lines_all_parts(MultiLineString(parts), np.zeros((200, 200), np.uint8))
    want = np.zeros((200, 200), np.uint8)
    for p in parts:
        cv2.polylines(want, [np.asarray(p, np.int32)], False, (1,), 2)
    np.testing.assert_array_equal(got, want)
    single = _mask_for_lines_all_parts(LineString(parts[0]), np.zeros((200, 200), np.uint8))
    assert single.sum() > 0


def _direct_scores(steps: list[tuple[Any, Any]]) -> dict[str, Any]:
    """The shipped tiny model on the simulator's own frames and targets (no export, no loader)."""
    model, _ = load_with_provenance("tiny", None, "cpu")
    acc = IoUAccumulator(model.output_grid)
    for world, frame in steps:
        target = rasterize_target(world, frame.ego_T_ref())
        batch = collate([frame], model.config.image_hw, model.grid, radar=model.config.use_radar)
        with torch.no_grad():
            probs = torch.sigmoid(model(*batch_to_tensors(batch, "cpu")))[0].numpy()  # (8, 200, 200)
        acc.update(probs, target, frame.condition)
    return acc.result()


@pytest.fixture(scope="module")
def cli_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same scene as ``exported``, written through ``python -m sim.tools.export_nuscenes``."""
    root = tmp_path_factory.mktemp("cli_export")
    assert main(["--scenario", "urban_grid", "--frames", str(N_FRAMES), "--size", "tiny", "--out", str(root)]) == 0
    return root


def test_robustness_cli_on_nuscenes_matches_the_simulator(
    tmp_path: Path, exported: dict[str, Any], cli_export: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--data nuscenes`` end to end on an exported scene (it once crashed on a bad import), with
    the clean IoU equal, up to JPEG loss and map edge pixels, to the same frames evaluated from
    the simulator directly."""
    out = tmp_path / "run"
    argv = [
        "--data", "nuscenes", "--dataroot", str(cli_export), "--version", "v1.0-sim",
        "--split", "all", "--frames", "all", "--corruption", "radar_dropout", "--severity", "1",
        "--out", str(out),
    ]  # fmt: skip
    assert robustness.main(argv) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"]
    res = summary["results"]["tiny"]
    assert {k: r["n_frames"] for k, r in res.items()} == {"clean": N_FRAMES, "radar_dropout@1": N_FRAMES}
    assert summary["evaluated"]["frames"] == N_FRAMES and list(summary["evaluated"]["scenes"]) == ["sim-urban_grid-seed0"]
    direct = _direct_scores(exported["steps"])
    clean = res["clean"]
    print(f"vehicle IoU nuScenes {clean['vehicle_iou']:.2f} vs simulator {direct['vehicle_iou']:.2f}; "
          f"map mIoU {clean['map_miou']:.2f} vs {direct['map_miou']:.2f}")  # fmt: skip
    assert direct["vehicle_iou"] > 5.0  # a real signal, so the comparison means something
    # measured: 11.87 vs 11.89 and 11.49 vs 11.50 (JPEG loss, map edge pixels)
    assert abs(clean["vehicle_iou"] - direct["vehicle_iou"]) < 0.5
    assert abs(clean["map_miou"] - direct["map_miou"]) < 0.5
    # Per class within 2 points, dividers within 3: they are 1-2 px lines, so every pixel is an edge
    # pixel that test_map_masks_match_up_to_edge_pixels lets the devkit raster move, and the
    # 0.15 m dashes are what JPEG blurs most (tiny v8: lane divider 3.06 vs 5.74, the area classes
    # within 0.8, road divider 4.64 vs 4.65).
    for cls, v in direct["map_iou"].items():
        tol = 3.0 if cls.endswith("divider") else 2.0
        if v is None:  # no true and no predicted cell in the simulator's frames: undefined in both
            assert clean["map_iou"][cls] is None, (cls, clean["map_iou"][cls])
            continue
        assert abs(clean["map_iou"][cls] - v) < tol, (cls, clean["map_iou"][cls], v)


def test_train_cli_on_nuscenes_matches_the_simulator(
    tmp_path: Path, exported: dict[str, Any], cli_export: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``python -m bevcar.train --data nuscenes`` trains two steps on the export; the first step's
    loss (before any update) equals the loss of the same seeded model on the simulator's frame."""
    out = tmp_path / "train"
    argv = [
        "--data", "nuscenes", "--dataroot", str(cli_export), "--version", "v1.0-sim", "--split", "all",
        "--config", "tiny", "--steps", "2", "--grad-acc", "1", "--batch-size", "1", "--threads", "2",
        "--out", str(out),
    ]  # fmt: skip
    assert train_main(argv) == 0
    capsys.readouterr()
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and all(np.isfinite(r["loss"]) for r in log)
    assert (out / "latest.pt").is_file()
    # the same first sample (rng(seed).permutation), model init and dropout draws, on the sim frame
    seed = 125
    first = int(np.random.default_rng(seed).permutation(N_FRAMES)[0])
    world, frame = exported["steps"][first]
    target = rasterize_target(world, frame.ego_T_ref())
    seed_everything(seed)
    cfg = get_config("tiny")
    model = BEVCar(cfg)
    model.train()
    batch = collate([frame], cfg.image_hw, model.grid, radar=cfg.use_radar)
    tgt = {k: torch.from_numpy(v) for k, v in collate_targets([target]).items()}
    with torch.no_grad():
        loss, _ = bevcar_loss(
            model(*batch_to_tensors(batch, "cpu")), tgt, model.ce_weight, model.fc_map_weight, POS_WEIGHT, FOCAL_ALPHA
        )
    print(f"first-step loss nuScenes {log[0]['loss']:.4f} vs simulator {float(loss):.4f}")
    assert abs(log[0]["loss"] - float(loss)) < 0.005 * float(loss)  # measured 3.3153 vs 3.3144
