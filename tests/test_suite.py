"""Closed-loop suites: CLI errors, episode records, resume after a kill, fault isolation, Ray."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bevcontract import records
from bevcar.episodes.cells import build_specs, check_specs
from bevcar.episodes.episode import run_episode
from bevcar.episodes.runner import run_suite
from bevcar.episodes.spec import EpisodeSpec
from bevcar.episodes.summary import summarize, write_by_scenario
from bevcar.suite import PROG, _parser, main
from scenarios import SUITE_DIR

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
    for name in ("dose_response.md", "cell_correlations.json", "driving_vs_iou.png"):
        assert (out / name).is_file(), name
    before = (out / "summary.json").read_text()
    (out / "summary.json").unlink()
    assert main([str(suite), "--out", str(out), "--report-only"]) == 0  # rebuilt from the records alone
    assert (out / "summary.json").read_text() == before


# --- cell aggregates, intervals, correlations, the dose --------------------------------------------


def _ep(**kw: float) -> dict:
    base = {"status": "ok", "perception": "surrogate", "driving_score": 50.0, "route_completion": 60.0, "success": 0,
            "collision": 0, "collision_at_fault": 0, "phantom_events": 0, "missed_events": 0, "distance_km": 0.5}
    return {**base, **kw}


def test_cell_rates_have_exact_poisson_intervals() -> None:
    from metrics.driving import aggregate

    zero = aggregate([_ep(), _ep(), _ep(), _ep()])  # 0 collisions over 2 km
    assert zero["collisions_per_1000km"] == 0.0
    lo, hi = zero["collisions_per_1000km_ci"]
    # Garwood at k = 0: upper bound -ln(0.025) = 3.689 events, over 2 km -> 1844 per 1000 km
    assert lo == 0.0 and hi == pytest.approx(1000 * 3.6889 / 2.0, rel=1e-3)
    three = aggregate([_ep(collision=1, collision_at_fault=1, distance_km=0.5)] * 3)  # 3 over 1.5 km
    assert three["collisions_per_1000km"] == pytest.approx(2000.0)
    lo, hi = three["at_fault_per_1000km_ci"]
    # textbook exact 95 % limits for k = 3 events: 0.619 and 8.767
    assert lo == pytest.approx(1000 * 0.6187 / 1.5, rel=1e-3) and hi == pytest.approx(1000 * 8.7673 / 1.5, rel=1e-3)
    ds_lo, ds_hi = aggregate([_ep(driving_score=v) for v in (10.0, 90.0, 50.0, 30.0, 70.0)])["driving_score_ci"]
    assert 10.0 < ds_lo < 50.0 < ds_hi < 90.0


def test_cell_dataset_iou_sums_counts_before_the_ratio() -> None:
    from metrics.driving import aggregate

    row = aggregate([_ep(iou_vehicle_i=30, iou_vehicle_u=60, iou_vehicle=50.0), _ep(iou_vehicle_i=10, iou_vehicle_u=40, iou_vehicle=25.0)])
    assert row["iou_vehicle_dataset"] == pytest.approx(40.0, abs=1e-3)  # 40 / 100, not the mean 37.5
    assert row["iou_vehicle"] == pytest.approx(37.5)
    assert "iou_vehicle_dataset" not in aggregate([_ep(perception="oracle")])


def test_cell_correlations_rank_cells_and_leave_the_oracle_out() -> None:
    from metrics.driving import cell_correlations

    rows = [{"perception": "surrogate", "ok": 10, "iou_vehicle": x, "driving_score": 20 + x / 2, "missed_per_km": 5 - x / 30}
            for x in (20.0, 35.0, 50.0, 65.0, 90.0)]
    rows.append({"perception": "oracle", "ok": 10, "iou_vehicle": 100.0, "driving_score": 0.0, "missed_per_km": 9.0})
    out = {(c["open_loop"], c["driving"]): c for c in cell_correlations(rows, ("iou_vehicle",), ("driving_score", "missed_per_km"))}
    ds = out[("iou_vehicle", "driving_score")]
    assert ds["cells"] == 5 and ds["spearman"] == pytest.approx(1.0) and ds["kendall"] == pytest.approx(1.0)
    assert out[("iou_vehicle", "missed_per_km")]["spearman"] == pytest.approx(-1.0)


def _synthetic_target() -> "BEVTarget":
    from bevcontract import BEVTarget

    veh = np.zeros((200, 200), np.uint8)
    for r, c in ((110, 100), (130, 96), (150, 104), (170, 100), (60, 100), (40, 110), (125, 60), (85, 140)):
        veh[r - 4 : r + 5, c - 2 : c + 2] = 1
    m = np.zeros((7, 200, 200), np.uint8)
    m[0, :, 85:115] = 1  # a straight road: drivable area
    m[6, :, 99:101] = 1  # and its lane divider
    return BEVTarget(vehicle=veh, map=m, valid=np.ones_like(veh), visibility=veh * 4)


def test_degrade_grades_vehicle_iou_and_map_iou_separately() -> None:
    from bevcar.episodes.perception import degrade_params
    from metrics.iou import IoUAccumulator
    from sim.closedloop.surrogate import SurrogatePEM, load_params

    target = _synthetic_target()
    base = load_params("paper:bevcar", "day")

    def iou(vehicle_error: float, map_error: float) -> tuple[float, float]:
        pem = SurrogatePEM(degrade_params(base, vehicle_error, map_error))
        pem.reset(np.random.default_rng(7))
        acc = IoUAccumulator()
        for _ in range(60):
            acc.update(pem.apply(target), target, "day")
        res = acc.result()
        return float(res["vehicle_iou"]), float(res["map_miou"])

    veh = [iou(e, 1.0)[0] for e in (0.0, 0.25, 1.0, 2.0, 3.0)]
    assert veh[0] == pytest.approx(100.0, abs=1e-3)  # no vehicle error at all
    assert all(a > b for a, b in zip(veh, veh[1:])), veh
    maps = [iou(1.0, e) for e in (1.0, 2.0, 4.0)]
    assert all(a[1] > b[1] for a, b in zip(maps, maps[1:])), maps
    assert len({m[0] for m in maps}) == 1  # map dose leaves the vehicles untouched (separate streams)


def test_degrade_scales_the_false_positives_of_measured_profiles() -> None:
    """A measured profile's phantoms and blob growth are vehicle errors too: the dose scales them."""
    from bevcar.episodes.perception import degrade_params
    from metrics.iou import IoUAccumulator
    from sim.closedloop.surrogate import SurrogatePEM, load_params

    target = _synthetic_target()
    base = load_params("measured:tiny:clean")
    assert "phantoms" in base and base["grow_cells"] > 0

    def fp_cells(vehicle_error: float) -> float:
        pem = SurrogatePEM(degrade_params(base, vehicle_error))
        pem.reset(np.random.default_rng(3))
        acc = IoUAccumulator()
        for _ in range(30):
            acc.update(pem.apply(target), target, "day")
        s = acc.sums()["all"]
        return (s["vehicle_predicted"][0] - s["vehicle_intersections"][0]) / s["n_frames"]

    fp = [fp_cells(e) for e in (0.0, 0.5, 1.0, 2.0)]
    assert fp[0] == 0.0  # perfect vehicles: no phantom, no spill
    assert all(a < b for a, b in zip(fp, fp[1:])), fp


