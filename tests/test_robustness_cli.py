"""The main job end to end on a few simulator frames: tables, records, resume after a real kill
and after a torn record line, sharded evaluation merged by --resume, determinism and one-line
errors with exit code 2."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevcontract import records
from bevcar.eval_frames import DEFAULT_CONDITIONS, DEFAULT_FRAMES, DEFAULT_SCENARIOS
from bevcar.network.checkpoint import shipped_weights
from bevcar.provenance import sha256_file
from bevcar.robustness import main, parse_args
from reports.build import build_report
from reports.loaders import RobustnessRun, load_robustness
from reports.qualitative import qualitative_panels
from scenarios import load_scenario
from sim.frame_source import EVAL_SEED_OFFSET
from sim.tools.render import main as render_main

ARGS = ["--corruption", "night,radar_dropout", "--severity", "3", "--frames", "2", "--scenarios", "highway"]


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "bevcar.robustness", *ARGS, "--out", str(out), *extra]


def _results(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())["results"]


def _record_sums(out: Path) -> dict:
    recs = {}
    for path in out.glob("records*.jsonl"):
        for line in path.read_text().splitlines():
            r = json.loads(line)
            recs[(r["run"], r["frame_index"])] = r["sums"]
    return recs


def _run(out: Path, *extra: str) -> None:
    """One CLI run in a fresh process, as a user runs it."""
    subprocess.run(_cli(out, *extra), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ref")
    _run(out)
    return out


def test_outputs_and_records(reference_run: Path) -> None:
    for ext in ("json", "md", "csv", "tex"):
        assert (reference_run / f"summary.{ext}").stat().st_size > 0
    recs = [json.loads(line) for line in (reference_run / "records.jsonl").read_text().splitlines()]
    assert len(recs) == 2 * 3  # 2 frames x (clean, night@3, radar_dropout@3)
    res = _results(reference_run)["tiny"]
    assert set(res) == {"clean", "night@3", "radar_dropout@3"}
    assert all(r["n_frames"] == 2 for r in res.values())
    # Radar-only corruptions reuse the clean image features: 2 encodes for clean+radar, 2 for night.
    assert json.loads((reference_run / "speed.json").read_text()) == {"forwards": 6, "image_encodes": 4, "reused_outputs": 0}
    assert "\\toprule" in (reference_run / "summary.tex").read_text()


def test_same_seed_same_numbers(reference_run: Path, tmp_path: Path) -> None:
    _run(tmp_path)
    ref, got = _record_sums(reference_run), _record_sums(tmp_path)
    assert [k for k in ref if ref[k] != got.get(k)] == []
    assert _results(tmp_path) == _results(reference_run)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_resume_after_kill_gives_same_summary(reference_run: Path, tmp_path: Path, sig: int) -> None:
    proc = subprocess.Popen(_cli(tmp_path), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    records = tmp_path / "records.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if records.is_file() and records.read_text().count("\n") >= 3:  # first frame done
            break
        time.sleep(0.2)
    assert proc.poll() is None, "run finished before it could be killed; use more frames"
    os.kill(proc.pid, sig)
    _, err = proc.communicate()
    if sig == signal.SIGINT:  # Ctrl-C: one line, no traceback, exit 130
        assert proc.returncode == 130 and "Traceback" not in err, err
        assert [ln for ln in err.splitlines() if "interrupted (SIGINT)" in ln], err
    n_before = records.read_text().count("\n")
    assert 3 <= n_before < 6
    _run(tmp_path, "--resume")
    assert records.read_text().count("\n") == 6  # finished frames were not redone
    ref, got = _record_sums(reference_run), _record_sums(tmp_path)
    assert [k for k in ref if ref[k] != got.get(k)] == []
    assert _results(tmp_path) == _results(reference_run)


def test_resume_redoes_a_torn_last_record(reference_run: Path, tmp_path: Path) -> None:
    """A last line that is complete JSON but lacks its newline was cut by a kill: it is not
    counted as done, so --resume cuts it, computes that record again and completes the summary."""
    for name in ("run.json", "records.jsonl"):
        shutil.copy(reference_run / name, tmp_path / name)
    records = tmp_path / "records.jsonl"
    data = records.read_bytes()
    torn = json.loads(data.splitlines()[-1])
    records.write_bytes(data[:-1])
    res = subprocess.run(_cli(tmp_path, "--resume"), capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert "torn last line" in res.stdout
    lines = records.read_text().splitlines(keepends=True)
    assert len(lines) == 6 and all(ln.endswith("\n") for ln in lines)
    redone = [r for r in map(json.loads, lines) if (r["model"], r["run"]) == (torn["model"], torn["run"])]
    assert sorted(r["frame_index"] for r in redone) == [0, 1]  # the torn record, once
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] and summary["results"] == _results(reference_run)


@pytest.mark.parametrize(
    ("field", "value"), [("frame_index", 7), ("frame_index", -1), ("run", "fog@3"), ("model", "tiny-camera-only")]
)
def test_resume_refuses_a_record_outside_the_run(reference_run: Path, tmp_path: Path, field: str, value: object) -> None:
    """A record for a frame, run or model the run does not hold is refused, never counted."""
    for name in ("run.json", "records.jsonl"):
        shutil.copy(reference_run / name, tmp_path / name)
    records = tmp_path / "records.jsonl"
    extra = {**json.loads(records.read_text().splitlines()[0]), field: value}
    before = records.read_text() + json.dumps(extra) + "\n"
    records.write_text(before)
    res = subprocess.run(_cli(tmp_path, "--resume"), capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "outside this run" in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert records.read_text() == before and not (tmp_path / "summary.json").exists()


def test_two_shards_merge_to_the_same_summary(reference_run: Path, tmp_path: Path) -> None:
    procs = [subprocess.Popen(_cli(tmp_path, "--shard", f"{k}/2"), stdout=subprocess.DEVNULL) for k in (0, 1)]
    assert [p.wait() for p in procs] == [0, 0]
    _run(tmp_path, "--resume")
    ref, got = _record_sums(reference_run), _record_sums(tmp_path)
    assert [k for k in ref if ref[k] != got.get(k)] == []
    assert _results(tmp_path) == _results(reference_run)


def test_jobs_runs_shard_processes_and_merges_to_the_same_numbers(reference_run: Path, tmp_path: Path) -> None:
    p = subprocess.run(_cli(tmp_path, "--jobs", "2"), capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in tmp_path.glob("records*.jsonl")) == ["records-0-of-2.jsonl", "records-1-of-2.jsonl"]
    assert _record_sums(tmp_path) == _record_sums(reference_run)
    assert _results(tmp_path) == _results(reference_run)
    assert (tmp_path / "summary.md").is_file()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--corruption", "nigth"], "nigth"),
        (["--severity", "7"], "severities run from 1 to 5"),
        (["--model", "bevcar-vit"], "unknown"),
        (["--data", "nuscenes", "--dataroot", "/nonexistent-dataroot"], "not a folder"),
        (["--data", "nuscenes", "--dataroot", "."], "version 'v1.0-trainval' not found"),
        (["--scenarios", "no_such_scenario"], "no_such_scenario"),
        (["--checkpoint", "missing.pt"], "does not exist"),
        (["--out", "/proc/forbidden-out"], "not writable"),
        (["--jobs", "0"], "--jobs 0"),
        (["--jobs", "2", "--shard", "0/2"], "drop --shard"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(extra: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    argv = ["--out", str(tmp_path), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m bevcar.robustness: error:") and message in err and "\n" not in err


def test_the_default_run_spans_scenarios_and_conditions() -> None:
    """Without options the main job evaluates DEFAULT_FRAMES simulator frames over every default
    scenario in day, rain and night, in numbers that give each condition frames of its own."""
    src = parse_args(["--corruption", "night"]).source
    assert (src.data, src.frames, src.scenarios, src.conditions) == ("sim", DEFAULT_FRAMES, DEFAULT_SCENARIOS, DEFAULT_CONDITIONS)
    assert set(DEFAULT_CONDITIONS) == {"day", "rain", "night"}
    episodes = range(DEFAULT_FRAMES)  # one frame per episode; episode e renders cycle[(e // S) % C]
    seen = {DEFAULT_CONDITIONS[(e // len(DEFAULT_SCENARIOS)) % len(DEFAULT_CONDITIONS)] for e in episodes}
    assert seen == set(DEFAULT_CONDITIONS)


def test_default_scenarios_are_spread_and_recorded(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The default job takes frames from every scenario and several episodes, and the summary,
    run.json and the table caption say exactly what was evaluated and with which weights."""
    out = tmp_path / "run"
    assert main(["--corruption", "radar_dropout", "--severity", "1", "--frames", "5", "--out", str(out)]) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    ev = summary["evaluated"]
    # one frame per episode, episodes through the scenarios in turn; the first pass is by day
    # (each scenario meets each condition in turn)
    assert ev["frames"] == 5 and ev["conditions"] == {"day": 5}
    per = {name: (g["frames"], g["episode_seeds"]) for name, g in ev["scenarios"].items()}
    offset = EVAL_SEED_OFFSET
    assert per == {name: (1, [offset + e]) for e, name in enumerate(DEFAULT_SCENARIOS[:5])}
    assert summary["args"]["scenarios"] == list(DEFAULT_SCENARIOS)
    sha = sha256_file(shipped_weights("tiny"))
    for prov in (summary["weights"]["tiny"], json.loads((out / "run.json").read_text())["provenance"]["tiny"]):
        assert prov["sha256"] == sha and prov["weights"] == "tiny.pt" and prov["trained"] and prov["preset"] == "tiny"
        assert prov["training"]["note"]  # training provenance from the checkpoint
    caption = (out / "summary.md").read_text()
    assert f"sha256 {sha[:12]}" in caption and "urban_grid 1 (episode seeds 100000)" in caption


