"""Any BEV model gets the whole testbed with no edit to it (issue: bring your own BEV model).

A throwaway plug-in package made here (an installed distribution on ``sys.path`` with an entry
point in the group ``bevcar.models``) and a ``file.py:factory`` model run through the real jobs:
the model list, the robustness job (n/a for what the model does not predict, provenance, resume),
a suite cell with network perception, the report. Then every way a plug-in can be wrong gives one
line and exit 2 before or when it first shows, never a traceback.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import sys
import textwrap
from pathlib import Path

import pytest

from bevcar.models import registry
from bevcar.models.__main__ import main as models_main
from bevcar.robustness import main as robustness_main
from bevcar.suite import main as suite_main
from reports.__main__ import main as reports_main

#: A plug-in model written as a researcher would: numpy and the protocol's ModelNeeds only. Its
#: factory arguments arrive as strings; ``mode`` makes it break the output contract on purpose.
TOY_MODEL = '''
import os
import numpy as np
from bevcontract import DEFAULT_GRID
from bevcontract.model import ModelNeeds

__version__ = "0.3.1"


class Toy:
    needs = ModelNeeds(cameras=True, radar=True)

    def __init__(self, mode="ok", gain="1.0", channels="drivable_area,vehicle", die_flag="", die_at="0"):
        if mode == "build_raise":
            raise RuntimeError("weights file missing.ckpt not found")
        self.name, self.mode, self.gain = "toy-bev", mode, float(gain)
        self.channels = tuple(channels.split(","))
        self.die_flag, self.die_at, self.calls = die_flag, int(die_at), 0

    def predict(self, frames):
        self.calls += 1
        if self.die_flag and self.calls == self.die_at and not os.path.exists(self.die_flag):
            open(self.die_flag, "w").close()
            os._exit(3)  # the worker process dies in the middle of the run
        if self.mode == "raise":
            raise ValueError("shape mismatch in my_head")
        z, x = DEFAULT_GRID.Z, DEFAULT_GRID.X
        if self.mode == "shape":
            z, x = 100, 100
        out = np.zeros((len(frames), len(self.channels), z, x), np.float32)
        for i, f in enumerate(frames):
            lum = float(f.images.mean()) / 255.0  # darker images: less confident road
            out[i, 0, :, x // 2 - 8 : x // 2 + 8] = min(1.0, self.gain * (0.3 + lum))
            if len(self.channels) > 1 and len(f.radar.points):
                rc = DEFAULT_GRID.ego_to_rowcol(f.radar.points[:, :3].astype(float), f.ego_T_ref())
                rc = np.floor(rc + 0.5).astype(int)
                ok = (rc[:, 0] >= 0) & (rc[:, 0] < z) & (rc[:, 1] >= 0) & (rc[:, 1] < x)
                out[i, 1][rc[ok, 0], rc[ok, 1]] = 0.9
        if self.mode == "nan":
            out[:, -1, 0, 0] = np.nan
        if self.mode == "range":
            out *= 5.0
        if self.mode == "dtype":
            return (out > 0.5).astype(np.int64)
        if self.mode == "list":
            return out.tolist()
        return out


def build(**kwargs):
    return Toy(**kwargs)


def not_a_factory():
    pass


LIMIT = 3
'''


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding the installed distribution ``toy-bev`` 0.3.1 (module, dist-info, entry point)."""
    root = tmp_path_factory.mktemp("site")
    (root / "toy_bev.py").write_text(TOY_MODEL, encoding="utf-8")
    info = root / "toy_bev-0.3.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-bev\nVersion: 0.3.1\n", encoding="utf-8")
    (info / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\ntoy-bev = toy_bev:build\n", encoding="utf-8")
    (root / "w.pt").write_bytes(b"not a checkpoint")
    (root / "broken_bev.py").write_text("import numpy\nraise ImportError('needs mmcv 1.7')\n", encoding="utf-8")
    return root


@pytest.fixture()
def installed(plugin_dir: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.syspath_prepend(str(plugin_dir))  # the same as `pip install` into the venv
    importlib.invalidate_caches()
    return plugin_dir


def _one_line_error(capsys: pytest.CaptureFixture[str], prog: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]  # beside a progress bar's lines
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error:"), err
    return lines[0]


def test_an_installed_plugin_is_listed_with_its_channels(installed: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert registry.entry_points()["toy-bev"] == "toy_bev:build"
    assert models_main(["list"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "toy-bev" in line)
    assert "plug-in" in row and "toy_bev:build" in row and "drivable_area,vehicle" in row
    assert models_main(["check", "toy-bev", "--model-arg", "gain=0.5"]) == 0
    out = capsys.readouterr().out
    assert "ok: toy-bev predicts drivable_area,vehicle -> (1, 8, 200, 200) float32" in out


def test_robustness_runs_the_plugin_by_name_and_records_its_provenance(installed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["--model", "toy-bev", "--model-arg", "gain=0.8", "--corruption", "night", "--severity", "3",
            "--frames", "2", "--scenarios", "urban_grid", "--out", str(out)]  # fmt: skip
    assert robustness_main(argv) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    prov = summary["weights"]["toy-bev"]
    assert (prov["kind"], prov["entry_point"], prov["module"], prov["version"]) == ("entry-point", "toy-bev", "toy_bev", "0.3.1")
    assert prov["factory_args"] == {"gain": "0.8"} and prov["channels"] == ["drivable_area", "vehicle"]
    clean, night = (summary["results"]["toy-bev"][r] for r in ("clean", "night@3"))
    assert clean["vehicle_iou"] is not None and clean["map_iou"]["drivable_area"] is not None
    for name, iou in clean["map_iou"].items():  # never 0.0 for a channel it does not predict
        assert (iou is None) == (name != "drivable_area"), (name, iou)
    # darker images lower its road confidence: the corruption reaches the plug-in
    assert night["map_iou"]["drivable_area"] != clean["map_iou"]["drivable_area"]
    for name in ("summary.md", "summary.csv", "summary.tex"):
        assert "n/a" in (out / name).read_text(), name
    # resume with other factory arguments is another model: refused, the run kept
    before = (out / "records.jsonl").read_bytes()
    assert robustness_main([*argv[:2], "--model-arg", "gain=0.9", *argv[4:], "--resume"]) == 2
    assert "differs from the run" in _one_line_error(capsys, "python -m bevcar.robustness")
    assert (out / "records.jsonl").read_bytes() == before

    # the report names the plug-in and its version, and shows n/a, not 0
    rep = tmp_path / "report"
    assert reports_main(["build", str(out), "--out", str(rep)]) == 0
    capsys.readouterr()
    text = "\n".join(p.read_text() for p in rep.rglob("*.md"))
    assert "toy-bev" in text and "0.3.1" in text and "n/a" in text


def test_a_worker_that_dies_mid_run_gives_one_line_and_the_run_resumes(plugin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = f"{plugin_dir / 'toy_bev.py'}:build"
    common = ["--corruption", "radar_dropout", "--severity", "3", "--frames", "3", "--scenarios", "highway"]
    ref = tmp_path / "inproc"
    assert robustness_main(["--model", spec, *common, "--out", str(ref)]) == 0
    flag = tmp_path / "died-once"
    out = tmp_path / "worker"
    worker = ["--model", f"{spec}@{sys.executable}", "--model-arg", f"die_flag={flag}", "--model-arg", "die_at=3",
              "--model-arg", f"worker.log={tmp_path / 'worker.log'}", *common, "--out", str(out)]  # fmt: skip
    capsys.readouterr()
    assert robustness_main(worker) == 2
    err = _one_line_error(capsys, "python -m bevcar.robustness")
    assert "died" in err and "exit status 3" in err and "worker.log" in err and "rerun with --resume" in err
    assert flag.exists() and (out / "records.jsonl").read_text().strip()  # the first frame's records stand
    assert robustness_main([*worker, "--resume"]) == 0
    got, want = (json.loads((d / "summary.json").read_text())["results"]["toy-bev"] for d in (out, ref))
    for run in ("clean", "radar_dropout@3"):
        assert got[run]["vehicle_iou"] == pytest.approx(want[run]["vehicle_iou"], abs=1e-9)
        assert got[run]["map_iou"] == want[run]["map_iou"]


def test_suite_network_cell_drives_with_a_file_plugin(plugin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = f"{plugin_dir / 'toy_bev.py'}:build"
    out = tmp_path / "suite"
    argv = ["smoke", "--perception", "network", "--model", spec, "--seeds", "1", "--duration-s", "4",
            "--perception-every", "5", "--out", str(out)]  # fmt: skip
    assert suite_main(argv) == 0
    recs = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    net = [r for r in recs if r["perception"] == "network"]
    assert len(net) == 2 and all(r["status"] == "ok" for r in net)
    assert "toy-bev" in (out / "summary.md").read_text()
    prov = json.loads((out / "models.json").read_text())["toy-bev"]
    assert prov["kind"] == "plugin" and prov["source_sha256"] == hashlib.sha256((plugin_dir / "toy_bev.py").read_bytes()).hexdigest()


@pytest.mark.parametrize(
    ("model_args", "fragment"),
    [
        (["channels=drivable_area"], "does not predict ['vehicle']"),  # the planner needs vehicles
        (["mode=build_raise"], "the factory raised RuntimeError: weights file missing.ckpt"),
    ],
)
def test_suite_refuses_a_model_before_the_first_episode(
    plugin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], model_args: list[str], fragment: str
) -> None:
    out = tmp_path / "suite"
    extra = [a for kv in model_args for a in ("--model-arg", kv)]
    argv = ["smoke", "--perception", "network", "--model", f"{plugin_dir / 'toy_bev.py'}:build", *extra, "--out", str(out)]
    assert suite_main(argv) == 2
    assert fragment in _one_line_error(capsys, "python -m bevcar.suite")
    assert not (out / "episodes.jsonl").exists() or not (out / "episodes.jsonl").read_text().strip()


def _bad_cases(site: str) -> list[tuple[list[str], str]]:
    toy = f"{site}/toy_bev.py"
    return [
        (["--model", f"{toy}:missing"], "has no 'missing'"),
        (["--model", f"{toy}:LIMIT"], "is a int, not a factory"),
        (["--model", f"{site}/nowhere.py:build"], "does not exist"),
        (["--model", "no_such_pkg_xyz.model:build"], "no_such_pkg_xyz"),
        (["--model", f"{site}/broken_bev.py:build"], "ImportError: needs mmcv 1.7"),
        (["--model", f"{toy}:not_a_factory"], "returned NoneType, which lacks"),
        (["--model", f"{toy}:build", "--model-arg", "colour=red"], "rejected its arguments ['colour']"),
        (["--model", f"{toy}:build", "--model-arg", "mode=build_raise"], "the factory raised RuntimeError"),
        (["--model", f"{toy}:build", "--model-arg", "channels=drivable_area,lidar"], "channels ['lidar'] do not exist"),
        (["--model", f"{toy}:build", "--model-arg", "channels=vehicle,vehicle"], "declared twice"),
        (["--model", f"{toy}:build", "--model-arg", "mode=shape"], "shape (1, 2, 100, 100); expected (1, 2, 200, 200)"),
        (["--model", f"{toy}:build", "--model-arg", "mode=dtype"], "dtype int64"),
        (["--model", f"{toy}:build", "--model-arg", "mode=range"], "expected probabilities in [0, 1]"),
        (["--model", f"{toy}:build", "--model-arg", "mode=nan"], "NaN or inf in channels ['vehicle']"),
        (["--model", f"{toy}:build", "--model-arg", "mode=list"], "returned list"),
        (["--model", f"{toy}:build", "--model-arg", "mode=raise"], "raised ValueError: shape mismatch in my_head"),
        (["--model", f"{toy}:build", "--model-arg", "bad key=1"], "KEY a Python identifier"),
        (["--model", f"{toy}:build", "--model-args", f"{site}/none.yaml"], "does not exist"),
        (["--model", f"{toy}:build", "--model-arg", "worker.timeout_s=30"], "is not a worker model"),
        (["--model", f"{toy}:build@{site}/no/bin/python"], "does not exist; pass the other environment's python"),
        (["--model", f"{toy}:build@"], "give the worker's interpreter"),
        (["--model", f"{toy}:build@{sys.executable}", "--model-arg", "worker.timeout_s=-1"], "positive number of seconds"),
        (["--model", f"{toy}:build@{sys.executable}", "--model-arg", "worker.speed=9"], "the worker options are"),
        (["--model", f"{toy}:build@{sys.executable}", "--model-arg", "mode=shape"], "shape (1, 2, 100, 100)"),
        (["--model", "tiny", "--model-arg", "gain=2"], "is a BEVCar preset"),
        (["--model", f"{toy}:build", "--checkpoint", f"{site}/w.pt"], "--checkpoint applies to BEVCar presets"),
        (["--model", f"tiny,{toy}:build", "--model-arg", "gain=2"], "need exactly one --model"),
        (["--model", "toy-bev-not-installed"], "is unknown"),
    ]


@pytest.mark.parametrize("case", range(len(_bad_cases("S"))))
def test_a_wrong_plugin_is_one_line_and_exit_2(
    case: int, plugin_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, fragment = _bad_cases(str(plugin_dir))[case]
    common = ["--corruption", "night", "--severity", "1", "--frames", "1", "--scenarios", "highway", "--out", str(tmp_path / "r")]
    assert robustness_main([*argv, *common]) == 2
    assert fragment in _one_line_error(capsys, "python -m bevcar.robustness")


def test_model_args_yaml_and_pairs_merge(tmp_path: Path) -> None:
    f = tmp_path / "args.yaml"
    f.write_text(textwrap.dedent("""\
        gain: 0.5
        mode: ok
        """), encoding="utf-8")  # fmt: skip
    assert registry.parse_model_args(["gain=0.7"], str(f)) == {"gain": "0.7", "mode": "ok"}
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n", encoding="utf-8")
    with pytest.raises(registry.UsageError, match="must hold a mapping"):
        registry.parse_model_args(None, str(tmp_path / "list.yaml"))