def test_by_scenario_table_splits_each_cell_without_losing_episodes(tmp_path: Path) -> None:
    """The per-scenario rows of a cell hold its episodes exactly once, each with its own scenario's
    numbers (the per-scenario oracle table is the suite's own output, not a side script)."""
    recs = records.read(Path(__file__).parent / "fixtures" / "reports" / "suite" / "episodes.jsonl").records
    pooled = {r["cell"]: r for r in summarize(recs)}
    split = summarize(recs, by_scenario=True)
    assert {r["scenario"] for r in split} == {r["scenario"] for r in recs}
    for cell, row in pooled.items():
        assert sum(r["ok"] for r in split if r["cell"] == cell) == row["ok"]
    one = split[0]
    mine = [r for r in recs if r["scenario"] == one["scenario"] and r["perception"] == one["perception"]
            and r["status"] == "ok" and str(r.get("model", "")) == one["model"] and r["corruption"] == one["corruption"]]
    assert one["ok"] == len(mine)
    assert one["driving_score"] == pytest.approx(float(np.mean([r["driving_score"] for r in mine])))
    write_by_scenario(recs, tmp_path)
    md = (tmp_path / "by_scenario.md").read_text()
    assert "Per cell and scenario" in md and all(s in md for s in {r["scenario"] for r in recs})
    assert (tmp_path / "by_scenario.csv").is_file() and (tmp_path / "by_scenario.tex").is_file()


