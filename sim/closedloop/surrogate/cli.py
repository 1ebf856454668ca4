"""``python -m sim.closedloop.surrogate fit | list | validate``: fit, show and check profiles.

Why: the shipped parameters must be regenerable by a command, and a user must be able to fit a
surrogate of their own network per corruption and severity from a robustness run.

* ``fit`` (no ``--from``): fit the paper profiles to the BEVCar paper's tables and write them
  into the shipped file (``sim/closedloop/surrogate_params.json``), replacing those names.
* ``fit --from RUN_DIR [--name NAME]``: read ``records*.jsonl`` of ``python -m bevcar.robustness``
  and fit one ``measured:<model or NAME>:<run>`` profile per (model, corruption@severity), written
  to ``RUN_DIR/surrogate_profiles.json`` unless ``--out`` says otherwise.
* ``list [--profiles FILE]``: the known profiles and the fixed assumptions.
* ``validate [--profile NAME,...] [--profiles FILE]``: regenerate the frames and print target vs
  achieved per cell, on the fit frames and on held-out scenarios.

Every fitted profile records the exact command (without ``--out``), the frame sets with their
fingerprints and the settings, so the same command writes the same numbers.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from bevcontract.errors import BoundaryError, ConfigError, UsageError, UsageParser, check_jobs, run_cli
from sim.closedloop.surrogate.fit import (
    FIT_SCENARIOS,
    FIT_SEED,
    MIN_FIT_FRAMES,
    VALIDATION_SCENARIOS,
    VALIDATION_SEED,
    FitSettings,
    FrameSet,
    check_frames,
    fingerprint,
    fit_measured,
    fit_paper,
    frameset_meta,
    gt_frames,
    records_tables,
    report_rows,
)
from sim.closedloop.surrogate.model import FIXED_ASSUMPTIONS, fixed
from sim.closedloop.surrogate.profiles import (
    PAPER_PROFILES,
    PAPER_TARGETS,
    PROFILES_FORMAT,
    all_profiles,
    read_profiles_file,
    resolve_profile,
    shipped_path,
)

PROG = "python -m sim.closedloop.surrogate"
USER_FILE = "surrogate_profiles.json"


def fixed_fingerprint() -> str:
    """Hash of the fixed assumptions' values: a profile fitted under other values is stale."""
    vals = {k: v["value"] for k, v in FIXED_ASSUMPTIONS.items()}
    return hashlib.sha256(json.dumps(vals, sort_keys=True).encode()).hexdigest()[:16]


def _csv(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip()) if text != "none" else ()


def _parser() -> UsageParser:
    ap = UsageParser(prog=PROG, description="Fit, list and validate surrogate perception profiles.")
    sub = ap.add_subparsers(dest="cmd", parser_class=UsageParser)
    f = sub.add_parser("fit", help="fit paper profiles, or measured ones with --from RUN_DIR")
    f.add_argument("--from", dest="from_dir", default=None, help="a 'python -m bevcar.robustness' --out folder")
    f.add_argument("--name", default=None, help="profile name instead of the model's (one model only)")
    f.add_argument("--model", default=None, help="with --from: fit only these models (comma separated)")
    f.add_argument("--paper", default=",".join(PAPER_PROFILES), help="paper profiles to fit (comma separated)")
    f.add_argument("--out", default=None, help="profile file to write (merged by name)")
    f.add_argument("--scenarios", default=",".join(FIT_SCENARIOS), help="fit frames: scenarios")
    f.add_argument("--seed", type=int, default=FIT_SEED, help="fit frames: first episode seed")
    f.add_argument("--episodes", type=int, default=4, help="fit frames: episodes per scenario")
    f.add_argument("--frames-per-episode", type=int, default=8)
    f.add_argument("--validate-scenarios", default=",".join(VALIDATION_SCENARIOS), help="held-out scenarios, or 'none'")
    f.add_argument("--validate-seed", type=int, default=VALIDATION_SEED)
    f.add_argument("--validate-episodes", type=int, default=3)
    f.add_argument("--repeats", type=int, default=2, help="noise draws per evaluation")
    f.add_argument("--iters", type=int, default=12, help="bisection iterations")
    f.add_argument("--jobs", type=int, default=1, help="profiles fitted in parallel processes (same result)")
    for name in ("list", "validate"):
        p = sub.add_parser(name)
        p.add_argument("--profiles", default=None, help="a profile file of your own (from fit --from)")
        if name == "validate":
            p.add_argument("--profile", default=None, help="names (comma separated); default: all")
    return ap


