"""Closed-loop validation of the measured surrogate against the real network it was fitted to.

Why: a ``measured:*`` profile is fitted open loop (IoU per ring and per map class); it only
stands in for the network in the closed loop if driving with it scores the same. This script
runs the network and its measured surrogate on the same scenarios and seeds (the sweep suite
``scenarios/suites/netcheck.yaml``: cells ``net-<name>`` and ``sur-<name>``, common random
numbers through the episode seed) and prints, per pair, DS, collision rate, at-fault collision
rate, missed obstacles and phantom braking per km, each with its 95 % CI, and whether the two intervals overlap.

Usage::

    nice -n 10 .venv/bin/python benchmarks/network_vs_surrogate.py --out runs/netcheck [--seeds N] \\
        [--pairs tiny-clean,tiny-night@3] [--report-only]

The episodes run through ``python -m bevcar.suite netcheck --out OUT --resume`` (one process,
seed-major, so a run stopped early holds about as many episodes in every cell); it appends every
episode to ``OUT/episodes.jsonl`` as it ends, so rerunning the same command continues where a
killed run stopped. ``--report-only`` runs nothing and compares what the folder holds (safe
while the suite runs). The table goes to stdout and to ``OUT/network_vs_surrogate.{md,json}``.

Intervals: DS is a per-episode mean with a 95 % percentile bootstrap (:func:`metrics.driving.
bootstrap_ci`, 1000 resamples, seed 0); collisions and at-fault collisions per 100 episodes,
missed obstacles and phantom braking per km are counts over an exposure with exact Poisson (Garwood) intervals
(:func:`metrics.stats.poisson_rate_ci`), honest at zero events. Each pair is compared on the
(scenario, seed) episodes that are ok in both cells only. "agree" means the two 95 % intervals
overlap, which is a lenient test (two intervals can overlap while the difference is significant),
so the paired DS difference (network - surrogate over the same episodes, bootstrap CI) is shown
too; cells whose intervals do not overlap are marked ``**``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bevcontract import records  # noqa: E402  (after the path set-up)
from bevcontract.errors import UsageError, check_out_folder, run_cli  # noqa: E402
from metrics.driving import aggregate, bootstrap_ci  # noqa: E402
from metrics.stats import poisson_rate_ci  # noqa: E402
from scenarios import SUITE_DIR  # noqa: E402

PROG = "benchmarks/network_vs_surrogate.py"
NET_PREFIX, SUR_PREFIX = "net-", "sur-"
#: Compared metrics: (key, header, decimals).
METRICS: tuple[tuple[str, str, int], ...] = (
    ("driving_score", "DS", 1),
    ("collisions_per_100ep", "coll./100 ep", 1),
    ("at_fault_per_100ep", "at-fault/100 ep", 1),
    ("missed_per_km", "missed/km", 2),
    ("phantom_per_km", "phantom/km", 2),
)


def suite_pairs(suite_path: Path) -> list[str]:
    """Pair names ``<name>`` for which the suite has both a ``net-<name>`` and a ``sur-<name>`` cell."""
    try:
        data = yaml.safe_load(suite_path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise UsageError(f"cannot read suite {str(suite_path)!r}: {exc}") from None
    names = [c.get("name", "") for c in data.get("cells", []) if isinstance(c, dict)] if isinstance(data, dict) else []
    pairs = [n[len(NET_PREFIX):] for n in names if n.startswith(NET_PREFIX) and SUR_PREFIX + n[len(NET_PREFIX):] in names]
    if not pairs:
        raise UsageError(f"suite {str(suite_path)!r} has no net-<name> / sur-<name> cell pair; add both cells of a pair")
    return pairs


def latest_by_cell(recs: Sequence[Mapping[str, Any]]) -> dict[str, dict[tuple[str, int], dict[str, Any]]]:
    """cell -> (scenario, seed) -> the last record of that episode (a redone episode counts once)."""
    out: dict[str, dict[tuple[str, int], dict[str, Any]]] = {}
    for r in recs:
        out.setdefault(str(r.get("cell") or ""), {})[(str(r.get("scenario")), int(r.get("seed", -1)))] = dict(r)
    return out


def cell_stats(eps: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The compared metrics of one cell's episodes with their 95 % intervals (value, low, high)."""
    agg = aggregate(eps)
    n = len(eps)
    out: dict[str, Any] = {
        "episodes": n,
        "km": agg.get("distance_km", 0.0),
        "iou_vehicle_dataset": agg.get("iou_vehicle_dataset", math.nan),
        "driving_score": (agg.get("driving_score", math.nan), *agg.get("driving_score_ci", (math.nan, math.nan))),
        "missed_per_km": (agg.get("missed_per_km", math.nan), *agg.get("missed_per_km_ci", (math.nan, math.nan))),
        "phantom_per_km": (agg.get("phantom_per_km", math.nan), *agg.get("phantom_per_km_ci", (math.nan, math.nan))),
    }
    for key, name in (("collision", "collisions_per_100ep"), ("collision_at_fault", "at_fault_per_100ep")):
        k = float(sum(bool(r.get(key)) for r in eps))
        rate, lo, hi = poisson_rate_ci(k, float(n), per=100.0)
        out[name] = (math.nan, math.nan, math.nan) if rate is None else (rate, lo, hi)
        out[f"{name}_events"] = int(k)
    return out


