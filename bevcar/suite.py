"""Closed-loop suites: every scenario x seed, with common random numbers across perception modes.

Usage::

    python -m bevcar.suite scenarios/suites/default.yaml --perception surrogate --corruption night \\
        --severity 3 --seeds 20 --out runs/sur_night [--resume] [--executor ray [--address ADDR]]
    python -m bevcar.suite sweep --out runs/sweep --executor ray --workers 2 --resume [--cells a,b]

A **sweep** suite (one with ``cells``, e.g. ``scenarios/suites/sweep.yaml``) runs every cell
(a perception setting: oracle, a surrogate profile with a ``vehicle_error`` / ``map_error`` dose,
a ``measured:*`` profile, the network) on every (scenario, seed), seed-major, so a sweep stopped
early holds about as many episodes in every cell. Each (scenario, seed) drives its oracle once,
the EP reference of all cells. Besides ``summary.*`` it writes ``dose_response.{md,csv,tex}``,
``cell_correlations.{md,csv,tex,json}`` and ``driving_vs_iou.png`` (docs/metrics.md). With
``--executor ray --address ADDR`` (``auto``, or ``ray://HEAD:10001``) the episodes go to an
existing Ray cluster instead of a local one.

Each (scenario, seed) episode runs the BEV planner (:mod:`sim.closedloop.planner`, see
docs/planner.md) on the chosen perception, with the shadow planner on the GT BEV at every step,
and scores it with :mod:`sim.closedloop.recorder`. For non-oracle modes the oracle episode of the
same (scenario, seed) is run too (it is the EP reference and the always-shown oracle row). The
SUMO seed is the episode seed in every mode (common random numbers).

This job's library, :mod:`bevcar.episodes`, assembles the episode: the perception provider (the
network, any model spec, loaded by :func:`bevcar.models.registry.load` because a preset needs
torch, and wrapped in :class:`sim.closedloop.perception.ModelProvider`) and, for a sensor
corruption, one :class:`corruptions.stream.CorruptionStream` per episode seeded with
``--corruption-seed`` (the run's corruption seed, as ``--seed`` of the open-loop sweep; the
corruptions key their draws on frame and scene ids, which hold the episode seed). The environment
passes every rendered frame through the stream before perception. The surrogate has no sensors:
its ``--corruption`` picks the condition it models (night, rain).

Output directory:

* ``episodes.jsonl``: one JSON object per line, appended (and flushed) as each episode ends.
  Schema (stable; the report builder, :mod:`reports.loaders`, reads it):

  - ``scenario`` (str), ``seed`` (int), ``perception`` ("oracle" | "surrogate" | "network"),
    ``model`` (str: "gt", "surrogate:<profile>:<condition>", "<preset>:<weights>"),
    ``corruption`` (str, "none" when clean), ``severity`` (int, 0 when clean), ``condition``
    (day / rain / night), ``backend`` ("sumo" | "highway-env");
  - ``status`` ("ok" | "failed") and ``reason`` ("" when ok; otherwise the SUMO fault /
    exception, e.g. "teleport: ego", "TraCIException: ...");
  - every per-episode metric of :mod:`sim.closedloop.recorder` (``route_completion``,
    ``driving_score``, ``cls``, ``ep``, ``collision``, ``min_ttc_s``, ``phantom_events``,
    ``missed_events``, ``iou_vehicle``, ``iou_vehicle_0-20m`` / ``20-35m`` / ``35-50m``,
    ``iou_corridor``, ``iou_map``, ...: per-episode means of per-frame IoU); NaN is written as null;
  - ``corruption_seed`` (int);
  - ``wall_s`` and ``steps_per_s`` (timing; not part of the summary).

  Written and read with :mod:`bevcontract.records` (whole fsynced lines; the torn-line rule).

* ``summary.{md,csv,tex,json}``: one row per (perception, model, corruption, severity) with means
  over ok episodes (:func:`metrics.driving.aggregate`), DS 95 % bootstrap CI and per-km event
  rates; the IoU columns are means over episodes of per-episode means of per-frame IoU. The
  ``paired_*`` columns compare each cell with its reference cell, the run's oracle, over their
  common (scenario, seed) pairs, and say how many episodes would resolve a DS difference or a
  collision-rate ratio (:mod:`metrics.power`).

``--resume`` skips episodes already in ``episodes.jsonl`` (a torn last line is cut and its episode
redone), so a killed suite continues and ends with the same summary. The run folder is locked
(:class:`bevcontract.records.RunLock`). A SUMO fault in one episode marks it failed with its
reason and the suite goes on; at the end the job names the failed episodes on stderr and exits 1.
Bad arguments (no seeds, an unknown scenario, profile, cell key or corruption): one line on
stderr, exit code 2, before any episode runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bevcontract import records
from bevcontract.errors import UsageError, UsageParser, check_jobs, check_out_folder, run_cli
from bevcar.episodes.cells import build_specs, fill_defaults, suite_extras
from bevcar.episodes.runner import run_suite
from bevcar.episodes.summary import failed_episodes, summarize, write_by_scenario, write_summary
from bevcar.models.registry import parse_model_args

PROG = "python -m bevcar.suite"


def _degrade_arg(text: str) -> tuple[float, float]:
    """``vehicle=1.5,map=2`` -> (1.5, 2.0)."""
    out = {"vehicle": 1.0, "map": 1.0}
    for part in text.split(","):
        key, _, val = part.partition("=")
        if key.strip() not in out:
            raise argparse.ArgumentTypeError(f"unknown degradation {key.strip()!r}; write vehicle=E,map=E")
        try:
            out[key.strip()] = float(val)
        except ValueError:
            raise argparse.ArgumentTypeError(f"degradation {key.strip()} needs a number, got {val!r}") from None
    return out["vehicle"], out["map"]


def _parser() -> UsageParser:
    ap = UsageParser(prog=PROG, description="Run a closed-loop suite (see module docstring).")
    ap.add_argument("suite", help="suite YAML path or name in scenarios/suites/")
    ap.add_argument("--perception", default="oracle")
    ap.add_argument("--corruption", default=None)
    ap.add_argument("--severity", type=int, default=3)
    ap.add_argument("--corruption-seed", type=int, default=0, help="seed of the sensor corruptions (the run's corruption seed)")
    ap.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1 (default: the suite's seeds)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--report-only", action="store_true", help="rewrite the summary, tables and figure of --out from its episodes.jsonl; runs nothing (safe while the run goes on)")
    ap.add_argument("--executor", default="inproc")
    ap.add_argument("--address", default=None, help="ray: attach to a running cluster (e.g. ray://HEAD:10001 or auto)")
    ap.add_argument("--workers", type=int, default=None, help="ray: parallel episodes (default 2)")
    ap.add_argument("--isolate", action="store_true", help="ray: a fresh worker process per episode (max_calls=1)")
    ap.add_argument("--model", default=None, help="model for --perception network: a preset or installed plug-in (python -m bevcar.models list), MODULE:FACTORY or PATH.py:FACTORY[@PYTHON]")
    ap.add_argument("--model-arg", action="append", metavar="KEY=VALUE", help="factory argument of a plug-in model (repeatable)")
    ap.add_argument("--model-args", metavar="FILE.yaml", help="factory arguments of a plug-in model from a YAML mapping")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--profile", default=None, help="surrogate profile: bevcar (= paper:bevcar), paper:camera-only, measured:MODEL:RUN (python -m sim.closedloop.surrogate list)")
    ap.add_argument("--profiles", default=None, help="surrogate profile file of your own fit (measured:* profiles)")
    ap.add_argument("--degrade", type=_degrade_arg, default=(1.0, 1.0), help="surrogate dose: vehicle=E,map=E (1 = the fitted profile)")
    ap.add_argument("--cells", default=None, help="sweep suites: run only these cells (comma-separated names)")
    ap.add_argument("--duration-s", type=float, default=None, help="cap every scenario's duration (CI / smoke runs)")
    ap.add_argument("--iou-every", type=int, default=None, help="score the IoU of every k-th frame (default: the suite's iou_every, else 1)")
    ap.add_argument("--perception-every", type=int, default=1, help="perceive every k-th step and hold (5 = 2 Hz keyframes)")
    return ap


def _check_combinations(args: argparse.Namespace) -> None:
    """Refuse an option that would do nothing with the others given (never ignore it silently);
    then fill in the defaults of the options that were left out."""
    ray_only = [o for o, v in (("--workers", args.workers), ("--address", args.address), ("--isolate", args.isolate or None)) if v is not None]
    if args.executor != "ray" and ray_only:
        raise UsageError(f"{' '.join(ray_only)}: only used with --executor ray; add it, or drop {' '.join(ray_only)}")
    try:
        sweep = "cells" in suite_extras(args.suite)
    except UsageError:
        sweep = True  # an unreadable suite: build_specs names the problem
    if not sweep:  # a sweep's cells may use any of these
        network_only = [o for o, v in (("--model", args.model), ("--model-arg", args.model_arg), ("--model-args", args.model_args),
                                       ("--checkpoint", args.checkpoint)) if v]  # fmt: skip
        if network_only and args.perception != "network":
            raise UsageError(f"{' '.join(network_only)}: only used with --perception network, not {args.perception}; drop it")
        surrogate_only = [o for o, v in (("--profile", args.profile), ("--profiles", args.profiles)) if v]
        if surrogate_only and args.perception != "surrogate":
            raise UsageError(f"{' '.join(surrogate_only)}: only used with --perception surrogate, not {args.perception}; drop it")
    fill_defaults(args)


def _check(args: argparse.Namespace) -> None:
    """Option values that argparse cannot check (raises UsageError naming the option)."""
    check_out_folder(args.out)
    _check_combinations(args)
    if args.executor == "ray" and args.address is None:  # on this machine: one SUMO process per worker
        check_jobs(args.workers, "--workers")
    if args.perception not in ("oracle", "surrogate", "network"):
        raise UsageError(f"unknown perception {args.perception!r}; use oracle, surrogate or network")
    if args.executor not in ("inproc", "ray"):
        raise UsageError(f"unknown executor {args.executor!r}; use inproc or ray")
    if args.perception_every < 1:
        raise UsageError("--perception-every must be >= 1")
    if args.iou_every is not None and args.iou_every < 1:
        raise UsageError("--iou-every must be >= 1")
    if args.seeds is not None and args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    if not 1 <= args.severity <= 5:
        raise UsageError("--severity must be in 1..5")
    if args.corruption_seed < 0:
        raise UsageError("--corruption-seed must be >= 0")
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.checkpoint and not Path(args.checkpoint).is_file():
        raise UsageError(f"checkpoint not found: {args.checkpoint}")
    args.model_args = parse_model_args(args.model_arg, args.model_args)


def main(argv: list[str] | None = None) -> int:
    """Entry point: bad input is one line on stderr and exit code 2; failed episodes exit 1."""

    def body() -> int:
        try:
            args = _parser().parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        _check(args)
        out = Path(args.out)
        if args.report_only:
            if not (out / "episodes.jsonl").is_file():
                raise UsageError(f"--report-only: {out / 'episodes.jsonl'} not found; run the suite into --out first")
            recs = records.read(out / "episodes.jsonl").records
            print(write_summary(summarize(recs), out))
            write_by_scenario(recs, out)
            return 0
        specs = build_specs(args)
        run_suite(specs, out, resume=args.resume, executor=args.executor, address=args.address, workers=args.workers, isolate=args.isolate)
        failed = failed_episodes(records.read(out / "episodes.jsonl").records)
        if failed:
            names = "; ".join(f"{r.get('cell') or r.get('perception')} {r['scenario']} seed {r['seed']}: {r.get('reason', '')}" for r in failed[:20])
            more = f" (and {len(failed) - 20} more)" if len(failed) > 20 else ""
            print(f"{PROG}: {len(failed)} episode(s) failed: {names}{more}", file=sys.stderr)
            return 1
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    raise SystemExit(main())
