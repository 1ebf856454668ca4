"""Closed-loop speed-up: surrogate episodes/s of the current code against a baseline commit, in one run.

Why: timings on this shared 2-core machine drift by 2x within minutes (other jobs), so a speed-up
is only meaningful when baseline and new code run the same episode list in the same session,
interleaved (baseline, new, baseline, new, ...), with the load average printed next to them.

The baseline is a ``git worktree`` of ``--baseline-rev`` (default: the commit before the
closed-loop speed-up work), run in a subprocess with ``PYTHONPATH`` set to it; the current code
runs in a subprocess with ``PYTHONPATH`` set to this checkout. Each subprocess plays the episode
list the way ``bevcar.suite.run_episode`` does (a new env per episode, surrogate perception,
curvature actions, the sweep's ``iou_every``, scenario durations) through
:func:`sim.closedloop.rollout.play`, after one untimed warm-up episode (imports, SUMO network
reading, caches). It also checks that both trees give the same episode records (a digest of the
metrics).

Usage::

    .venv/bin/python benchmarks/closed_loop_speedup.py [--baseline-rev REV] [--repeats 3]
        [--seeds 6] [--scenarios highway,stopped_vehicle,cut_in,curve_stopped]
        [--condition day] [--profile paper:bevcar] [--iou-every 5]

Prints per run: tree, episodes, wall s, episodes/s, steps/s and the 1-minute load average before
and after; then the median episodes/s of each tree, the ratio new / baseline and whether the
records matched.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: The commit before the closed-loop speed-up (planner geometry shared by both planners,
#: shared vehicle blobs, ...): what ``--baseline-rev`` compares against by default.
DEFAULT_BASELINE_REV = "3fb0927"
SCENARIOS = ("highway", "stopped_vehicle", "cut_in", "curve_stopped")


def load() -> float:
    """The 1-minute load average (the machine is shared)."""
    return os.getloadavg()[0]


def worker(args: argparse.Namespace) -> int:
    """Play the episode list with the tree ``--expect-tree`` (also on PYTHONPATH); print one JSON line."""
    # the script's own folder comes first on sys.path and holds benchmarks/corruptions.py, which
    # would shadow the corruptions package: the tree under test goes first instead
    here = Path(__file__).resolve().parent
    sys.path[:] = [args.expect_tree, *(p for p in sys.path if p and Path(p).resolve() != here)]
    from sim.closedloop import env as env_mod  # noqa: PLC0415 - imported from the tree under test
    from sim.closedloop.env import SumoDriveEnv  # noqa: PLC0415
    from sim.closedloop.rollout import play  # noqa: PLC0415

    tree = Path(env_mod.__file__).resolve().parents[2]
    if tree != Path(args.expect_tree).resolve():
        raise SystemExit(f"imported sim from {tree}, expected {args.expect_tree}")
    episodes = [(scn, seed) for scn in args.scenarios.split(",") for seed in range(args.seeds)]
    kw = {"condition": args.condition, "profile": args.profile}

    def one(scn: str, seed: int) -> tuple[int, dict[str, Any]]:
        env = SumoDriveEnv(scn, perception="surrogate", perception_kwargs=kw, action="curvature", iou_every=args.iou_every)
        try:
            res = play(env, seed)
        finally:
            env.close()
        return res.steps, res.metrics

    one(*episodes[0])  # warm-up: imports, network reading, lru caches
    digest = hashlib.sha256()
    steps = 0
    t0 = time.perf_counter()
    for scn, seed in episodes:
        n, metrics = one(scn, seed)
        steps += n
        digest.update(json.dumps(metrics, sort_keys=True).encode())
    wall = time.perf_counter() - t0
    print(json.dumps({"episodes": len(episodes), "steps": steps, "wall_s": wall, "digest": digest.hexdigest()}))
    return 0


def baseline_tree(rev: str, tmp: Path) -> Path:
    """A detached worktree of ``rev`` under ``tmp`` (removed again by :func:`drop_tree`)."""
    path = tmp / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True, capture_output=True)
    return path


def drop_tree(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False, capture_output=True)


def timed(tree: Path, args: argparse.Namespace) -> dict[str, Any]:
    """One worker run of the episode list on ``tree`` (its code first on PYTHONPATH)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--expect-tree", str(tree),
           "--scenarios", args.scenarios, "--seeds", str(args.seeds), "--condition", args.condition,
           "--profile", args.profile, "--iou-every", str(args.iou_every)]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = load()
    out = subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True, text=True)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["load_before"], rec["load_after"] = before, load()
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", default=DEFAULT_BASELINE_REV)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=6, help="seeds 0..N-1 of every scenario")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--condition", default="day")
    ap.add_argument("--profile", default="paper:bevcar")
    ap.add_argument("--iou-every", type=int, default=5, help="the sweep's IoU scoring interval")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--expect-tree", default=str(ROOT), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    with tempfile.TemporaryDirectory() as tmp:
        base = baseline_tree(args.baseline_rev, Path(tmp))
        try:
            rev = subprocess.run(["git", "-C", str(base), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
            n_ep = len(args.scenarios.split(",")) * args.seeds
            print(f"{n_ep} surrogate episodes ({args.scenarios} x seeds 0..{args.seeds - 1}, {args.profile}, {args.condition}, "
                  f"iou_every={args.iou_every}); baseline {rev} vs this checkout; {args.repeats} interleaved repeats; "
                  f"{os.cpu_count()} cores")  # fmt: skip
            runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "new": []}
            for k in range(args.repeats):
                for name, tree in (("baseline", base), ("new", ROOT)):
                    r = timed(tree, args)
                    runs[name].append(r)
                    print(f"  repeat {k + 1} {name:8s}: {r['episodes']} episodes in {r['wall_s']:6.1f} s = "
                          f"{r['episodes'] / r['wall_s']:.3f} episodes/s, {r['steps'] / r['wall_s']:6.1f} steps/s "
                          f"(load {r['load_before']:.2f} -> {r['load_after']:.2f})")  # fmt: skip
        finally:
            drop_tree(base)
    med = {name: statistics.median(r["episodes"] / r["wall_s"] for r in rs) for name, rs in runs.items()}
    same = {r["digest"] for rs in runs.values() for r in rs}
    print(f"median episodes/s: baseline {med['baseline']:.3f}, new {med['new']:.3f}; "
          f"speed-up {med['new'] / med['baseline']:.2f}x; load {load():.2f} on {os.cpu_count()} cores")
    print(f"episode records: {'identical' if len(same) == 1 else 'DIFFERENT'} across trees and repeats")
    return 0 if len(same) == 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
