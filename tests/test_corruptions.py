"""Corruption package: registry, errors, seeding/determinism, properties, composition, I/O, CLI."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_corruptions_helpers import copy_frame, frames_equal, random_frame

import corruptions
from bevcontract import CAMERA_NAMES, RADAR_MAX_POINTS, RADAR_NAMES
from corruptions import CorruptionError, CorruptionStream, apply, get_corruption, list_corruptions
from corruptions.__main__ import main
from corruptions.base import make_rng, stable_hash
from corruptions.demo_frame import demo_frame, demo_sequence
from corruptions.io import load_frame, save_frame

ALL = list_corruptions()
REPO = Path(__file__).resolve().parents[1]


# --- registry and errors ------------------------------------------------------------------------


def test_registry_covers_the_catalog() -> None:
    required = {
        "low_light", "rain", "fog", "snow", "brightness", "overexposure", "motion_blur",
        "color_quant", "jpeg", "camera_crash", "frame_lost", "frozen_frame", "lens_dirt",
        "camera_extrinsic", "radar_position_noise", "radar_velocity_noise", "radar_rcs_noise",
        "radar_dropout", "radar_ghosts", "radar_outage", "radar_blackout", "radar_range_loss",
        "radar_latency", "radar_time_shift", "night_rain",
    }  # fmt: skip
    assert required <= set(ALL)
    for c in corruptions.all_corruptions():
        assert (
            c.description
            and c.simulates
            and c.group in ("camera", "camera_failure", "radar", "combined")
        )
        assert c.severities == (1, 2, 3, 4, 5)
        for table in c.params.values():
            assert len(table) == 5, (c.name, table)


@pytest.mark.parametrize("bad", ["nope", "rain+nope", "", "camera_crash:CAM_TOP", "radar_outage:X"])
def test_unknown_name_is_an_error_listing_valid_names(bad: str) -> None:
    with pytest.raises(CorruptionError) as e:
        get_corruption(bad)
    assert isinstance(e.value, ValueError)
    assert "rain" in str(e.value) or "CAM_FRONT" in str(e.value) or "RADAR_FRONT" in str(e.value)


@pytest.mark.parametrize("bad", [0, 6, -1, 2.5, True, "3", None])
def test_bad_severity_is_an_error_listing_valid_levels(bad: object) -> None:
    f = random_frame(0)
    with pytest.raises(CorruptionError, match=r"\[1, 2, 3, 4, 5\]"):
        get_corruption("fog")(f, bad)  # type: ignore[arg-type]
    with pytest.raises(CorruptionError):
        CorruptionStream(get_corruption("fog"), bad)  # type: ignore[arg-type]


def test_bad_seed_is_an_error() -> None:
    with pytest.raises(CorruptionError):
        apply(random_frame(0), "rain", 1, seed=-1)


def test_parametrised_variants() -> None:
    f = random_frame(1)
    out = get_corruption("camera_crash:CAM_BACK")(f, 4)
    i = CAMERA_NAMES.index("CAM_BACK")
    assert not out.images[i].any()
    assert np.array_equal(np.delete(out.images, i, 0), np.delete(f.images, i, 0))
    out = get_corruption("radar_outage:RADAR_FRONT_LEFT")(f, 1)
    assert not (out.radar.sensor == RADAR_NAMES.index("RADAR_FRONT_LEFT")).any()
    assert len(out.radar) == int((f.radar.sensor != RADAR_NAMES.index("RADAR_FRONT_LEFT")).sum())


# --- seeding ------------------------------------------------------------------------------------


def test_stable_hash_is_fixed() -> None:
    # BLAKE2b-64 of the UTF-8 bytes: must never change, or every published seed changes with it
    assert stable_hash("rain") == int.from_bytes(
        hashlib.blake2b(b"rain", digest_size=8).digest(), "little"
    )
    a = make_rng(3, "rain", "frame-1", "CAM_FRONT").random(4)
    b = make_rng(3, "rain", "frame-1", "CAM_FRONT").random(4)
    c = make_rng(3, "rain", "frame-1", "CAM_BACK").random(4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def _digest(name: str) -> str:
    f = demo_frame(32, 64, index=2)
    out = apply(f, name, 3, seed=5)
    h = hashlib.sha256(out.images.tobytes())
    h.update(out.radar.points.tobytes())
    return h.hexdigest()


def test_bit_identical_across_processes_and_hash_seeds() -> None:
    names = ["low_light", "rain", "radar_ghosts"]
    here = [_digest(n) for n in names]
    code = (
        "import sys; sys.path.insert(0, 'tests'); from test_corruptions import _digest; "
        f"print(' '.join(_digest(n) for n in {names!r}))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True
    )
    assert res.stdout.split() == here


def test_order_and_history_of_calls_do_not_matter() -> None:
    a, b = random_frame(10), random_frame(11)
    for name in ("rain", "frame_lost", "radar_dropout", "camera_crash"):
        c = get_corruption(name)
        first = c(b, 3, seed=2)
        c(a, 5, seed=9)
        c(a, 1, seed=2)
        assert frames_equal(c(b, 3, seed=2), first), name


def test_seed_changes_random_corruptions() -> None:
    f = random_frame(3, 48, 96)  # rain needs > 1e4 / 4 px per camera for a streak at level 3
    for name in ("rain", "low_light", "snow", "radar_position_noise", "radar_ghosts"):
        assert not frames_equal(apply(f, name, 3, seed=0), apply(f, name, 3, seed=1)), name


# --- properties over random inputs --------------------------------------------------------------


@settings(
    max_examples=120, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    name=st.sampled_from(ALL),
    severity=st.integers(1, 5),
    seed=st.integers(0, 2**32 - 1),
    data_seed=st.integers(0, 10_000),
    h=st.integers(9, 40),
    w=st.integers(9, 64),
    n_points=st.integers(0, 80),
)
def test_shape_dtype_range_determinism_no_mutation(
    name: str, severity: int, seed: int, data_seed: int, h: int, w: int, n_points: int
) -> None:
    f = random_frame(data_seed, h, w, n_points)
    history = (
        random_frame(data_seed + 1, h, w, n_points, frame_id="prev").replace(
            timestamp_us=f.timestamp_us - 100_000, meta=dict(f.meta)
        ),
    )
    before = copy_frame(f)
    c = get_corruption(name)
    out = c(f, severity, seed=seed, history=history)
    assert frames_equal(f, before), "input frame was modified"
    out.validate()
    assert out.images.shape == f.images.shape and out.images.dtype == np.uint8
    assert (
        out.radar.points.dtype == np.float32
        and out.radar.points.shape[1] == f.radar.points.shape[1]
    )
    assert out.radar.sensor.dtype == np.int8 and out.radar.sweep.dtype == np.int8
    assert set(np.unique(out.radar.sensor)) <= set(range(len(RADAR_NAMES)))
    assert len(out.radar) <= max(RADAR_MAX_POINTS, len(f.radar))
    assert out.frame_id == f.frame_id and out.timestamp_us == f.timestamp_us
    assert out.meta["corruptions"][-1]["severity"] == severity
    again = c(f, severity, seed=seed, history=history)
    assert frames_equal(out, again)


def test_full_native_resolution_and_odd_sizes() -> None:
    for hw in ((900, 1600), (31, 47)):
        f = random_frame(4, *hw, n_points=10)
        for name in (
            ("night_rain", "snow", "ego_motion_blur", "lens_dirt")
            if hw[0] < 100
            else ("rain", "fog")
        ):
            out = apply(f, name, 5)
            assert out.images.shape == f.images.shape


# --- composition --------------------------------------------------------------------------------


def test_night_rain_is_rain_then_low_light() -> None:
    f = demo_frame(40, 80)
    ref = get_corruption("low_light")(get_corruption("rain")(f, 3, seed=4), 3, seed=4)
    assert np.array_equal(apply(f, "night_rain", 3, seed=4).images, ref.images)
    assert np.array_equal(apply(f, "night+rain", 3, seed=4).images, ref.images)  # stage order
    assert np.array_equal(apply(f, "rain+night", 3, seed=4).images, ref.images)
    given_order = get_corruption("night+rain", order="given")(f, 3, seed=4)
    other = get_corruption("rain")(get_corruption("low_light")(f, 3, seed=4), 3, seed=4)
    assert np.array_equal(given_order.images, other.images)
    assert not np.array_equal(given_order.images, ref.images)
    names = [r["name"] for r in apply(f, "night_rain", 3, seed=4).meta["corruptions"]]
    assert names == ["rain", "low_light"]


def test_composite_of_composites_and_lists() -> None:
    f = random_frame(5)
    c = corruptions.compose([get_corruption("night_rain"), get_corruption("radar_dropout")])
    out = c(f, 2, seed=1)
    assert np.array_equal(out.images, apply(f, "night_rain", 2, seed=1).images)
    assert np.array_equal(out.radar.points, apply(f, "radar_dropout", 2, seed=1).radar.points)
    same = corruptions.compose_names(["rain", "low_light", "radar_dropout"])(f, 2, seed=1)
    assert frames_equal(out, same)


# --- temporal corruptions -----------------------------------------------------------------------


def test_sequence_corruptor_frozen_frame_and_scene_reset() -> None:
    seq = demo_sequence(6, 24, 48)
    run = CorruptionStream(get_corruption("frozen_frame"), 2, seed=0)
    outs = [run(f) for f in seq]
    assert outs[0].meta["corruptions"][-1]["fallback"] == "no history"
    log = outs[5].meta["corruptions"][-1]
    cam = CAMERA_NAMES.index(log["cameras"][0])
    assert (
        log["source_frame"] == seq[3].frame_id and abs(log["lag_s"] - 0.2) < 1e-9
    )  # 2/12 s -> 0.2 s
    assert np.array_equal(outs[5].images[cam], seq[3].images[cam])
    others = [i for i in range(6) if i != cam]
    assert np.array_equal(outs[5].images[others], seq[5].images[others])
    other_scene = demo_frame(24, 48, index=9, seed=1)
    assert run(other_scene).meta["corruptions"][-1]["fallback"] == "no history"


def test_temporal_part_of_composite_sees_corrupted_history() -> None:
    seq = demo_sequence(3, 24, 48)
    hist = (seq[1], seq[0])
    out = apply(seq[2], "low_light+camera_latency", 1, seed=0, history=hist)
    assert np.array_equal(out.images, apply(seq[1], "low_light", 1, seed=0).images)


def test_history_from_another_scene_is_ignored() -> None:
    f = random_frame(6)
    foreign = random_frame(7).replace(
        timestamp_us=f.timestamp_us - 50_000, meta={"scene": "elsewhere"}
    )
    out = apply(f, "camera_latency", 3, history=(foreign,))
    assert (
        np.array_equal(out.images, f.images)
        and out.meta["corruptions"][-1]["fallback"] == "no history"
    )


# --- I/O and CLI --------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path: Path) -> None:
    f = apply(random_frame(8), "camera_extrinsic", 3)
    p = save_frame(tmp_path / "f.npz", f)
    g = load_frame(p)
    assert frames_equal(f, g) and g.condition == f.condition
    assert np.allclose(g.meta["ego_T_cam_true"], f.meta["ego_T_cam_true"])


def test_cli_list_and_gallery(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "corruptions", "list", "-v"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    for name in ALL:
        assert name in res.stdout
    frame_path = save_frame(tmp_path / "frame.npz", demo_frame(32, 64))
    out_dir = tmp_path / "gallery"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "corruptions",
            "gallery",
            "--out",
            str(out_dir),
            "--frame",
            str(frame_path),
            "--only",
            "rain,camera_crash,camera_extrinsic,radar_dropout,night_rain",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    pngs = sorted(p.name for p in out_dir.glob("*.png"))
    assert pngs == [
        "camera_failures.png",
        "camera_photometric.png",
        "combined.png",
        "radar_bev.png",
        "six_cameras_s3.png",
    ]
    bad = subprocess.run(
        [sys.executable, "-m", "corruptions", "gallery"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode != 0


def test_cli_errors_are_reported_not_raised(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(
            [
                "gallery",
                "--out",
                str(tmp_path),
                "--only",
                "nope",
                "--frame",
                str(save_frame(tmp_path / "f.npz", random_frame(9))),
            ]
        )
        == 2
    )
    assert "unknown corruption 'nope'" in capsys.readouterr().err
    assert main(["list"]) == 0


def test_bit_identical_for_any_opencv_thread_count() -> None:
    seq = demo_sequence(3, 48, 96)
    hist = (seq[1], seq[0])
    before = cv2.getNumThreads()
    try:
        for name in ALL:
            cv2.setNumThreads(1)
            a = apply(seq[2], name, 4, seed=3, history=hist)
            cv2.setNumThreads(4)
            b = apply(seq[2], name, 4, seed=3, history=hist)
            assert frames_equal(a, b), name
    finally:
        cv2.setNumThreads(before)


# --- benchmark preset and the corrupted dataset copy ----------------------------------------------


def robobev_markdown() -> str:
    """The preset's mapping table as docs/corruptions.md shows it (regenerated from the registry)."""
    from corruptions.registry import ROBOBEV_LEVELS, ROBOBEV_PRESET

    head = "| RoboBEV / nuScenes-C | ours | " + " | ".join(ROBOBEV_LEVELS) + " |"
    rows = [head, "|---|---|" + "---|" * len(ROBOBEV_LEVELS)]
    for bench, (name, sevs) in ROBOBEV_PRESET.items():
        rows.append(f"| {bench} | `{name}` | " + " | ".join(str(s) for s in sevs) + " |")
    return "\n".join(rows)


