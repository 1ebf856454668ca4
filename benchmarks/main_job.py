"""Wall and CPU time of the main open-loop job: ``python -m bevcar.robustness`` over a corruption grid.

Why: the target is ``--corruption all --severity all``, 8 frames, ``tiny``, in <= 8 min on the
2-core machine. The job runs in a subprocess exactly as a user starts it; this prints its wall
time, its CPU seconds (children's user + system, far less sensitive to other load than the wall
time), the load average before and after, the forwards / image encodes it counted
(``speed.json``), and the projection to the full frame count when fewer frames were run (per-frame
cost times frames, plus the measured start-up).

    .venv/bin/python benchmarks/main_job.py [--frames 8] [--corruption all] [--severity all]
        [--model tiny] [--full-frames 8] [--device cpu] [--jobs 1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 8 * 60.0


def run_job(frames: int, corruption: str, severity: str, model: str, device: str, out: Path, jobs: int = 1) -> tuple[float, float, int]:
    """(wall s, children CPU s, return code) of one job run into ``out``."""
    cmd = [sys.executable, "-m", "bevcar.robustness", "--model", model, "--frames", str(frames),
           "--corruption", corruption, "--severity", severity, "--device", device, "--out", str(out),
           "--jobs", str(jobs)]  # fmt: skip
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if p.returncode != 0:
        print((p.stderr.strip().splitlines() or ["?"])[-1])
    return wall, cpu, p.returncode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--full-frames", type=int, default=8, help="frame count to project to")
    ap.add_argument("--corruption", default="all")
    ap.add_argument("--severity", default="all")
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--jobs", default="1", help="comma-separated --jobs values to time in turn, e.g. 1,2")
    args = ap.parse_args(argv)
    for jobs in (int(j) for j in args.jobs.split(",")):
        rc = _one(args, jobs)
        if rc:
            return rc
    return 0


def _one(args: argparse.Namespace, jobs: int) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        load0 = os.getloadavg()[0]
        # Start-up (imports, model, scenario build) measured on a one-run, one-frame job.
        w_start, c_start, rc = run_job(1, "radar_dropout", "1", args.model, args.device, Path(tmp) / "startup")
        wall, cpu, rc = run_job(args.frames, args.corruption, args.severity, args.model, args.device, Path(tmp) / "run", jobs)
        load1 = os.getloadavg()[0]
        # speed.json (one process) or speed-K-of-N.json (--jobs N shards): summed.
        stats: dict[str, int] = {}
        for speed in sorted((Path(tmp) / "run").glob("speed*.json")):
            for k, v in json.loads(speed.read_text()).items():
                stats[k] = stats.get(k, 0) + v
    if rc != 0:
        print(f"job failed (exit {rc})")
        return 1
    print(f"main job --model {args.model} --corruption {args.corruption} --severity {args.severity} "
          f"--frames {args.frames} --device {args.device} --jobs {jobs}")  # fmt: skip
    print(f"  wall {wall:8.1f} s   CPU {cpu:8.1f} s   load {load0:.1f} -> {load1:.1f}   {stats}")
    print(f"  start-up (1 frame, 1 run): wall {w_start:.1f} s, CPU {c_start:.1f} s")
    if args.frames != args.full_frames:
        scale = args.full_frames / args.frames
        proj_cpu = c_start + (cpu - c_start) * scale
        print(f"  projected to {args.full_frames} frames: CPU {proj_cpu:.0f} s "
              f"(= wall on an idle machine at ~1 core; /2 at ideal 2-thread scaling), target {TARGET_S:.0f} s")  # fmt: skip
    else:
        print(f"  target {TARGET_S:.0f} s wall: {'met' if wall <= TARGET_S else 'missed'} at this load")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
