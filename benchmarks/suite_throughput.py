"""Sweep throughput: surrogate episodes per hour in one process and with Ray, and what limits it.

Why: the dose-response sweep needs >= 200 episodes per cell over a dozen cells; the target is
>= 2000 surrogate episodes in <= 30 min on a 2-core machine, and Ray with 2 workers >= 1.7x one
worker. Timings are wall-clock on a shared machine, so the load average is printed next to them:
quote numbers only from an idle machine.

Usage::

    .venv/bin/python benchmarks/suite_throughput.py [--episodes 24] [--suite sweep] [--cell veh-1]
        [--workers 2] [--no-ray] [--profile-episodes 2]

Prints (1) the per-stage time of a profiled episode (SUMO step, GT raster, surrogate, planner x 2,
recorder) as ms per step and share; (2) episodes/s in-process (1 worker), with ``--executor ray``
on 1 worker and on N workers, on the same episode list (each through :func:`bevcar.episodes.runner.run_suite`, which
writes ``episodes.jsonl`` as it goes), the ratios, the projected time for 2000 episodes, and the
load average before and after each run. The episode list is the sweep's own scenarios and
horizon, one cell, consecutive seeds.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bevcontract import records  # noqa: E402  (after the path set-up)
from bevcar.episodes.cells import build_specs  # noqa: E402
from bevcar.episodes.episode import run_episode  # noqa: E402
from bevcar.episodes.runner import run_suite  # noqa: E402
from bevcar.episodes.spec import EpisodeSpec, ref_key  # noqa: E402
from bevcar.suite import _parser  # noqa: E402

#: Stages of one closed-loop step: (label, profiled function file suffix, function name).
STAGES: tuple[tuple[str, str, str], ...] = (
    ("SUMO step (world.step)", "sim/world/sumo.py", "step"),
    ("GT raster (rasterize_target)", "sim/sensors/gt.py", "rasterize_target"),
    ("surrogate (SurrogatePEM.apply)", "sim/closedloop/surrogate/model.py", "apply"),
    ("planner + shadow (Planner.plan)", "sim/closedloop/planner.py", "plan"),
    ("recorder (EpisodeRecorder.record)", "sim/closedloop/recorder.py", "record"),
    ("route view (env.route_view)", "sim/closedloop/env.py", "route_view"),
)


def load() -> str:
    """The 1-minute load average and the core count (the machine is shared)."""
    return f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"


def profile_stages(spec: EpisodeSpec, n: int) -> None:
    """Per-stage ms per step over ``n`` profiled episodes (consecutive seeds)."""
    prof = cProfile.Profile()
    steps = 0
    t0 = time.perf_counter()
    for k in range(n):
        prof.enable()
        rec = run_episode(replace(spec, seed=spec.seed + k))
        prof.disable()
        steps += int(rec.get("steps") or 0)
    wall = time.perf_counter() - t0
    st = pstats.Stats(prof)
    cum: dict[str, float] = {}
    for (file, _line, name), (_cc, _nc, _tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        for label, suffix, fn in STAGES:
            if name == fn and file.endswith(suffix):
                cum[label] = cum.get(label, 0.0) + ct
    total = st.total_tt  # type: ignore[attr-defined]
    print(f"profile: {n} episode(s) of {spec.label}, {steps} steps, {wall:.1f} s wall ({load()}); profiler overhead included")
    for label, _, _ in STAGES:
        v = cum.get(label, 0.0)
        print(f"  {label:36s} {1000 * v / max(steps, 1):6.2f} ms/step  {100 * v / total:5.1f} %")
    rest = total - sum(cum.values())
    print(f"  {'other (env bookkeeping, TTC, rules)':36s} {1000 * rest / max(steps, 1):6.2f} ms/step  {100 * rest / total:5.1f} %")


def timed_run(specs: list[EpisodeSpec], executor: str, workers: int) -> tuple[float, float]:
    """(wall s, fixed s) of one suite run into a fresh folder (ray.init included).

    ``fixed s``: the part of the wall time no episode ran in, ``wall - sum(episode wall) /
    workers`` (Ray's start-up and worker imports, the summary, the idle tail): paid once per
    suite run, so a 2000-episode sweep pays it once, not once per benchmark-sized batch.
    """
    with tempfile.TemporaryDirectory() as tmp:
        before = load()
        t0 = time.perf_counter()
        # the EP reference does not change the cost: a known one keeps the oracle episodes out
        refs = {ref_key(s.scenario, s.seed, s.duration_s): 1.0 for s in specs}
        run_suite(specs, Path(tmp), executor=executor, workers=workers, log=lambda *_: None, references_m=refs)
        wall = time.perf_counter() - t0
        busy = sum(float(r.get("wall_s") or 0.0) for r in records.read(Path(tmp) / "episodes.jsonl").records)
        fixed = max(0.0, wall - busy / workers)
        print(f"  {executor:6s} x{workers}: {len(specs)} episodes in {wall:7.1f} s = {len(specs) / wall:.3f} episodes/s, "
              f"of which {fixed:.1f} s fixed ({before} -> {load()})")
        return wall, fixed


def projection(wall: float, fixed: float, n: int, total: int = 2000) -> str:
    """Minutes for ``total`` episodes: linear in this run, and with the fixed part paid once."""
    linear = total * wall / n / 60
    once = (fixed + total * (wall - fixed) / n) / 60
    return f"2000 episodes in {linear:.1f} min (linear) / {once:.1f} min (fixed part once)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="sweep")
    ap.add_argument("--cell", default="veh-1", help="the sweep cell whose episodes are timed")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--profile-episodes", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args(argv)
    suite_args = _parser().parse_args([args.suite, "--out", "unused", "--cells", args.cell])
    specs = [s for s in build_specs(suite_args) if s.perception != "oracle"][: args.episodes]
    if len(specs) < args.episodes:
        print(f"the suite has only {len(specs)} episodes of cell {args.cell!r}")
    horizon = "scenario durations" if specs[0].duration_s is None else f"{specs[0].duration_s:g} s horizon"
    print(f"{len(specs)} surrogate episodes of {args.suite}/{args.cell} ({horizon}, iou_every={specs[0].iou_every}); "
          "each without its oracle reference (a sweep runs that once per (scenario, seed))")
    if args.profile_episodes:
        profile_stages(specs[0], args.profile_episodes)
    n = len(specs)

    def median_run(executor: str, workers: int) -> tuple[float, float]:
        runs = [timed_run(specs, executor, workers) for _ in range(args.repeats)]
        wall = statistics.median(r[0] for r in runs)
        fixed = statistics.median(r[1] for r in runs)
        print(f"{executor} ({workers} worker{'s' if workers > 1 else ''}): median {wall:.1f} s -> {projection(wall, fixed, n)}")
        return wall, fixed

    t1, _ = median_run("inproc", 1)
    if not args.no_ray:
        # the same executor with one worker: what "one worker" means for the Ray speed-up (a Ray
        # worker keeps to one core; in process, OpenCV may use the idle second core)
        t1r, f1r = median_run("ray", 1)
        t2, f2 = median_run("ray", args.workers)
        print(f"speed-up ray x{args.workers} / ray x1: {t1r / t2:.2f}x as run, "
              f"{(t1r - f1r) / (t2 - f2):.2f}x with the fixed part paid once (target >= 1.7x)")
        print(f"speed-up ray x{args.workers} / inproc x1: {t1 / t2:.2f}x; {load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
