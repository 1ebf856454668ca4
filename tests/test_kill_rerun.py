"""A writing job killed mid-run leaves nothing that looks finished, its rerun resumes or starts
cleanly, and no other run's files change (the robustness, suite and corruptions-export kills are
in their own test files; these are the simulator's nuScenes export and the report)."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

FIX = Path(__file__).parent / "fixtures" / "reports"


def _tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def _kill_when(cmd: list[str], ready: object, timeout_s: float = 240.0) -> None:
    """Start ``cmd``, SIGKILL it as soon as ``ready()`` holds (it must not have finished by then)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None and not ready():  # type: ignore[operator]
        time.sleep(0.05)
    assert proc.poll() is None, "the job finished before it could be killed; give it more work"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def test_killed_nuscenes_export_is_not_loadable_and_the_rerun_completes(tmp_path: Path) -> None:
    from nuscenes.nuscenes import NuScenes

    other = tmp_path / "other_export"
    other.mkdir()
    (other / "keep.txt").write_text("another run's file\n")
    before = _tree(other)
    out = tmp_path / "export"
    cmd = [sys.executable, "-m", "sim.tools.export_nuscenes", "--scenario", "highway", "--frames", "6",
           "--size", "tiny", "--out", str(out)]  # fmt: skip
    _kill_when(cmd, lambda: any((out / "samples").rglob("*.jpg")) if (out / "samples").is_dir() else False)
    assert not (out / "v1.0-sim").exists()  # no tables: no loader takes it for a dataset
    with pytest.raises(Exception):  # noqa: B017 - the devkit's own error for a missing version
        NuScenes(version="v1.0-sim", dataroot=str(out), verbose=False)
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    nusc = NuScenes(version="v1.0-sim", dataroot=str(out), verbose=False)
    assert len(nusc.sample) == 6 and not list(out.glob(".*.partial"))
    assert _tree(other) == before


def test_killed_report_build_reruns_into_its_folder_and_leaves_the_runs_alone(tmp_path: Path) -> None:
    runs = [FIX / "robustness", FIX / "suite"]
    before = {str(r): _tree(r) for r in runs}
    out = tmp_path / "report"
    cmd = [sys.executable, "-m", "reports", "build", *map(str, runs), "--out", str(out)]
    _kill_when(cmd, lambda: (out / "tables").is_dir())
    assert not (out / "index.html").exists()  # the index is written last
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert (out / "index.html").is_file() and (out / "index.md").is_file()
    assert {str(r): _tree(r) for r in runs} == before
    # a run folder is never a report's --out
    res = subprocess.run([*cmd[:-1], str(runs[0])], capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "holds a bevcar.robustness run" in res.stderr
    assert {str(r): _tree(r) for r in runs} == before