def test_robobev_preset_maps_every_name_to_the_catalog() -> None:
    from corruptions.registry import PRESETS, ROBOBEV_LEVELS, ROBOBEV_PRESET

    assert PRESETS["robobev"] is ROBOBEV_PRESET and len(ROBOBEV_LEVELS) == 3
    assert len(ROBOBEV_PRESET) == 8  # the nuScenes-C camera set
    for bench, (name, sevs) in ROBOBEV_PRESET.items():
        c = get_corruption(name)
        assert c.name == name and len(sevs) == 3 and list(sevs) == sorted(set(sevs)), bench
        assert all(s in c.severities for s in sevs), bench
    doc = (REPO / "docs" / "corruptions.md").read_text()
    assert robobev_markdown() in doc, "docs/corruptions.md's RoboBEV table differs from the registry"


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two keyframes of urban_grid written as a nuScenes-format tree."""
    from sim.tools.export_nuscenes import export_scene, simulate_scene

    root = tmp_path_factory.mktemp("sim_nusc_src")
    export_scene(simulate_scene("urban_grid", 2, 0, size="tiny"), root, scenario_name="urban_grid", seed=0)
    return root


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_export_writes_a_corrupted_copy_the_devkit_reads(sim_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Same layout and tables; sample images corrupted as the catalog corrupts the loaded frame
    (up to JPEG loss); the source is untouched; nuscenes-devkit and our loader read the copy."""
    from nuscenes.nuscenes import NuScenes

    from bevcar.data.nuscenes import NuScenesFrames
    from corruptions.export import JPEG_QUALITY

    before = _files(sim_dataset)
    out = tmp_path / "low_light3"
    argv = ["export", "--dataroot", str(sim_dataset), "--version", "v1.0-sim", "--out", str(out),
            "--corruption", "low_light", "--severity", "3"]  # fmt: skip
    assert main(argv) == 0
    assert "12 images" in capsys.readouterr().out  # 2 samples x 6 cameras
    assert _files(sim_dataset) == before  # the source is never written through a hard link
    after = _files(out)
    assert set(after) == set(before) | {"corruption.json"}
    changed = sorted(k for k in before if before[k] != after[k])
    assert len(changed) == 12 and all(k.startswith("samples/CAM_") and k.endswith(".jpg") for k in changed)
    assert all(after[k] == before[k] for k in before if k.startswith("v1.0-sim/"))  # same tables
    nusc = NuScenes(version="v1.0-sim", dataroot=str(out), verbose=False)
    assert len(nusc.sample) == 2
    src = NuScenesFrames(sim_dataset, "v1.0-sim", "all")
    got = NuScenesFrames(out, "v1.0-sim", "all", nusc=nusc)
    c = get_corruption("low_light")
    for i in range(len(src)):
        frame = src.frame(i)
        for cam, img in enumerate(c(frame, 3, seed=0).images):
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            want = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            assert ok and np.array_equal(got.frame(i).images[cam], want)  # the corruption, then JPEG
        assert np.abs(got.frame(i).images.astype(np.float64) - frame.images).mean() > 10.0  # darker
    meta = __import__("json").loads((out / "corruption.json").read_text())
    assert (meta["corruption"], meta["severity"], meta["samples"]) == ("low_light", 3, 2)