def overlap(a: Sequence[float], b: Sequence[float]) -> bool | None:
    """Whether the intervals a = (value, low, high) and b overlap (None when either is undefined)."""
    if not all(v is not None and math.isfinite(float(v)) for v in (*a[1:], *b[1:])):
        return None
    return float(a[1]) <= float(b[2]) and float(b[1]) <= float(a[2])


def compare(recs: Sequence[Mapping[str, Any]], pairs: Sequence[str]) -> list[dict[str, Any]]:
    """One row per pair: both cells' metrics on their common ok episodes, overlap per metric."""
    by_cell = latest_by_cell(recs)
    rows = []
    for name in pairs:
        net = {k: r for k, r in by_cell.get(NET_PREFIX + name, {}).items() if r.get("status") == "ok"}
        sur = {k: r for k, r in by_cell.get(SUR_PREFIX + name, {}).items() if r.get("status") == "ok"}
        common = sorted(set(net) & set(sur))
        row: dict[str, Any] = {"pair": name, "episodes": len(common), "scenarios": sorted({k[0] for k in common})}
        if common:
            row["network"] = cell_stats([net[k] for k in common])
            row["surrogate"] = cell_stats([sur[k] for k in common])
            row["agree"] = {key: overlap(row["network"][key], row["surrogate"][key]) for key, _, _ in METRICS}
            diff = [float(net[k]["driving_score"]) - float(sur[k]["driving_score"]) for k in common
                    if net[k].get("driving_score") is not None and sur[k].get("driving_score") is not None]
            lo, hi = bootstrap_ci(diff)
            row["ds_diff"] = (float(sum(diff) / len(diff)) if diff else math.nan, lo, hi)
            row["per_scenario"] = {
                scn: {side: cell_stats([eps[k] for k in common if k[0] == scn]) for side, eps in (("network", net), ("surrogate", sur))}
                for scn in row["scenarios"]
            }
        rows.append(row)
    return rows


def _ci(v: Sequence[float], dec: int) -> str:
    if not math.isfinite(float(v[0])):
        return "-"
    if not (math.isfinite(float(v[1])) and math.isfinite(float(v[2]))):
        return f"{v[0]:.{dec}f} [-]"
    return f"{v[0]:.{dec}f} [{v[1]:.{dec}f}, {v[2]:.{dec}f}]"


