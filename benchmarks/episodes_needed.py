"""How many episodes resolve camera-only vs camera + radar at night? A pilot run and its power calculation.

Why: the sweep's night cells (``night-camera-radar``, ``night-camera-only``: the paper's surrogate
profiles) answer the paper's claim in closed loop, and how many episodes a study needs follows
from a pilot's variance (metrics/power.py). This runs a pilot of the sweep suite's oracle and two
night cells on its four hazard scenarios (common random numbers: the same (scenario, seed) in
every cell), then prints, for camera-only against camera + radar, the paired driving-score
difference with its 95 % interval, the collision-rate ratio with its exact interval, and the
pairs needed at alpha 0.05 / power 0.8 for the observed difference, for 5 DS points and for a
collision-rate ratio of 2. Resumable (the suite's --resume); the load average is printed.

    .venv/bin/python benchmarks/episodes_needed.py [--seeds 10] [--out runs/bench/episodes_needed]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bevcontract import records  # noqa: E402
from bevcar.episodes.summary import latest_records  # noqa: E402
from bevcar.suite import main as suite_main  # noqa: E402
from metrics.power import compare, paired_text  # noqa: E402

CELLS = ("oracle", "night-camera-radar", "night-camera-only")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10, help="seeds per scenario in the pilot (4 scenarios)")
    p.add_argument("--out", default="runs/bench/episodes_needed")
    args = p.parse_args()
    out = Path(args.out)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    argv = ["sweep", "--cells", ",".join(CELLS), "--seeds", str(args.seeds), "--out", str(out)]
    if (out / "episodes.jsonl").is_file():
        argv.append("--resume")
    rc = suite_main(argv)
    if rc != 0:
        return rc
    wall = time.perf_counter() - t0
    recs = [r for r in latest_records(records.read(out / "episodes.jsonl").records) if r.get("status") == "ok"]
    cell = {c: [r for r in recs if r.get("cell") == c] for c in CELLS}
    res = compare(cell["night-camera-only"], cell["night-camera-radar"])
    text = paired_text({**res, "paired_role": "compared"})
    print(f"\npilot: {args.seeds} seeds x 4 scenarios per cell; {wall:.0f} s; load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    print("camera-only vs camera + radar at night (paper surrogate profiles), paired on (scenario, seed):")
    print(f"  pairs                                  {res['paired_n']}")
    print(f"  DS difference (camera-only - radar)    {text['paired_ds_diff_txt']}  (paired SD {res['paired_ds_sd']:.1f})")
    print(f"  collision-rate ratio                   {text['paired_collision_ratio_txt']}  (collisions {res['paired_collision_events']})")
    print(f"  pairs needed for the observed DS diff  {res['paired_ds_n_needed']}")
    print(f"  pairs needed for 5 DS points           {res['paired_ds_n_needed_target']}")
    print(f"  episodes per cell for the observed collision ratio  {res['paired_collision_n_needed']}")
    print(f"  episodes per cell for a collision ratio of 2        {res['paired_collision_n_needed_target']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
