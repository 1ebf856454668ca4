"""``python -m reports demo --out DIR``: a small sweep and suite, then the report.

Why subprocesses: each producer is run through its own CLI exactly as a user would, and libsumo
allows one simulation per process, so the sweep, the suite and the report's own rendering must
not share one. Sizes are kept small so the whole demo finishes in minutes on a laptop CPU.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

from reports import ReportError
from reports.build import build_report

DEMO_MODELS = "tiny,tiny-camera-only"
DEMO_CORRUPTIONS = "night,radar_dropout"
DEMO_SEVERITIES = "1,3"
DEMO_SCENARIO = "highway"


def _run(cmd: list[str], what: str) -> None:
    print(f"[demo] {what}: {' '.join(cmd[1:])}", flush=True)
    proc = subprocess.run(cmd, check=False)
    if proc.returncode != 0:
        raise ReportError(f"demo: {what} failed with exit code {proc.returncode}")


def suite_available() -> bool:
    """True when the closed-loop suite CLI (sim.suite) is part of this checkout."""
    return importlib.util.find_spec("sim.suite") is not None


def suite_command(out: Path, seeds: int) -> list[str]:
    """The sim.suite command line of the demo (small: one scenario, few seeds)."""
    return [
        sys.executable,
        "-m",
        "sim.suite",
        "--scenarios",
        DEMO_SCENARIO,
        "--seeds",
        str(seeds),
        "--perception",
        "oracle,tiny,tiny-camera-only",
        "--corruption",
        "night",
        "--severity",
        "3",
        "--out",
        str(out),
    ]


def run_demo(out: Path, *, frames: int = 2, seeds: int = 1) -> Path:
    """Run the sweep (and the suite when available) into out/runs, the report into out/report."""
    runs = out / "runs"
    rob = runs / "robustness"
    dirs = [rob]
    notes = [
        (
            f"Demo: {frames} simulator frames of {DEMO_SCENARIO}, models {DEMO_MODELS}, corruptions "
            f"{DEMO_CORRUPTIONS} at severities {DEMO_SEVERITIES}. Sizes are tiny: the numbers show the "
            "machinery, not the models' quality."
        )
    ]
    resume = ["--resume"] if (rob / "run.json").is_file() else []
    _run(
        [
            sys.executable,
            "-m",
            "bevcar.robustness",
            "--corruption",
            DEMO_CORRUPTIONS,
            "--severity",
            DEMO_SEVERITIES,
            "--frames",
            str(frames),
            "--model",
            DEMO_MODELS,
            "--scenarios",
            DEMO_SCENARIO,
            "--out",
            str(rob),
            *resume,
        ],
        "corruption sweep",
    )
    if suite_available():
        suite = runs / "suite"
        _run(suite_command(suite, seeds), "closed-loop suite")
        dirs.append(suite)
    else:
        notes.append(
            "sim.suite is not available in this checkout: the closed-loop part of the demo was "
            "skipped (no closed-loop or correlation tables); the episode pictures below are a "
            "rendered demo."
        )
    return build_report(dirs, out / "report", notes=notes)
