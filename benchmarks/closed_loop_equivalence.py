"""Closed-loop equivalence check: same seeds -> byte-identical episode records.

Why: a speed-up of the closed loop must not change a single decision or metric. This plays a
fixed episode list (4 scenarios x oracle / surrogate day / surrogate night x 2 seeds = 24, with
``iou_every`` 1 and 5) through :func:`sim.closedloop.rollout.play` and dumps every metric of the
recorder (plan_reasons and phantom fields included) as canonical JSON; ``--compare`` diffs two
dumps key by key.

Usage::

    .venv/bin/python benchmarks/closed_loop_equivalence.py --out /tmp/new.json
    PYTHONPATH=/tmp/base .venv/bin/python /tmp/base/benchmarks/closed_loop_equivalence.py --out /tmp/base.json
    .venv/bin/python benchmarks/closed_loop_equivalence.py --compare /tmp/base.json /tmp/new.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

#: (scenario, perception, condition, iou_every): the checked cells; each runs SEEDS.
CELLS: tuple[tuple[str, str, str, int], ...] = tuple(
    (scn, perc, cond, every)
    for scn in ("highway", "stopped_vehicle", "cut_in", "urban_grid")
    for perc, cond, every in (("oracle", "day", 1), ("surrogate", "day", 5), ("surrogate", "night", 1))
)
SEEDS: tuple[int, ...] = (0, 1)


def play_all() -> dict[str, Any]:
    """Every cell x seed's metrics (plus steps) keyed by 'scenario/perception/condition/iou_every/seed'."""
    from sim.closedloop.env import SumoDriveEnv  # noqa: PLC0415 - import from whatever tree PYTHONPATH names
    from sim.closedloop.rollout import play  # noqa: PLC0415

    out: dict[str, Any] = {}
    for scn, perc, cond, every in CELLS:
        kw: dict[str, Any] = {"condition": cond, "profile": "paper:bevcar"} if perc == "surrogate" else {}
        env = SumoDriveEnv(scn, perception=perc, perception_kwargs=kw, action="curvature", iou_every=every)
        try:
            for seed in SEEDS:
                res = play(env, seed)
                out[f"{scn}/{perc}/{cond}/{every}/{seed}"] = {"steps": res.steps, "fault": res.fault, **res.metrics}
        finally:
            env.close()
    return out


def compare(a_path: Path, b_path: Path) -> int:
    """Print each differing (episode, key) of two dumps; 0 when all are byte-identical."""
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    bad = 0
    for ep in sorted(set(a) | set(b)):
        ra, rb = a.get(ep, {}), b.get(ep, {})
        for k in sorted(set(ra) | set(rb)):
            if json.dumps(ra.get(k), sort_keys=True) != json.dumps(rb.get(k), sort_keys=True):
                bad += 1
                print(f"DIFF {ep} {k}: {str(ra.get(k))[:120]} != {str(rb.get(k))[:120]}")
    same = sum(json.dumps(a.get(e), sort_keys=True) == json.dumps(b.get(e), sort_keys=True) for e in set(a) | set(b))
    print(f"{same} / {len(set(a) | set(b))} episodes identical, {bad} differing keys")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--compare", nargs=2, type=Path)
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    root = Path(__file__).resolve().parents[1]
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    data = play_all()
    text = json.dumps(data, sort_keys=True, indent=1, allow_nan=True)
    if args.out:
        args.out.write_text(text)
    print(f"{len(data)} episodes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
