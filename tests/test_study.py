"""``python -m bevcar.study`` end to end through ``main(argv)`` at a tiny budget (real stages, no mocks).

Why: the study is four CLIs run as subprocesses into one folder; only a real run shows that the
commands agree (the profile names the fit writes are the ones the suite asks for, the report reads
both runs), that ``--resume`` skips finished stages, and that bad input stops before any folder.
One tiny study is shared by the module (about two minutes on 2 cores).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import yaml

from bevcar.study import STAGES, main

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "minimal_model.py"
#: 8 frames (the fit's minimum) of highway, clean and night@3; one 8 s closed-loop episode per cell.
TINY = ["--model", "tiny", "--corruption", "night", "--severity", "3", "--frames", "8", "--open-loop-scenarios", "highway",
        "--seeds", "1", "--scenarios", "highway", "--duration-s", "8"]  # fmt: skip


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("study") / "tiny"
    assert main([*TINY, "--out", str(out)]) == 0
    return out


def test_stages_write_their_folders_and_records(study: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = json.loads((study / "study.json").read_text())
    assert rec["job"] == "bevcar.study" and rec["complete"] is True
    assert rec["config"]["model"] == "tiny" and rec["config"]["severities"] == [3] and rec["config"]["duration_s"] == 8.0
    assert set(rec["estimate_s"]) == set(STAGES) and rec["wall_s"] > 0
    for stage in STAGES:
        st = json.loads((study / stage / "stage.json").read_text())
        assert st["exit_code"] == 0 and st["wall_s"] > 0 and st["started"] <= st["finished"], st
        assert (study / stage / "log.txt").is_file() and rec["stages"][stage]["command"] == st["command"]
    assert json.loads((study / "open_loop" / "stage.json").read_text())["command"][1:3] == ["-m", "bevcar.robustness"]
    for key, path in rec["outputs"].items():
        assert Path(path).is_file(), key


def test_profiles_and_suite_agree(study: Path) -> None:
    profiles = json.loads((study / "profiles" / "surrogate_profiles.json").read_text())["profiles"]
    assert sorted(profiles) == ["measured:tiny:clean", "measured:tiny:night@3"]
    assert all(p["report"] and p["fit"]["validation_frames"] for p in profiles.values())  # held-out validation ran
    suite = yaml.safe_load((study / "closed_loop" / "suite.yaml").read_text())
    assert [c["name"] for c in suite["cells"]] == ["oracle", "tiny-clean", "tiny-night@3"]
    assert {c.get("profile") for c in suite["cells"]} - {None} == set(profiles)
    episodes = [json.loads(line) for line in (study / "closed_loop" / "episodes.jsonl").read_text().splitlines()]
    assert sorted(e["cell"] for e in episodes) == ["oracle", "tiny-clean", "tiny-night@3"]
    assert all(e["status"] == "ok" and e["horizon_s"] == 8.0 for e in episodes)


def test_report_holds_every_table(study: Path) -> None:
    rep = study / "report"
    assert (rep / "index.html").is_file() and (rep / "study.html").is_file()
    for name in ("iou", "robustness", "rings", "conditions", "closed_loop", "correlation",
                 "dose_response", "cell_correlations", "surrogate_validation", "surrogate_validation_all"):  # fmt: skip
        for ext in ("md", "csv", "tex"):
            assert (rep / "tables" / f"{name}.{ext}").is_file(), f"{name}.{ext}"
    page = (rep / "study.md").read_text()
    for title in ("## Open loop", "## Closed-loop dose-response", "## Open-loop IoU vs driving across cells", "## Surrogate validation"):
        assert title in page
    assert "measured:tiny:night@3" in page and "tiny-night@3" in page and "achieved (held-out)" in page
    assert "night" in (rep / "tables" / "iou.md").read_text()


def test_rerun_without_resume_is_refused(study: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*TINY, "--out", str(study)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "already holds a study" in line and "--resume" in line


def test_resume_of_a_finished_study_runs_nothing(study: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = {s: (study / s / "stage.json").read_text() for s in STAGES}
    t0 = time.perf_counter()
    assert main([*TINY, "--out", str(study), "--resume"]) == 0
    assert time.perf_counter() - t0 < 30
    out = capsys.readouterr().out
    assert all(f"{s}: finished earlier" in out for s in STAGES) and "$ python -m" not in out
    assert {s: (study / s / "stage.json").read_text() for s in STAGES} == before
    rec = json.loads((study / "study.json").read_text())
    assert rec["complete"] and all(rec["stages"][s]["skipped"] for s in STAGES)


@pytest.mark.parametrize(("change", "option"), [(["--seeds", "2"], "--seeds"), (["--severity", "5"], "--severity"),
                                                (["--duration-s", "9"], "--duration-s")])  # fmt: skip
def test_resume_with_another_option_is_refused(study: Path, capsys: pytest.CaptureFixture[str], change: list[str], option: str) -> None:
    before = (study / "study.json").read_text()
    assert main([*TINY, *change, "--out", str(study), "--resume"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert option in line and "differs" in line
    assert (study / "study.json").read_text() == before


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--model", "no-such-model"], "unknown"),
        (["--model", "tiny", "--severity", "7"], "1 to 5"),
        (["--model", "tiny", "--corruption", "no_such_corruption"], "--corruption"),
        (["--model", "tiny", "--frames", "4"], "at least 8"),
        (["--model", "tiny", "--scenarios", "no_such_scenario"], "--scenarios"),
        (["--model", "tiny", "--seeds", "0"], "--seeds"),
        (["--model", "tiny", "--frames", "many"], "--frames"),
        (["--model", "tiny,tiny-camera-only"], "one model"),
        (["--model", "tiny", "--model-arg", "gain=2"], "preset"),
        (["--model", "examples/no_such_file.py:build"], "does not exist"),
        (["--model", "no_such_package.mod:build"], "no_such_package"),
    ],
)
def test_bad_input_is_one_line_before_any_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str) -> None:
    out = tmp_path / "study"
    assert main([*args, "--out", str(out)]) == 2
    assert needle in _one_line(capsys.readouterr().err)
    assert not out.exists()


def test_a_failed_stage_names_itself_and_its_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "study"
    assert main(["--model", f"{EXAMPLE}:no_such_factory", "--out", str(out)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "stage open_loop failed with exit code 2" in line and str(out / "open_loop" / "log.txt") in line
    assert json.loads((out / "open_loop" / "stage.json").read_text())["exit_code"] == 2
    assert not (out / "profiles").exists()


def test_a_plugin_model_gets_the_whole_study(tmp_path: Path) -> None:
    """The numpy example model (not BEVCar, two channels) with a factory argument, through every stage."""
    out = tmp_path / "plugin"
    args = ["--model", f"{EXAMPLE}:build", "--model-arg", "gain=2", *TINY[2:], "--out", str(out)]
    assert main(args) == 0
    run = json.loads((out / "open_loop" / "run.json").read_text())
    assert run["model_args"] == {"gain": "2"}
    profiles = json.loads((out / "profiles" / "surrogate_profiles.json").read_text())["profiles"]
    assert sorted(profiles) == ["measured:radar-splat:clean", "measured:radar-splat:night@3"]
    assert "radar-splat-night@3" in (out / "report" / "study.md").read_text()
