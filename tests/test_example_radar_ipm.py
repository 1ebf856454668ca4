"""The radar + IPM example plug-in (examples/radar_ipm): it keeps the model protocol, its radar rule
gives a known answer on a hand-made frame, and the robustness job scores only what it predicts."""

from __future__ import annotations

import ast
import json
import re
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bevcontract import (
    DEFAULT_GRID,
    OUTPUT_CHANNELS,
    RADAR_FIELD_INDEX,
    RADAR_FIELDS,
    RadarPoints,
    SensorFrame,
    rig_cameras,
    rig_radars,
)
from bevcar.eval_frames import EvalFrames, eval_frames
from bevcar.models import registry
from bevcar.robustness import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "radar_ipm"
SPEC = f"{EXAMPLE / 'radar_ipm.py'}:build"
PREDICTED = ("drivable_area", "walkway", "vehicle")
_F = RADAR_FIELD_INDEX


def test_protocol_on_a_simulated_frame() -> None:
    model = registry.load(SPEC)
    assert (model.name, model.channels) == ("radar-ipm", PREDICTED)
    frame, _ = next(iter(eval_frames(EvalFrames(frames=1, scenarios=("highway",)), (112, 224))))
    probs = model.predict([frame])
    assert probs.shape == (1, len(OUTPUT_CHANNELS), DEFAULT_GRID.Z, DEFAULT_GRID.X) and probs.dtype == np.float32
    for i, name in enumerate(OUTPUT_CHANNELS):
        if name in PREDICTED:
            assert np.isfinite(probs[0, i]).all() and 0.0 <= probs[0, i].min() <= probs[0, i].max() <= 1.0, name
        else:
            assert np.isnan(probs[0, i]).all(), name
    assert probs[0, OUTPUT_CHANNELS.index("drivable_area")].max() > 0.5  # the ego stands on a road


def _one_return_frame(x_m: float, y_m: float, v_radial_mps: float, lag_s: float) -> SensorFrame:
    """Grey cameras and a single moving RADAR_FRONT return at ego (x_m, y_m) seen ``lag_s`` ago."""
    K, E = rig_cameras(width=224, height=112)
    pt = np.zeros((1, len(RADAR_FIELDS)), np.float32)
    pt[0, [_F["x"], _F["y"]]] = x_m, y_m
    pt[0, _F["vx_comp"]] = v_radial_mps  # RADAR_FRONT looks along ego x: radial = forward
    pt[0, _F["dyn_prop"]] = 0  # moving
    pt[0, _F["ambig_state"]] = 3
    pt[0, _F["pdh0"]] = 1
    pt[0, _F["time"]] = lag_s
    return SensorFrame(
        images=np.full((6, 112, 224, 3), 110, np.uint8), pix_T_cam=K, ego_T_cam=E,
        radar=RadarPoints(pt, np.zeros(1, np.int8), np.zeros(1, np.int8)), ego_T_radar=rig_radars(),
        world_T_ego=np.eye(4), timestamp_us=0, frame_id="one-return",
    )  # fmt: skip


@pytest.mark.parametrize(
    ("shift", "lag_s", "expected_x"),
    [("0", 0.0, 20.0), ("2", 0.0, 22.0), ("0", 0.4, 22.0)],  # centre shift, or 5 m/s x 0.4 s of lag
)
def test_one_moving_return_peaks_at_its_cell(shift: str, lag_s: float, expected_x: float) -> None:
    model = registry.load(SPEC, {"centre_shift_m": shift})
    frame = _one_return_frame(20.0, 0.0, 5.0, lag_s).validate()
    veh = model.predict([frame])[0, OUTPUT_CHANNELS.index("vehicle")]
    rc = DEFAULT_GRID.ego_to_rowcol(np.array([[expected_x, 0.0, 0.0]]), frame.ego_T_ref())[0]
    expect = tuple(int(v) for v in np.floor(rc + 0.5))
    assert np.unravel_index(np.argmax(veh), veh.shape) == expect
    # one return of weight 0.9: p = 1 - exp(-0.3 * -log(1 - 0.9)) = 1 - 0.1 ** 0.3
    assert veh[expect] == pytest.approx(1.0 - 0.1**0.3, abs=0.02)
    r, c = np.indices(veh.shape)
    far = np.hypot(r - expect[0], c - expect[1]) > 20  # farther than 10 m
    assert veh[far].max() < 1e-6