def _command(args: argparse.Namespace) -> str:
    """The canonical fit command (every option spelled out, --out left off)."""
    parts = ["python", "-m", "sim.closedloop.surrogate", "fit"]
    if args.from_dir is not None:
        parts += ["--from", args.from_dir]
        if args.name:
            parts += ["--name", args.name]
        if args.model:
            parts += ["--model", args.model]
    else:
        parts += ["--paper", args.paper]
    parts += [
        "--scenarios", args.scenarios, "--seed", str(args.seed), "--episodes", str(args.episodes),
        "--frames-per-episode", str(args.frames_per_episode),
        "--validate-scenarios", args.validate_scenarios or "none", "--validate-seed", str(args.validate_seed),
        "--validate-episodes", str(args.validate_episodes),
        "--repeats", str(args.repeats), "--iters", str(args.iters),
    ]  # fmt: skip
    return shlex.join(parts)


def _check_fit_args(args: argparse.Namespace) -> None:
    for opt in ("episodes", "frames_per_episode", "repeats", "iters", "jobs"):
        if getattr(args, opt) < 1:
            raise UsageError(f"--{opt.replace('_', '-')} must be >= 1")
    check_jobs(args.jobs)
    if args.validate_episodes < 0:
        raise UsageError("--validate-episodes must be >= 0")
    if not _csv(args.scenarios):
        raise UsageError("--scenarios needs at least one scenario name")
    if args.from_dir is None:
        unknown = [p for p in _csv(args.paper) if p not in PAPER_TARGETS]
        if unknown or not _csv(args.paper):
            raise ConfigError(f"--paper: unknown paper profile(s) {unknown}; use any of {', '.join(PAPER_PROFILES)}")
        if args.name or args.model:
            raise UsageError("--name / --model need --from RUN_DIR (a robustness run)")
    if args.episodes * args.frames_per_episode * len(_csv(args.scenarios)) < MIN_FIT_FRAMES:
        raise UsageError(
            f"--episodes x --frames-per-episode x scenarios gives fewer than {MIN_FIT_FRAMES} frames; "
            f"a fit needs at least {MIN_FIT_FRAMES}"
        )


def _frame_sets(args: argparse.Namespace) -> tuple[FrameSet, FrameSet | None]:
    fit_fs = FrameSet(_csv(args.scenarios), args.seed, args.episodes, args.frames_per_episode)
    val = _csv(args.validate_scenarios)
    overlap = sorted(set(val) & set(fit_fs.scenarios))
    if overlap:
        raise UsageError(f"--validate-scenarios must be scenarios the fit never sees; {overlap} are in --scenarios")
    val_fs = FrameSet(val, args.validate_seed, args.validate_episodes, args.frames_per_episode) if val and args.validate_episodes else None
    return fit_fs, val_fs


def _load_frames(fs: FrameSet | None, what: str) -> list[Any]:
    if fs is None:
        return []
    try:
        return gt_frames(fs)
    except BoundaryError:
        raise
    except (KeyError, FileNotFoundError) as exc:
        raise UsageError(f"{what}: cannot load scenario ({exc}); see scenarios/README.md for the names") from None


