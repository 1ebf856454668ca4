"""Fit the surrogate perception error model to the paper's IoU figures and store the parameters.

Why: the surrogate must reproduce BEVCar's (and the camera-only variant's) IoU per distance ring
and per day / rain / night on *simulated* frames, so its closed-loop effects are calibrated.

Usage::

    .venv/bin/python benchmarks/fit_surrogate.py [--frames 120] [--out sim/closedloop/surrogate_params.json]

Generates GT targets from SUMO scenarios (deterministic seeds), fits every profile, prints a
target-vs-achieved table per cell (evaluated with a different noise seed) and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from reports.format import Table, to_markdown  # noqa: E402  (after the path set-up above)
from scenarios import load_scenario  # noqa: E402
from sim.closedloop.planner import default_ego_T_ref  # noqa: E402
from sim.closedloop.surrogate import PROFILES, fit_profile, fit_report  # noqa: E402
from sim.sensors.gt import rasterize_target  # noqa: E402
from sim.world.sumo import SumoWorld  # noqa: E402


def gt_targets(n_frames: int, seed: int = 500) -> list:
    """GT targets (with visibility) from a mix of scenarios, one every 5 steps."""
    ego_T_ref = default_ego_T_ref()
    names = ["urban_grid", "highway", "stop_and_go", "onramp_merge", "unprotected_turn"]
    per = max(1, n_frames // len(names))
    out = []
    for i, name in enumerate(names):
        with SumoWorld(load_scenario(name)) as world:
            state = world.reset(seed + i)
            k = 0
            while len(out) < (i + 1) * per and not world.done:
                state = world.step()
                k += 1
                if k % 5 == 0 and k > 20:
                    out.append(rasterize_target(state, ego_T_ref))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--out", default=str(ROOT / "sim" / "closedloop" / "surrogate_params.json"))
    args = ap.parse_args(argv)
    targets = gt_targets(args.frames)
    fit_t, eval_t = targets[0::2], targets[1::2]
    data = {"note": "fitted by benchmarks/fit_surrogate.py on simulated GT frames (even frames fit, odd frames report)", "frames": len(targets), "profiles": {}}
    rows = []
    for prof in PROFILES:
        fitted = fit_profile(prof, fit_t)
        data["profiles"][prof] = fitted
        rows += fit_report(prof, fitted, eval_t)
    for r in rows:
        r["error"] = round(r["achieved"] - r["target"], 1)
    data["report"] = rows
    Path(args.out).write_text(json.dumps(data, indent=1) + "\n")
    print(to_markdown(Table.from_rows(rows, decimals=1)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
