"""Closed-loop throughput: env steps per second per process, and the Ray speed-up.

Why: the suites run thousands of episodes; the targets are oracle >= 300 steps/s, surrogate >= 150,
network (tiny) >= 3 on CPU, and Ray with 2 workers >= 1.7x one worker on a 40-episode suite.

Usage::

    .venv/bin/python benchmarks/closed_loop.py [--steps 300] [--scenario highway] [--no-ray] [--no-network]

Prints, per mode, the median over 3 repeats of (a) env.step with the planner in the loop and
(b) the full closed loop (planner, shadow planner and metrics recorder), then the Ray timing.
The 2-core machine is shared: rerun on an idle machine before quoting numbers.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bevcar.models import registry  # noqa: E402  (after the path set-up above)
from sim.closedloop.perception import ModelProvider  # noqa: E402
from bevcar.episodes.runner import run_suite  # noqa: E402
from bevcar.episodes.spec import EpisodeSpec  # noqa: E402
from sim.closedloop.env import SumoDriveEnv  # noqa: E402
from sim.closedloop.rollout import play  # noqa: E402


class _ResetTimer(gym.Wrapper):
    """Adds up the time spent in ``reset`` (SUMO start, first observation), which the figures leave out."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.reset_s = 0.0

    def reset(self, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = self.env.reset(**kwargs)
        self.reset_s += time.perf_counter() - t0
        return out


def env_steps_per_s(scenario: str, perception: str, steps: int, full_loop: bool, seed: int = 0, every: int = 1) -> float:
    """Steps per second of ``steps`` steps played by the rollout (episodes played in turn from
    ``seed``; reset time excluded); ``full_loop=False``: planner only (no shadow, no recorder)."""
    provider = ModelProvider(registry.load("tiny")) if perception == "network" else perception
    env = _ResetTimer(SumoDriveEnv(scenario, perception=provider, action="curvature", perception_every=every))
    try:
        n, episode = 0, 0
        t0 = time.perf_counter()
        while n < steps:
            n += play(env, seed + episode, max_steps=steps - n, score=full_loop).steps
            episode += 1
        return n / (time.perf_counter() - t0 - env.reset_s)
    finally:
        env.close()


def ray_suite_seconds(workers: int, episodes: int, duration_s: float | None) -> float:
    """Wall time of a smoke-suite run with the Ray executor (ray.init included)."""
    specs = [EpisodeSpec(name, seed, "oracle", duration_s=duration_s) for seed in range(episodes // 2) for name in ("highway", "stopped_vehicle")]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_suite(specs, Path(tmp), executor="ray", workers=workers, log=lambda *_: None)
        return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--scenario", default="highway")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--no-network", action="store_true")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--episode-duration-s", type=float, default=None, help="cap episode length (default: full scenarios)")
    args = ap.parse_args(argv)
    modes = [("oracle", args.steps), ("surrogate", args.steps)]
    if not args.no_network:
        modes.append(("network", 6))
    for scenario in (args.scenario, "highway-env:highway"):
        for mode, steps in modes:
            if mode == "network" and scenario.startswith("highway-env"):
                continue
            for full in (False, True):
                reps = 1 if mode == "network" else args.repeats
                vals = [env_steps_per_s(scenario, mode, steps, full) for _ in range(reps)]
                what = "full loop (planner+shadow+metrics)" if full else "env.step + planner"
                print(f"{scenario:22s} {mode:9s} {what:36s} {statistics.median(vals):8.1f} steps/s  (runs: {', '.join(f'{v:.1f}' for v in vals)})")
    if not args.no_network:
        v = env_steps_per_s(args.scenario, "network", 20, False, every=5)
        print(f"{args.scenario:22s} network   env.step + planner, 2 Hz keyframes (hold 5) {v:8.1f} steps/s")
    if not args.no_ray:
        t1 = ray_suite_seconds(1, args.episodes, args.episode_duration_s)
        t2 = ray_suite_seconds(2, args.episodes, args.episode_duration_s)
        dur = "full-length" if args.episode_duration_s is None else f"{args.episode_duration_s:.0f} s"
        print(f"ray {args.episodes}-episode suite ({dur} episodes, actor pool): 1 worker {t1:.1f} s, 2 workers {t2:.1f} s, speed-up {t1 / t2:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
