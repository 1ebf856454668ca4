"""Closed-loop suites: CLI errors, episode records, resume after a kill, fault isolation, Ray."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevcar.contract import records
from bevcar.suite import PROG, EpisodeSpec, main, run_suite

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = (
    "scenario", "seed", "perception", "model", "corruption", "severity", "status", "reason",
    "route_completion", "driving_score", "cls", "ep", "collision", "collision_at_fault", "min_ttc_s",
    "phantom_events", "missed_events", "iou_vehicle", "iou_vehicle_0-20m", "iou_vehicle_20-35m",
    "iou_vehicle_35-50m", "iou_corridor", "iou_map",
)


def read_episodes(path: Path) -> list[dict]:
    return records.read(path).records


def _suite_file(tmp_path: Path, scenarios: list[str], seeds: list[int]) -> Path:
    p = tmp_path / "mini.yaml"
    p.write_text(json.dumps({"name": "mini", "scenarios": scenarios, "seeds": seeds}))
    return p


@pytest.mark.parametrize(
    "argv",
    [
        ["default", "--perception", "lidar", "--out", "x"],
        ["no_such_suite", "--out", "x"],
        ["default", "--perception", "surrogate", "--corruption", "fog", "--out", "x"],
        ["default", "--seeds", "0", "--out", "x"],
        ["default", "--executor", "slurm", "--out", "x"],
        ["default"],
        ["default", "--seeds", "three", "--out", "x"],
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{PROG}: error:") and "\n" not in err


def test_suite_records_schema_and_summary(tmp_path: Path) -> None:
    suite = _suite_file(tmp_path, ["stopped_vehicle"], [0])
    out = tmp_path / "out"
    assert main([str(suite), "--perception", "surrogate", "--corruption", "night", "--severity", "3", "--duration-s", "4", "--out", str(out)]) == 0
    recs = read_episodes(out / "episodes.jsonl")
    assert [r["perception"] for r in recs] == ["oracle", "surrogate"]  # oracle reference first (CRN)
    for r in recs:
        assert r["status"] == "ok", r["reason"]
        for k in SCHEMA:
            assert k in r, k
    assert recs[1]["corruption"] == "night" and recs[1]["model"] == "surrogate:bevcar:night"
    assert 0.0 < recs[1]["ep"] <= 1.0
    for ext in ("md", "csv", "tex", "json"):
        assert (out / f"summary.{ext}").is_file()
    rows = json.loads((out / "summary.json").read_text())
    assert [r["perception"] for r in rows] == ["oracle", "surrogate"]


def test_fault_in_one_episode_is_recorded_and_the_suite_goes_on(tmp_path: Path) -> None:
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: broken\nnetwork: {file: missing.net.xml}\nduration_s: 5\n")
    specs = [EpisodeSpec(str(bad), 0), EpisodeSpec("stopped_vehicle", 0, duration_s=2.0)]
    run_suite(specs, tmp_path / "o", log=lambda *_: None)
    recs = read_episodes(tmp_path / "o" / "episodes.jsonl")
    assert recs[0]["status"] == "failed" and recs[0]["reason"]
    assert recs[1]["status"] == "ok"


def test_resume_after_kill_gives_the_same_summary(tmp_path: Path) -> None:
    suite = _suite_file(tmp_path, ["stopped_vehicle", "highway"], [0, 1, 2])
    args = [str(suite), "--perception", "oracle", "--duration-s", "8"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "bevcar.suite", *args, "--out", str(killed)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    path = killed / "episodes.jsonl"
    while time.time() < deadline and not (path.is_file() and len(read_episodes(path)) >= 1):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(read_episodes(path))
    assert 1 <= n_before < 6, "kill must land mid-suite"
    assert main([*args, "--out", str(killed), "--resume"]) == 0
    recs = read_episodes(path)
    assert len({(r["scenario"], r["seed"]) for r in recs}) == 6
    fresh = tmp_path / "fresh"
    assert main([*args, "--out", str(fresh)]) == 0
    assert (killed / "summary.json").read_text() == (fresh / "summary.json").read_text()


def test_ray_executor_runs_episodes_in_worker_processes(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    suite = _suite_file(tmp_path, ["stopped_vehicle"], [0, 1])
    out = tmp_path / "ray"
    assert main([str(suite), "--perception", "oracle", "--duration-s", "2", "--executor", "ray", "--workers", "2", "--out", str(out)]) == 0
    recs = read_episodes(out / "episodes.jsonl")
    assert sorted(r["seed"] for r in recs) == [0, 1]
    assert all(r["status"] == "ok" for r in recs)


# --- sweeps, bad input, exit codes -----------------------------------------------------------------


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "extra", "needle"),
    [
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: []\n", [], "no seeds"),
        ("name: s\nscenarios: [no_such_scenario]\nseeds: [0]\n", [], "no_such_scenario"),
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: [0]\n", ["--perception", "surrogate", "--profile", "paper:nope"], "paper:nope"),
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: [0]\ncells:\n  - {name: a, perception: surrogate, profile: measured:x:y}\n", [], "measured:x:y"),
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: [0]\ncells:\n  - {name: a, perception: oracle, vehicle_eror: 2}\n", [], "vehicle_eror"),
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: [0]\ncells:\n  - {name: a}\n  - {name: a}\n", [], "unique"),
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: [0]\ncells:\n  - {name: a}\n", ["--cells", "b"], "'b'"),
        ("name: s\nscenarios: [stopped_vehicle]\nseeds: [0]\n", ["--perception", "surrogate", "--degrade", "vehicle=x"], "degradation"),
    ],
)
def test_bad_suite_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, extra: list[str], needle: str) -> None:
    suite = _write(tmp_path, "s.yaml", text)
    assert main([str(suite), *extra, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{PROG}: error:") and "\n" not in err and needle in err, err
    assert not (tmp_path / "o" / "episodes.jsonl").exists()  # refused before any episode ran


def test_failed_episodes_exit_1_and_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nets = ROOT / "scenarios" / "nets"
    broken = _write(
        tmp_path, "broken.yaml",
        f"name: broken\nnetwork:\n  plain: {{nodes: {nets / 'highway.nod.xml'}, edges: {nets / 'highway.edg.xml'}}}\n"
        "ego: {route: [AB, BC]}\ndemand:\n  flows:\n    - {from: AB, to: NO_SUCH_EDGE, vehs_per_hour: 100}\nduration_s: 5\n",
    )
    # the suite loads scenarios unvalidated; the episode fails when it builds its world
    suite = _write(tmp_path, "s.yaml", f"name: s\nscenarios: [{broken}]\nseeds: [0, 1]\n")
    assert main([str(suite), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "2 episode(s) failed" in err and "seed 0" in err and "seed 1" in err


def test_sweep_runs_every_cell_shares_the_oracle_and_resumes(tmp_path: Path) -> None:
    suite = _write(
        tmp_path, "sweep.yaml",
        "name: s\nscenarios: [stopped_vehicle]\nseeds: [0, 1]\nduration_s: 3\niou_every: 5\ncells:\n"
        "  - {name: oracle, perception: oracle}\n"
        "  - {name: good, perception: surrogate, profile: 'paper:bevcar', vehicle_error: 0.25}\n"
        "  - {name: poor, perception: surrogate, profile: 'paper:bevcar', vehicle_error: 3}\n",
    )
    out = tmp_path / "o"
    assert main([str(suite), "--out", str(out), "--cells", "oracle,good"]) == 0
    recs = read_episodes(out / "episodes.jsonl")
    # seed-major (a sweep stopped early holds about as many episodes per cell), each seed's oracle first
    assert [(r["cell"], r["seed"]) for r in recs] == [("oracle", 0), ("good", 0), ("oracle", 1), ("good", 1)]
    assert main([str(suite), "--out", str(out), "--resume"]) == 0
    recs = read_episodes(out / "episodes.jsonl")
    # the oracle runs once per (scenario, seed) for all cells: resume added only the 'poor' cell
    assert [(r["cell"], r["seed"]) for r in recs[4:]] == [("poor", 0), ("poor", 1)]
    assert all(r["status"] == "ok" and r["horizon_s"] == 3.0 for r in recs)
    assert recs[4]["model"] == "surrogate:paper:bevcar:day:veh3"
    assert all(0 < r["iou_frames"] <= 7 for r in recs)  # 30 steps, IoU on every 5th frame
    rows = {r["cell"]: r for r in json.loads((out / "summary.json").read_text())}
    assert set(rows) == {"oracle", "good", "poor"}
    assert rows["good"]["iou_vehicle"] > rows["poor"]["iou_vehicle"]
    for k in ("driving_score_ci", "collisions_per_1000km_ci", "missed_per_km_ci", "iou_vehicle_dataset"):
        assert k in rows["good"], k
    assert "bootstrap" in (out / "summary.md").read_text() and "Poisson" in (out / "summary.md").read_text()