def to_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The comparison table: network and surrogate rows per pair, ``**`` where CIs do not overlap."""
    head = ["pair", "perception", "episodes", "km", "IoU veh (dataset)"] + [h + " [95% CI]" for _, h, _ in METRICS] + ["DS net - sur (paired)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if not r["episodes"]:
            lines.append(f"| {r['pair']} | (no common ok episodes yet) |" + " |" * (len(head) - 2))
            continue
        for side in ("network", "surrogate"):
            s = r[side]
            cells = [r["pair"], side, str(s["episodes"]), f"{s['km']:.2f}", f"{s['iou_vehicle_dataset']:.1f}"]
            for key, _, dec in METRICS:
                mark = " **" if r["agree"][key] is False else ""
                cells.append(_ci(s[key], dec) + mark)
            cells.append(_ci(r["ds_diff"], 1) if side == "network" else "")
            lines.append("| " + " | ".join(cells) + " |")
    verdict = []
    for r in rows:
        if r["episodes"]:
            bad = [h for key, h, _ in METRICS if r["agree"][key] is False]
            text = "95 % CIs overlap on every metric" if not bad else "CIs do not overlap on " + ", ".join(bad)
            lo, hi = r["ds_diff"][1], r["ds_diff"][2]
            if math.isfinite(lo) and math.isfinite(hi) and (lo > 0 or hi < 0):
                text += f"; the paired DS difference {_ci(r['ds_diff'], 1)} excludes 0"
            verdict.append(f"{r['pair']} ({r['episodes']} episodes per cell): {text}")
    caption = (
        "Network vs measured surrogate on the same (scenario, seed) episodes (ok in both cells). DS: mean, 95 % "
        "percentile bootstrap CI (1000 resamples, seed 0); collisions / at-fault collisions per 100 episodes and "
        "missed obstacles and phantom braking per km: exact Poisson 95 % CIs. ** = the two 95 % CIs do not overlap."
    )
    return "\n".join(lines) + "\n\n" + caption + "\n\n" + "\n".join(f"- {v}" for v in verdict) + "\n\n" + scenario_markdown(rows)


def scenario_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per-scenario means (network / surrogate) of each pair: where the cells differ."""
    head = ["pair", "scenario", "episodes", "IoU veh net / sur"] + [f"{h} net / sur" for _, h, _ in METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        for scn, sides in r.get("per_scenario", {}).items():
            n, s = sides["network"], sides["surrogate"]
            cells = [r["pair"], scn, str(n["episodes"]), f"{n['iou_vehicle_dataset']:.1f} / {s['iou_vehicle_dataset']:.1f}"]
            cells += [f"{n[key][0]:.{dec}f} / {s[key][0]:.{dec}f}" for key, _, dec in METRICS]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def suite_command(args: argparse.Namespace, cells: Sequence[str]) -> list[str]:
    """The suite command that runs (or continues) the episodes of the chosen pairs."""
    cmd = [sys.executable, "-m", "bevcar.suite", args.suite, "--out", str(args.out), "--resume", "--cells", ",".join(cells)]
    if args.seeds is not None:
        cmd += ["--seeds", str(args.seeds)]
    if args.executor != "inproc":
        cmd += ["--executor", args.executor, "--workers", str(args.workers)]
    return cmd


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are UsageErrors (one line, exit code 2 through run_cli)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{message} (see --help)")


def _parser() -> _Parser:
    ap = _Parser(prog=PROG, description="Network vs measured surrogate in closed loop (see module docstring).")
    ap.add_argument("--out", required=True, help="run folder (episodes.jsonl; resumed when it exists)")
    ap.add_argument("--suite", default="netcheck", help="sweep suite with net-<name> / sur-<name> cells (default: netcheck)")
    ap.add_argument("--pairs", default=None, help="comma-separated pair names (default: every pair of the suite)")
    ap.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1 (default: the suite's seeds)")
    ap.add_argument("--executor", default="inproc", choices=("inproc", "ray"))
    ap.add_argument("--workers", type=int, default=2, help="ray workers (one per core)")
    ap.add_argument("--report-only", action="store_true", help="run nothing; compare what --out holds")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run (or continue) the suite, then print and write the comparison; bad input exits 2."""

    def body() -> int:
        args = _parser().parse_args(argv)
        out = check_out_folder(args.out)
        suite_path = Path(args.suite) if Path(args.suite).is_file() else SUITE_DIR / f"{args.suite}.yaml"
        if not suite_path.is_file():
            raise UsageError(f"suite {args.suite!r} not found; pass a suite YAML path or a name in scenarios/suites/")
        pairs = suite_pairs(suite_path)
        if args.pairs:
            want = [p.strip() for p in args.pairs.split(",") if p.strip()]
            unknown = [p for p in want if p not in pairs]
            if unknown:
                raise UsageError(f"--pairs names unknown pair(s) {unknown}; the suite has {pairs}")
            pairs = want
        rc = 0
        if not args.report_only:
            cells = ["oracle"] + [p + n for n in pairs for p in (NET_PREFIX, SUR_PREFIX)]
            cmd = suite_command(args, cells)
            print("running:", " ".join(cmd[1:]), flush=True)
            rc = subprocess.call(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
            if rc == 2:
                return 2  # the suite refused its arguments (its one line is on stderr)
        path = out / "episodes.jsonl"
        if not path.is_file():
            raise UsageError(f"{str(path)!r} does not exist; run without --report-only first")
        rows = compare(records.read(path).records, pairs)
        md = to_markdown(rows)
        print(md)
        (out / "network_vs_surrogate.md").write_text(md + "\n")
        (out / "network_vs_surrogate.json").write_text(json.dumps(_jsonable(rows), indent=1, sort_keys=True) + "\n")
        return rc

    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