@pytest.mark.parametrize("suite", sorted(p.stem for p in SUITE_DIR.glob("*.yaml")))
def test_every_shipped_suite_builds_with_the_shipped_profiles(suite: str, tmp_path: Path) -> None:
    """A shipped suite must run as is: its scenarios, cells and profiles resolve before any episode."""
    specs = build_specs(_parser().parse_args([suite, "--out", str(tmp_path)]))
    assert specs and len({s.label for s in specs}) >= 1
    check_specs(specs)


@pytest.mark.parametrize(
    ("scenario", "seed"),
    [
        ("a10_motorway", 1),  # a car on the overpass at 310 m read as a lateral crash
        ("highway-env:intersection", 8),  # highway-env's own vehicles gridlocked the junction
        ("braunschweig_fokr", 0),  # queued behind the released car and gave way: timed out
        ("unprotected_turn", 11),  # a pedestrian on the crossing, which BEVCar does not segment
    ],
)
def test_oracle_finishes_the_episodes_that_used_to_fail(scenario: str, seed: int) -> None:
    """Regressions of the oracle table: each of these ended in failure although the driver made
    no mistake (analysis in docs/scenarios.md, "Oracle failures and their causes")."""
    rec = run_episode(EpisodeSpec(scenario=scenario, seed=seed, perception="oracle"))
    assert rec["status"] == "ok" and rec["end_reason"] == "success", rec["end_reason"]
    assert rec["collision"] == 0


def test_the_first_episode_of_each_cell_keeps_snapshots_the_report_draws(tmp_path: Path) -> None:
    """Network perception renders cameras, so its snapshots hold the camera as perceived; the
    report draws its strip from them, and a resumed run does not record twice."""
    from reports.build import build_report
    from reports.episode import pick_episode, recorded_episodes
    from sim.closedloop.snapshots import SNAPSHOT_EVERY_S

    suite = _suite_file(tmp_path, ["stopped_vehicle"], [0, 1])
    out = tmp_path / "out"
    argv = [str(suite), "--perception", "network", "--corruption", "night", "--severity", "5",
            "--duration-s", "3", "--perception-every", "5", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    files = sorted(p.name for p in (out / "episode_frames").glob("*.npz"))
    assert len(files) == 2 and any(f.startswith("oracle__stopped_vehicle__seed0") for f in files), files
    recs = read_episodes(out / "episodes.jsonl")
    assert all("_snapshots" not in r for r in recs) and len(recs) == 4
    eps = recorded_episodes([out])
    net = next(e for e in eps if e.episode["perception"] == "network")
    dt = 0.1
    steps = next(r for r in recs if r["perception"] == "network" and r["seed"] == 0)["steps"]
    assert len(net.snapshots) == -(-steps // round(SNAPSHOT_EVERY_S / dt))
    s0 = net.snapshots[0]
    assert s0.camera is not None and s0.camera.dtype == np.uint8 and s0.camera.shape[2] == 3
    assert s0.perceived.shape == s0.truth.shape == (2, 200, 200) and s0.truth.dtype == bool
    assert 0.0 <= s0.perceived.min() and s0.perceived.max() <= 1.0 and s0.truth.any()
    assert s0.reason and s0.oracle_reason  # the planner terms that set the accelerations
    oracle = next(e for e in eps if e.episode["perception"] == "oracle")
    assert oracle.snapshots[0].camera is None  # the oracle renders no camera
    assert pick_episode(eps).episode["perception"] == "network"  # a non-oracle episode before the oracle
    before = {p: p.stat().st_mtime_ns for p in (out / "episode_frames").glob("*.npz")}
    assert main([*argv, "--resume"]) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "episode_frames").glob("*.npz")} == before
    report = tmp_path / "report"
    build_report([out], report, qualitative=False)
    md = (report / "index.md").read_text()
    assert "Closed-loop episode" in md and "stopped_vehicle seed 0" in md
    for ext in ("png", "pdf", "svg"):
        assert (report / "figures" / f"episode_strip.{ext}").stat().st_size > 1000
    from PIL import Image

    assert Image.open(report / "figures" / "episode.gif").n_frames == len(net.snapshots)