def _fit(args: argparse.Namespace) -> int:
    _check_fit_args(args)
    settings = FitSettings(repeats=args.repeats, iters=args.iters)
    jobs: list[tuple[str, dict[str, Any], dict[str, Any]]] = []  # (name, targets, source)
    if args.from_dir is not None:
        run_dir = Path(args.from_dir)
        tables, files = records_tables(run_dir)
        models = _csv(args.model) if args.model else tuple(sorted({m for m, _ in tables}))
        missing = [m for m in models if m not in {k[0] for k in tables}]
        if missing:
            raise UsageError(f"--model {missing} not in the records of {run_dir}; there: {sorted({k[0] for k in tables})}")
        if args.name and len(models) != 1:
            raise UsageError(f"--name needs one model, the records hold {list(models)}; add --model M")
        for (model, run), t in tables.items():
            if model not in models:
                continue
            if t["frames"] < MIN_FIT_FRAMES:
                raise UsageError(
                    f"--from {run_dir}: {model} {run} has {t['frames']} evaluated frames, a fit needs at "
                    f"least {MIN_FIT_FRAMES}; rerun the robustness job with --frames {MIN_FIT_FRAMES} or more"
                )
            label = args.name or model
            src = {
                "records": [f.name for f in files], "model": model, "run": run, "frames": t["frames"],
                "fingerprint": t["fingerprint"], "weights": _weights(run_dir, model), "run_args": _run_args(run_dir),
            }  # fmt: skip
            jobs.append((f"measured:{label}:{run}", t["table"], src))
        out = Path(args.out) if args.out else run_dir / USER_FILE
    else:
        for name in _csv(args.paper):
            jobs.append((name, PAPER_TARGETS[name], {"paper": "Schramm et al., BEVCar, IROS 2024, nuScenes val"}))
        out = Path(args.out) if args.out else shipped_path()
    existing: dict[str, Any] = {}
    if out.exists():
        existing = read_profiles_file(out)["profiles"]
    fit_fs, val_fs = _frame_sets(args)
    fit_t = _load_frames(fit_fs, "fit frames")
    check_frames(fit_t, "fit frames")
    val_t = _load_frames(val_fs, "validation frames")
    meta = {
        "command": _command(args),
        "fit_frames": frameset_meta(fit_fs, fit_t),
        "validation_frames": frameset_meta(val_fs, val_t) if val_fs else None,
        "settings": {"repeats": settings.repeats, "iters": settings.iters, "seed": settings.seed},
        "fixed_assumptions": fixed_fingerprint(),
    }
    for name, _, _ in jobs:
        print(f"fitting {name} on {len(fit_t)} frames ...", file=sys.stderr, flush=True)
    # Profiles are independent and each fit is deterministic (explicit seeds), so --jobs only
    # changes the wall time; the file is rewritten as each profile lands, so a killed fit keeps them.
    if args.jobs > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(args.jobs, len(jobs)), initializer=_init_worker, initargs=(fit_t, val_t, settings)) as pool:
            futures = {pool.submit(_fit_one, name, targets, src, meta): name for name, targets, src in jobs}
            results = (f.result() for f in as_completed(futures))
            _collect(results, existing, out)
    else:
        _init_worker(fit_t, val_t, settings)
        _collect((_fit_one(name, targets, src, meta) for name, targets, src in jobs), existing, out)
    print(f"wrote {len(jobs)} profile(s) to {out}")
    return 0


_WORKER: dict[str, Any] = {}


def _init_worker(fit_t: Any, val_t: Any, settings: FitSettings) -> None:
    """The frames and settings every profile fit of one command shares (once per process)."""
    _WORKER.update(fit_t=fit_t, val_t=val_t, settings=settings)


