"""``python -m corruptions gallery --only``: aliases resolve through the registry, unknown names
are refused with one line and exit status 2 before anything is written."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from corruptions.__main__ import main
from corruptions.demo_frame import demo_frame
from corruptions.gallery import HEADER_H, resolve_names
from corruptions.io import save_frame


@pytest.fixture(scope="module")
def frame_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_frame(tmp_path_factory.mktemp("frame") / "frame.npz", demo_frame(32, 64))


def _gallery(out: Path, frame: Path, only: str) -> int:
    return main(["gallery", "--out", str(out), "--frame", str(frame), "--only", only])


def _rows(png: Path) -> int:
    """Rows of a gallery grid: the tiles below the two header lines are all the same height."""
    img = cv2.imread(str(png))
    assert img is not None, png
    return img.shape[0] - 2 * HEADER_H


def test_resolve_names_aliases_variants_composites() -> None:
    got = [c.name for c in resolve_names(["night", "fog", "low_light", "camera_crash:CAM_FRONT"])]
    assert got == ["low_light", "fog", "camera_crash:CAM_FRONT"]  # catalog order, night once
    assert [c.name for c in resolve_names(["night+rain"])] == ["rain+low_light"]


def test_only_night_writes_the_low_light_pictures(tmp_path: Path, frame_path: Path) -> None:
    assert _gallery(tmp_path / "night", frame_path, "night") == 0
    assert _gallery(tmp_path / "low_light", frame_path, "low_light") == 0
    names = sorted(p.name for p in (tmp_path / "night").glob("*.png"))
    assert names == ["camera_photometric.png", "six_cameras_s3.png"]
    for name in names:  # the same pictures as asking for low_light by its own name
        a = cv2.imread(str(tmp_path / "night" / name))
        b = cv2.imread(str(tmp_path / "low_light" / name))
        assert a is not None and b is not None and (a == b).all(), name


def test_only_night_and_fog_keeps_both(tmp_path: Path, frame_path: Path) -> None:
    assert _gallery(tmp_path / "one", frame_path, "fog") == 0
    assert _gallery(tmp_path / "two", frame_path, "night,fog") == 0
    one = _rows(tmp_path / "one" / "camera_photometric.png")
    assert _rows(tmp_path / "two" / "camera_photometric.png") == 2 * one


def test_only_variant_is_drawn(tmp_path: Path, frame_path: Path) -> None:
    assert _gallery(tmp_path / "g", frame_path, "camera_crash:CAM_FRONT") == 0
    assert sorted(p.name for p in (tmp_path / "g").glob("*.png")) == ["camera_failures.png"]


@pytest.mark.parametrize("only", ["nope", "night,nope", "nigth"])
def test_only_unknown_name_is_refused(
    only: str, tmp_path: Path, frame_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "g"
    assert _gallery(out, frame_path, only) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err
    bad = only.split(",")[-1]
    assert lines[0].startswith("python -m corruptions: error: --only: ")
    assert f"unknown corruption {bad!r}" in lines[0]
    assert "valid names:" in lines[0] and "low_light" in lines[0] and "'night'" in lines[0]
    assert captured.out == ""
    assert not out.exists()
