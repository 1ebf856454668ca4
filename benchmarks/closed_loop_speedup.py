"""Closed-loop speed-up: surrogate episodes/s of the current code against a baseline commit, in one run.

Why: timings on this shared 2-core machine drift by 2x within minutes (other jobs), so a speed-up
is only meaningful when baseline and new code run the same episodes under the same load. Two
persistent worker processes, one per tree, play the episode list episode by episode in turn
(baseline then new, new then baseline on the next episode), so both see the same drift; the
1-minute load average is printed next to every repeat.

The baseline is a ``git worktree`` of ``--baseline-rev`` (default: the commit before the
closed-loop speed-up work) on ``PYTHONPATH`` of its worker; the other worker runs this checkout.
Each worker plays an episode the way ``bevcar.episodes.episode.run_episode`` does (a new env per episode,
surrogate perception, curvature actions, the sweep's ``iou_every``, scenario durations) through
:func:`sim.closedloop.rollout.play`, after one untimed warm-up episode (imports, SUMO network
reading, caches), and returns its wall and CPU seconds and a digest of its metrics: both trees
must give the same records.

Usage::

    .venv/bin/python benchmarks/closed_loop_speedup.py [--baseline-rev REV] [--repeats 3]
        [--seeds 6] [--scenarios highway,stopped_vehicle,cut_in,curve_stopped]
        [--condition day] [--profile paper:bevcar] [--iou-every 5]

Prints per repeat and tree: episodes, wall s, episodes/s, steps/s, CPU s and the load average;
then the median episodes/s of each tree over the repeats, the ratio new / baseline (also on CPU
seconds) and whether the records matched.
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
    """Serve episodes of the tree ``--expect-tree``: read ``scenario seed`` lines from stdin,
    answer each with one JSON line (steps, wall_s, cpu_s, digest of the metrics)."""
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
    kw = {"condition": args.condition, "profile": args.profile}
    for line in sys.stdin:
        scn, seed = line.split()
        t0, c0 = time.perf_counter(), time.process_time()
        env = SumoDriveEnv(scn, perception="surrogate", perception_kwargs=kw, action="curvature", iou_every=args.iou_every)
        try:
            res = play(env, int(seed))
        finally:
            env.close()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        digest = hashlib.sha256(json.dumps(res.metrics, sort_keys=True).encode()).hexdigest()
        print(json.dumps({"steps": res.steps, "wall_s": wall, "cpu_s": cpu, "digest": digest}), flush=True)
    return 0


class Worker:
    """One worker process serving episodes of ``tree`` (see :func:`worker`)."""

    def __init__(self, tree: Path, args: argparse.Namespace) -> None:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--expect-tree", str(tree),
               "--condition", args.condition, "--profile", args.profile, "--iou-every", str(args.iou_every)]  # fmt: skip
        self.proc = subprocess.Popen(cmd, cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip

    def play(self, scenario: str, seed: int) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{scenario} {seed}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker exited with {self.proc.wait()}")
        return json.loads(line)

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=60)


def baseline_tree(rev: str, tmp: Path) -> Path:
    """A detached worktree of ``rev`` under ``tmp`` (removed again by :func:`drop_tree`)."""
    path = tmp / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True, capture_output=True)
    return path


def drop_tree(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False, capture_output=True)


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
    episodes = [(scn, seed) for scn in args.scenarios.split(",") for seed in range(args.seeds)]
    with tempfile.TemporaryDirectory() as tmp:
        base = baseline_tree(args.baseline_rev, Path(tmp))
        workers: dict[str, Worker] = {}
        try:
            rev = subprocess.run(["git", "-C", str(base), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
            print(f"{len(episodes)} surrogate episodes ({args.scenarios} x seeds 0..{args.seeds - 1}, {args.profile}, "
                  f"{args.condition}, iou_every={args.iou_every}); baseline {rev} vs this checkout, interleaved per "
                  f"episode; {args.repeats} repeats; {os.cpu_count()} cores")  # fmt: skip
            workers = {"baseline": Worker(base, args), "new": Worker(ROOT, args)}
            for w in workers.values():
                w.play(*episodes[0])  # warm-up: imports, network reading, lru caches
            runs: dict[str, list[dict[str, float]]] = {"baseline": [], "new": []}
            digests: dict[str, set[tuple[str, ...]]] = {"baseline": set(), "new": set()}
            for k in range(args.repeats):
                before = load()
                tot = {name: {"wall_s": 0.0, "cpu_s": 0.0, "steps": 0.0} for name in workers}
                dig: dict[str, list[str]] = {name: [] for name in workers}
                for i, (scn, seed) in enumerate(episodes):
                    order = ("baseline", "new") if (i + k) % 2 == 0 else ("new", "baseline")
                    for name in order:
                        r = workers[name].play(scn, seed)
                        for key in tot[name]:
                            tot[name][key] += r[key]
                        dig[name].append(r["digest"])
                for name in workers:
                    digests[name].add(tuple(dig[name]))
                    rec = {**tot[name], "episodes": float(len(episodes))}
                    runs[name].append(rec)
                    print(f"  repeat {k + 1} {name:8s}: {len(episodes)} episodes in {rec['wall_s']:6.1f} s = "
                          f"{len(episodes) / rec['wall_s']:.3f} episodes/s, {rec['steps'] / rec['wall_s']:6.1f} steps/s, "
                          f"{rec['cpu_s']:6.1f} s CPU (load {before:.2f} -> {load():.2f})")  # fmt: skip
        finally:
            for w in workers.values():
                w.close()
            drop_tree(base)
    med = {name: statistics.median(r["episodes"] / r["wall_s"] for r in rs) for name, rs in runs.items()}
    cpu = {name: statistics.median(r["cpu_s"] for r in rs) for name, rs in runs.items()}
    same = digests["baseline"] == digests["new"] and len(digests["new"]) == 1
    print(f"median episodes/s: baseline {med['baseline']:.3f}, new {med['new']:.3f}; speed-up {med['new'] / med['baseline']:.2f}x "
          f"(CPU s: {cpu['baseline'] / cpu['new']:.2f}x); load {load():.2f} on {os.cpu_count()} cores")  # fmt: skip
    print(f"episode records: {'identical' if same else 'DIFFERENT'} across trees and repeats")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