def _fit_one(name: str, targets: dict[str, Any], src: dict[str, Any], meta: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Fit one profile (measured from a records table, or paper) with its report rows."""
    fit_t, val_t, settings = _WORKER["fit_t"], _WORKER["val_t"], _WORKER["settings"]
    if src.get("model"):
        prof = fit_measured(targets, fit_t, settings)
        prof["targets"] = {k: round(v, 4) for k, v in targets.items()}
    else:
        prof = fit_paper(name, fit_t, settings)
        prof["targets"] = json.loads(json.dumps(targets))
    prof["fit"] = {**meta, "source": src}
    prof["report"] = report_rows(prof, fit_t, val_t, settings)
    return name, prof


def _collect(results: Iterable[tuple[str, dict[str, Any]]], existing: dict[str, Any], out: Path) -> None:
    """Merge each fitted profile into ``existing`` and rewrite ``out`` as it lands."""
    for name, prof in results:
        existing[name] = prof
        print(f"## {name}\n\n{rows_markdown(prof['report'])}\n", flush=True)
        _write_profiles(out, existing)


def _weights(run_dir: Path, model: str) -> dict[str, Any] | None:
    """Which model the run evaluated under the name ``model`` (from its run.json): a preset's weights
    file and sha256, a plug-in's spec, version, arguments and source sha256."""
    try:
        prov = json.loads((run_dir / "run.json").read_text())["provenance"][model]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    keys = ("weights", "sha256", "trained", "spec", "kind", "version", "factory_args", "source_sha256")
    return {k: prov.get(k) for k in keys if k in prov}  # a preset's weights, or a plug-in's identity


def _run_args(run_dir: Path) -> dict[str, Any] | None:
    """What the robustness run evaluated (from its run.json): enough to rerun it."""
    try:
        run = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return None
    keys = ("data", "models", "corruptions", "severities", "frames", "seed", "scenarios", "conditions")
    return {k: run.get(k) for k in keys} if isinstance(run, dict) else None


def _write_profiles(out: Path, profiles: dict[str, Any]) -> None:
    data = {
        "format": PROFILES_FORMAT,
        "note": "surrogate profiles written by 'python -m sim.closedloop.surrogate fit' (each profile's "
        "fit.command regenerates it); fixed assumptions: sim/closedloop/surrogate/model.py FIXED_ASSUMPTIONS",
        "profiles": {k: profiles[k] for k in sorted(profiles)},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(out)


def rows_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """A markdown table of report rows (cell, condition, target, fit goal, fit, held-out)."""

    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.1f}"

    lines = ["| cell | condition | target | fit goal | achieved (fit frames) | achieved (held-out) |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['cell']} | {r['condition']} | {f(r['target'])} | {f(r['fit_goal'])} | {f(r['fit'])} | {f(r['held_out'])} |" for r in rows]
    return "\n".join(lines)


def _list(args: argparse.Namespace) -> int:
    profs = all_profiles(args.profiles)
    print("| profile | kind | source | fit frames | miss 0-20 / 20-35 / 35-50 m | FP blobs / frame | status |")
    print("|---|---|---|---|---|---|---|")
    for name in sorted(profs):
        p = profs[name]
        fit = p.get("fit", {})
        src = fit.get("source", {})
        where = f"{src.get('model')} {src.get('run')} ({src.get('frames')} frames)" if "model" in src else "paper tables"
        status = "ok" if fit.get("fixed_assumptions") == fixed_fingerprint() else "stale: fixed assumptions changed, refit"
        miss = " / ".join(f"{m:.3f}" for m in p["params"]["miss"])
        fp = p["params"].get("fp_rate")
        ph = p["params"].get("phantoms")
        if ph is not None:
            rings = " / ".join(f"{v:.2f}" for v in ph["per_frame_rings"])
            fp_txt = f"{rings} per ring, {ph['blob_cells']:.0f} cells (fitted)"
        else:
            fp_txt = f"{fp:.2f} (fitted)" if fp is not None else f"{fixed('fp_rate'):.2f} (fixed)"
        print(f"| {name} | {p['kind']} | {where} | {fit.get('fit_frames', {}).get('n_frames')} | {miss} | {fp_txt} | {status} |")
    print("\naliases: bevcar = paper:bevcar, camera-only = paper:camera-only\n\nfixed assumptions (not fitted):\n")
    for k, v in FIXED_ASSUMPTIONS.items():
        print(f"- {k} = {json.dumps(v['value'])}: {v['reason']}")
    return 0


def _validate(args: argparse.Namespace) -> int:
    profs = all_profiles(args.profiles)
    names = [resolve_profile(n, args.profiles) for n in _csv(args.profile)] if args.profile else sorted(profs)
    cache: dict[str, list[Any]] = {}
    for name in names:
        prof = profs[name]
        fit = prof["fit"]
        sets = []
        for key in ("fit_frames", "validation_frames"):
            m = fit.get(key)
            if not m:
                sets.append([])
                continue
            fs = FrameSet(tuple(m["scenarios"]), m["seed"], m["episodes"], m["frames_per_episode"], m["stride"], m["warmup_steps"])
            ck = json.dumps([fs.scenarios, fs.seed, fs.episodes, fs.frames_per_episode, fs.stride, fs.warmup_steps])
            if ck not in cache:
                cache[ck] = gt_frames(fs)
            t = cache[ck]
            if fingerprint(t) != m["fingerprint"]:
                print(f"note: {name}: the {key.replace('_', ' ')} changed since the fit (scenarios edited?); refit with: {fit['command']}")
            sets.append(t)
        st = fit["settings"]
        rows = report_rows(prof, sets[0], sets[1], FitSettings(st["repeats"], st["iters"], st["seed"]))
        print(f"## {name}\n\nfit: {fit['command']}\n\n{rows_markdown(rows)}\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: bad input is one line on stderr and exit code 2."""

    def body() -> int:
        try:
            args = _parser().parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        if args.cmd == "fit":
            return _fit(args)
        if args.cmd == "list":
            return _list(args)
        if args.cmd == "validate":
            return _validate(args)
        raise UsageError("give a command: fit, list or validate (see --help)")

    return run_cli(PROG, body)