def test_camera_only_model_reuses_its_clean_output_under_radar_corruptions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A model without radar cannot see a radar corruption: one forward per frame serves both runs,
    and the radar runs' records equal the clean ones (a camera corruption still runs its own)."""
    out = tmp_path / "run"
    argv = ["--model", "tiny-camera-only", "--corruption", "radar_dropout,radar_ghosts,night", "--severity", "3",
            "--frames", "2", "--scenarios", "highway", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    speed = json.loads((out / "speed.json").read_text())
    assert speed == {"forwards": 4, "image_encodes": 4, "reused_outputs": 4}  # 2 frames x (clean, night)
    sums = _record_sums(out)
    for i in (0, 1):
        assert sums[("radar_dropout@3", i)] == sums[("clean", i)] == sums[("radar_ghosts@3", i)]
        assert sums[("night@3", i)] != sums[("clean", i)]


def test_second_process_on_the_same_out_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "locked"

    def no_load(*args: object, **kwargs: object) -> None:
        raise AssertionError("the model was loaded before the lock was checked")

    monkeypatch.setattr("bevcar.models.registry.load", no_load)
    with records.RunLock(out):  # another process computing into --out
        assert main([*ARGS, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "is in use by pid" in err and "--out" in err and "\n" not in err
    assert not list(out.glob("records*.jsonl"))


def test_report_names_the_weights_and_never_reruns_other_weights(reference_run: Path, tmp_path: Path) -> None:
    run = load_robustness(reference_run)
    sha = sha256_file(shipped_weights("tiny"))
    assert run.weights["tiny"]["sha256"] == sha
    index = build_report([reference_run], tmp_path / "report", qualitative=False, episode=False)
    captions = [(tmp_path / "report" / "tables" / f"{t}.md").read_text() for t in ("iou", "rings", "conditions")]
    assert all(f"sha256 {sha[:12]}" in c for c in captions)
    assert f"sha256 {sha[:12]}" in index.with_suffix(".md").read_text()
    # a run whose recorded weights are not the ones installed here is not re-run
    other = dict(run.weights["tiny"], sha256="0" * 64)
    pair = RobustnessRun(
        reference_run, run.args, {"tiny": {}, "tiny-camera-only": {}}, {}, True, "records",
        weights={"tiny": other, "tiny-camera-only": other},
    )  # fmt: skip
    path, note = qualitative_panels(pair, tmp_path / "q.png")
    assert path is None and "sha256" in note and not (tmp_path / "q.png").exists()


def test_any_sumo_network_with_net(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--net FILE.net.xml``: random traffic and a random ego route on a network no scenario names,
    for the main job and for sim.tools.render."""
    net = tmp_path / "my_map.net.xml"
    shutil.copy(load_scenario("highway").net_file(), net)
    out = tmp_path / "run"
    argv = ["--net", str(net), "--frames", "1", "--corruption", "radar_dropout", "--severity", "1", "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["args"]["scenarios"] == [str(net.resolve())]
    assert [Path(k).name for k in summary["evaluated"]["scenarios"]] == ["my_map"]
    assert render_main(["--net", str(net), "--steps", "1", "--out", str(tmp_path / "png")]) == 0
    assert (tmp_path / "png" / "step_0000.png").stat().st_size > 0
    capsys.readouterr()


def test_mce_against_a_baseline_run_has_a_paired_interval(reference_run: Path, tmp_path: Path) -> None:
    """--baseline: the mCE against a run of the same frames, with an interval from the baseline's
    records. Against the same model the mCE is 100 and, the scenes drawn once for both runs,
    so is every replicate: [100.0, 100.0] (unpaired draws would spread it)."""
    out = tmp_path / "with-baseline"
    proc = subprocess.run(_cli(out, "--baseline", str(reference_run / "summary.json")), check=True, capture_output=True, text=True)
    for metric in ("vehicle_iou", "map_miou"):
        block = json.loads((out / "summary.json").read_text())["robustness"]["tiny"][metric]
        assert block["mCE"] == pytest.approx(100.0) and block["mCE_ci"] == pytest.approx([100.0, 100.0])
        assert block["mRR_ci"][0] <= block["mRR"] <= block["mRR_ci"][1]
    assert "mCE 100.0 [100.0, 100.0]" in proc.stdout
