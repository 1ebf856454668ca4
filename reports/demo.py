"""``python -m reports demo --out DIR``: a small sweep and suite, then the report.

Why subprocesses: each producer is run through its own CLI exactly as a user would, and libsumo
allows one simulation per process, so the sweep, the suite and the report's own rendering must
not share one. Sizes are kept small so the whole demo finishes in minutes on a laptop CPU.
"""

from __future__ import annotations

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


#: (perception, model preset or surrogate profile, corruption) cells of the demo suite. The
#: network cells use the shipped tiny weights; the surrogate cells add the paper-calibrated
#: full-size profiles at a fraction of the cost.
DEMO_SUITE_CELLS: tuple[tuple[str, str, str], ...] = (
    ("network", "tiny", "none"),
    ("network", "tiny", "night"),
    ("network", "tiny-camera-only", "night"),
    ("surrogate", "bevcar", "none"),
    ("surrogate", "bevcar", "night"),
    ("surrogate", "camera-only", "none"),
    ("surrogate", "camera-only", "night"),
)
DEMO_SUITE_SCENARIOS = ("highway", "stop_and_go")
DEMO_SUITE_DURATION_S = 15.0
#: The network perceives at the 2 Hz keyframe rate (every 5th 10 Hz step) and holds its BEV.
DEMO_PERCEPTION_EVERY = 5


def write_demo_suite(path: Path) -> Path:
    """A suite YAML with the demo's scenarios (bevcar.suite takes a suite file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        "name: report_demo",
        "description: small suite of python -m reports demo",
        "scenarios:",
    ]
    lines += [f"  - {s}" for s in DEMO_SUITE_SCENARIOS] + ["seeds: [0]"]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def suite_command(
    suite_yaml: Path, out: Path, perception: str, model: str, corruption: str, seeds: int
) -> list[str]:
    """The bevcar.suite command of one demo cell, with a capped episode duration."""
    cmd = [
        sys.executable, "-m", "bevcar.suite", str(suite_yaml), "--perception", perception,
        "--seeds", str(seeds), "--duration-s", str(DEMO_SUITE_DURATION_S), "--out", str(out),
    ]  # fmt: skip
    if perception == "network":
        cmd += ["--model", model, "--perception-every", str(DEMO_PERCEPTION_EVERY)]
    else:
        cmd += ["--profile", model]
    if corruption != "none":
        cmd += ["--corruption", corruption, "--severity", "3"]
    if (out / "episodes.jsonl").is_file():
        cmd.append("--resume")
    return cmd


def run_demo(out: Path, *, frames: int = 8, seeds: int = 2) -> Path:
    """Run the sweep (and the suite when available) into out/runs, the report into out/report."""
    runs = out / "runs"
    rob = runs / "robustness"
    dirs = [rob]
    notes = [
        (
            f"Demo: {frames} simulator frames of {DEMO_SCENARIO}, models {DEMO_MODELS}, "
            "corruptions "
            f"{DEMO_CORRUPTIONS} at severities {DEMO_SEVERITIES}. Sizes are tiny: the numbers show "
            "the machinery; the shipped models' own figures are in bevcar/weights/MODEL_CARD.md."
        )
    ]
    resume = ["--resume"] if (rob / "run.json").is_file() else []
    _run(
        [
            sys.executable, "-m", "bevcar.robustness", "--corruption", DEMO_CORRUPTIONS,
            "--severity", DEMO_SEVERITIES, "--frames", str(frames), "--model", DEMO_MODELS,
            "--scenarios", DEMO_SCENARIO, "--out", str(rob), *resume,
        ],
        "corruption sweep",
    )  # fmt: skip
    suite_yaml = write_demo_suite(runs / "demo_suite.yaml")
    for perception, model, corruption in DEMO_SUITE_CELLS:
        cell = runs / f"suite_{perception}_{model}_{corruption}"
        _run(suite_command(suite_yaml, cell, perception, model, corruption, seeds), "closed-loop suite")
        dirs.append(cell)
    notes.append(
        "Closed loop: bevcar.suite with the shipped tiny network (clean and night@3, camera-only "
        f"at night@3; perception at 2 Hz) and the paper-calibrated surrogate profiles bevcar and "
        f"camera-only (clean and night@3), scenarios {', '.join(DEMO_SUITE_SCENARIOS)}, {seeds} "
        f"seeds, episodes capped at {DEMO_SUITE_DURATION_S:.0f} s (so route completion stays low)."
    )
    return build_report(dirs, out / "report", notes=notes, mce_baseline="tiny-camera-only")
