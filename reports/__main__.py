"""CLI: ``python -m reports build RUN_DIR... --out DIR`` and ``python -m reports demo --out DIR``.

Errors in the input (a dir that is no run, a broken file) print one ``error:`` line and exit 2.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

from bevcontract.errors import UsageError, check_out_folder, run_cli
from reports.build import build_report
from reports.demo import run_demo

PROG = "python -m reports"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Robustness report: tables, figures, HTML."
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="report of existing robustness runs and closed-loop suites")
    b.add_argument(
        "runs", nargs="+", help="run directories (bevcar.robustness --out, bevcar.suite --out)"
    )
    b.add_argument("--out", required=True, help="report folder")
    b.add_argument(
        "--no-qualitative", action="store_true", help="skip the BEV panels (they re-run the models)"
    )
    b.add_argument("--mce-baseline", metavar="MODEL", help="model of the runs to take mCE against")
    b.add_argument(
        "--no-episode", action="store_true", help="skip the rendered demo episode (strip and GIF)"
    )
    d = sub.add_parser(
        "demo", help="small corruption sweep (+ closed-loop suite if available), then the report"
    )
    d.add_argument("--out", required=True, help="folder for the runs and the report")
    d.add_argument("--frames", type=int, default=8, help="frames of the corruption sweep")
    d.add_argument("--seeds", type=int, default=2, help="episode seeds per suite cell")
    return p


def _run(argv: Sequence[str] | None) -> int:
    ns = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    if ns.cmd == "build":
        index = build_report(
            [Path(r) for r in ns.runs],
            check_out_folder(ns.out),
            qualitative=not ns.no_qualitative,
            episode=not ns.no_episode,
            mce_baseline=ns.mce_baseline,
        )
    else:
        if ns.frames <= 0:
            raise UsageError(f"--frames must be positive, got {ns.frames}")
        if ns.seeds <= 0:
            raise UsageError(f"--seeds must be positive, got {ns.seeds}")
        index = run_demo(check_out_folder(ns.out), frames=ns.frames, seeds=ns.seeds)
    print(f"wrote {index} and {index.with_suffix('.md')} in {time.perf_counter() - t0:.0f} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; bad input (no run dir, a broken file) prints one line and exits 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    raise SystemExit(main())
