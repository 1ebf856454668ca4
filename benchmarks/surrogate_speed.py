"""Surrogate perception speed: milliseconds per ``perceive`` call per profile, against 20 ms.

Why: the closed loop calls the surrogate on every perception step of thousands of episodes; the
target is < 20 ms per call (one 10 Hz step of budget leaves room for the world and the planner).
Also times one small fit, so a change that makes the fit slow shows up here, not in the tests.

Usage::

    .venv/bin/python benchmarks/surrogate_speed.py [--calls 50] [--repeats 5] [--no-fit]

Prints the median over ``--repeats`` of the mean call time on real GT frames (highway and
urban_grid), the load average, and the ratio to the target. The 2-core machine is shared:
rerun on an idle machine before quoting numbers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sim.closedloop.perception import make_provider  # noqa: E402  (after the path set-up above)
from sim.closedloop.surrogate import known_profiles  # noqa: E402
from sim.closedloop.surrogate.cli import main as surrogate_main  # noqa: E402
from sim.closedloop.surrogate.fit import FrameSet, gt_frames  # noqa: E402

TARGET_MS = 20.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-fit", action="store_true")
    args = ap.parse_args(argv)
    frames = gt_frames(FrameSet(("highway", "urban_grid"), seed=7, episodes=1, frames_per_episode=5))
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; {len(frames)} GT frames")
    print("| profile | condition | median ms / call | target ms | ratio |")
    print("|---|---|---|---|---|")
    for name in known_profiles():
        for cond in ("day", "night") if name.startswith("paper:") else ("day",):
            prov = make_provider("surrogate", profile=name, condition=cond)
            prov.reset(0)
            prov.perceive(None, frames[0], None)  # type: ignore[arg-type]  (warm-up)
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                for i in range(args.calls):
                    prov.perceive(None, frames[i % len(frames)], None)  # type: ignore[arg-type]
                times.append((time.perf_counter() - t0) / args.calls * 1e3)
            med = statistics.median(times)
            print(f"| {name} | {cond} | {med:.2f} | {TARGET_MS:.0f} | {med / TARGET_MS:.2f} |")
    if not args.no_fit:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            surrogate_main([
                "fit", "--paper", "paper:bevcar", "--scenarios", "highway", "--episodes", "1",
                "--frames-per-episode", "8", "--validate-scenarios", "none", "--repeats", "1",
                "--iters", "6", "--out", str(Path(tmp) / "p.json"),
            ])  # fmt: skip
            print(f"small fit (8 frames, 6 iterations): {time.perf_counter() - t0:.1f} s")
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