def test_robustness_cli_scores_unpredicted_channels_as_na(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["--model", SPEC, "--corruption", "radar_dropout", "--severity", "3", "--frames", "2",
            "--scenarios", "highway", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"]
    # classes the frames hold (true cells) that the model does not predict: n/a, where a model
    # predicting "nothing" would have scored 0
    with_truth = set()
    for line in (out / "records.jsonl").read_text().splitlines():
        sums = json.loads(line)["sums"]["all"]
        with_truth |= {c for c, fn in zip(OUTPUT_CHANNELS, sums["map_fn"]) if fn > 0 and c not in PREDICTED}
    assert with_truth, "the frames hold no class the model leaves out; pick other frames"
    for run in ("clean", "radar_dropout@3"):
        res = summary["results"]["radar-ipm"][run]
        assert res["n_frames"] == 2 and res["vehicle_iou"] is not None
        assert res["map_iou"]["drivable_area"] is not None  # (highway has no walkway: undefined there)
        for name, iou in res["map_iou"].items():
            assert name in PREDICTED or iou is None, (run, name, iou)
        assert sorted(res["not_predicted"]) == sorted(c for c in OUTPUT_CHANNELS if c not in PREDICTED)
    table = (out / "summary.md").read_text()
    assert "n/a" in table and "| radar-ipm |" in table


def test_bad_model_arg_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--model", SPEC, "--model-arg", "centre_shift_m=abc", "--frames", "1", "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m bevcar.robustness: error:") and "\n" not in err
    assert "centre_shift_m" in err and "'abc'" in err


#: Distribution that provides each third-party top-level module the example imports.
_DISTRIBUTIONS = {"numpy": "numpy", "scipy": "scipy", "cv2": "opencv-python-headless"}


def test_pyproject_declares_the_entry_point(monkeypatch: pytest.MonkeyPatch) -> None:
    """``pip install -e examples/radar_ipm`` installs the module and the plug-in ``radar-ipm``; the
    declared entry point resolves to the factory, and the dependencies cover the module's imports."""
    meta = tomllib.loads((EXAMPLE / "pyproject.toml").read_text(encoding="utf-8"))
    assert meta["tool"]["setuptools"]["py-modules"] == ["radar_ipm"]
    eps = meta["project"]["entry-points"][registry.ENTRY_POINT_GROUP]
    assert eps == {"radar-ipm": "radar_ipm:build"}
    # what an installed entry point resolves: the module importable by name (as pip installs it)
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.delitem(sys.modules, "radar_ipm", raising=False)
    try:
        model = registry.load(eps["radar-ipm"])
        assert (model.name, model.channels) == ("radar-ipm", PREDICTED)  # listed under its own name
        assert model.provenance["version"] == sys.modules["radar_ipm"].__version__
    finally:
        sys.modules.pop("radar_ipm", None)
    assert meta["project"]["dynamic"] == ["version"]
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "radar_ipm.__version__"}
    # every third-party import is a declared dependency; the testbed is not one (no index has it)
    tree = ast.parse((EXAMPLE / "radar_ipm.py").read_text(encoding="utf-8"))
    tops = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    tops |= {
        n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and not n.level
    }
    testbed = {"bevcontract", "bevcar", "metrics"}  # metrics: only the file's own CLI, _main
    third_party = sorted(t for t in tops if t not in sys.stdlib_module_names and t not in testbed)
    assert set(third_party) <= set(_DISTRIBUTIONS), third_party
    declared = {re.split(r"[<>=!~ ;\[]", d, maxsplit=1)[0] for d in meta["project"]["dependencies"]}
    assert {_DISTRIBUTIONS[t] for t in third_party} <= declared
    assert not any(d.startswith("bevcar") for d in declared)