def test_export_radar_round_trip_keeps_geometry(sim_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """radar_dropout@5 through the .pcd files: the copy's returns (ego frame, as BEVCar loads
    them) are a subset of the source's at the same positions, with about the dropped share gone."""
    from bevcar.data.nuscenes import NuScenesFrames

    out = tmp_path / "dropout5"
    argv = ["export", "--dataroot", str(sim_dataset), "--version", "v1.0-sim", "--out", str(out),
            "--corruption", "radar_dropout", "--severity", "5"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    src = NuScenesFrames(sim_dataset, "v1.0-sim", "all")
    got = NuScenesFrames(out, "v1.0-sim", "all")
    for i in range(len(src)):
        a, b = src.frame(i).radar, got.frame(i).radar
        assert 0 < len(b) < 0.8 * len(a)
        d = np.linalg.norm(b.points[:, None, :3] - a.points[None, :, :3], axis=2).min(axis=1)
        assert d.max() < 1e-3  # every kept return sits where it was
        assert np.array_equal(src.frame(i).images, got.frame(i).images)  # cameras untouched


def test_export_refuses_bad_arguments_before_writing(sim_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["export", "--dataroot", str(sim_dataset), "--version", "v1.0-sim", "--severity", "3"]
    cases = [
        (["--corruption", "camera_extrinsic"], "nuScenes tables share"),
        (["--corruption", "nope"], "unknown corruption 'nope'"),
    ]
    for extra, fragment in cases:
        out = tmp_path / "x"
        assert main([*base, "--out", str(out), *extra]) == 2
        err = capsys.readouterr().err
        assert fragment in err and err.count("\n") == 1
        assert not out.exists()


def test_a_killed_export_leaves_nothing_that_looks_finished_and_the_rerun_completes(
    sim_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The copy is staged beside --out and renamed when complete: killed after its first sample,
    --out does not exist (no devkit can load half a copy); the rerun removes the partial copy and
    writes what an uninterrupted export writes."""
    import corruptions.export as export

    argv = ["export", "--dataroot", str(sim_dataset), "--version", "v1.0-sim", "--corruption", "low_light", "--severity", "2"]
    ref = tmp_path / "ref"
    assert main([*argv, "--out", str(ref)]) == 0
    out = tmp_path / "copy"
    real, calls = export.write_sample, []

    def killed_after_one(*args: object, **kwargs: object) -> dict[str, int]:
        if calls:
            raise KeyboardInterrupt  # the kill arrives while the second sample is written
        calls.append(1)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(export, "write_sample", killed_after_one)
    assert main([*argv, "--out", str(out)]) == 130  # one line, no traceback
    assert "interrupted (SIGINT)" in capsys.readouterr().err
    monkeypatch.setattr(export, "write_sample", real)
    staging = export.staging_folder(out)
    assert not out.exists() and (staging / export.PARTIAL_MARKER).is_file()
    capsys.readouterr()
    assert main([*argv, "--out", str(out)]) == 0
    assert "removing the partial copy" in capsys.readouterr().out
    assert not staging.exists()
    got, want = _files(out), _files(ref)
    meta_got, meta_want = (json.loads(d.pop("corruption.json")) for d in (got, want))
    assert got == want and meta_got == meta_want
