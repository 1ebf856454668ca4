"""Evaluate BEVCar under corruptions: ``python -m bevcar.robustness --corruption night``.

With no dataset and no download it evaluates the project's shipped model on simulator frames it
generates, spread over scenarios and episodes (:mod:`bevcar.eval_frames`); ``--net MAP.net.xml``
evaluates on any SUMO network with random traffic and a random ego route, ``--data nuscenes`` on
a nuScenes-format dataset. ``--preset robobev`` runs the RoboBEV / nuScenes-C corruption set at
its three levels under its names.

Every argument is checked before anything is written to ``--out``; a bad one is one ``error:``
line and exit status 2. Every (model, run, frame) result is appended to ``--out/records*.jsonl``
as soon as the frame is done, as raw IoU counts; the summary is always rebuilt from those counts,
so a killed run restarted with ``--resume`` skips finished frames and ends with the same numbers.
Records follow :mod:`bevcontract.records`: a last line without its newline was cut by a kill,
so its frame is not counted as done; ``--resume`` cuts it and computes that frame again. A run
folder is locked while a process computes into it. ``run.json``, ``summary.json`` and every table
caption name the weights (file, sha256, training provenance or UNTRAINED) and what was evaluated.

Scale-out: ``--shard K/N`` evaluates frames K, K+N, ... into its own records file (one lock per
shard); under torchrun (``torchrun --nproc-per-node G -m bevcar.robustness ...``) the shard is
taken from RANK and WORLD_SIZE and each rank uses its own GPU. When all shards are done, run the
same command once more with ``--resume`` (no shard) to merge them into the summary. ``--jobs N``
does all of that on one machine: N shard processes with ``cores // N`` threads each, then the merge.

Exit status: 0 with a complete summary (or a finished shard), 1 when an unsharded run or a merge
ends with frames missing (``summary.json`` says ``complete: false``), 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from bevcontract import CONDITIONS
from bevcontract.errors import UsageError, check_jobs, check_out_folder, run_cli
from bevcar.eval_frames import DATA_SOURCES, DEFAULT_CONDITIONS, DEFAULT_FRAMES, DEFAULT_SCENARIOS, MAX_SEED, nuscenes_split
from bevcar.models import registry
from bevcar.openloop.config import CLEAN, PROG, EvalArgs, RunKey
from bevcar.openloop.evaluate import check_device, evaluate, prepare
from bevcar.openloop.shards import run_shard_processes
from bevcar.openloop.tables import sanity_lines, write_outputs
from corruptions import CorruptionError, get_corruption, list_corruptions
from corruptions.registry import PRESETS as CORRUPTION_PRESETS
from corruptions.registry import ROBOBEV_LEVELS
from metrics.intervals import ci_text
from reports.format import to_text
from scenarios import ScenarioError
from sim.frame_source import EVAL_SEED_OFFSET, NET_SUFFIXES, checked_scenario, net_scenario

DEFAULT_CORRUPTION = "night"
#: Exit status of an unsharded run (or a merge) whose summary misses frames.
EXIT_INCOMPLETE = 1


# ----------------------------------------------------------------------------- argument parsing


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Evaluate a BEV model (a BEVCar preset or any plug-in) clean and under corruptions; writes per-frame records and tables.",
    )
    p.add_argument("--corruption", help=f"NAME[,NAME...] or 'all' (python -m corruptions list); default {DEFAULT_CORRUPTION}")
    p.add_argument("--severity", help="1-5, a list like 1,3,5, a range like 2-4, or 'all' (default)")
    p.add_argument("--preset", choices=sorted(CORRUPTION_PRESETS), help="a benchmark's corruption set at its levels, under its names")
    p.add_argument("--data", default="sim", choices=list(DATA_SOURCES))
    p.add_argument("--dataroot", help="nuScenes root folder (with --data nuscenes)")
    p.add_argument("--version", help="nuScenes version, e.g. v1.0-mini (default v1.0-trainval; with --data nuscenes)")
    p.add_argument("--split", help="nuScenes split: train, val, mini_val, drn (day/rain/night val, the default), all")
    p.add_argument("--model", default="tiny", help="model(s), comma separated: a preset or installed plug-in (python -m bevcar.models list), MODULE:FACTORY or PATH.py:FACTORY, optionally @PYTHON to run it in another interpreter")
    p.add_argument("--model-arg", action="append", metavar="KEY=VALUE", help="factory argument of a plug-in model (repeatable; one --model only)")
    p.add_argument("--model-args", metavar="FILE.yaml", help="factory arguments of a plug-in model from a YAML mapping (--model-arg entries override it)")
    p.add_argument("--checkpoint", help="weights file of a BEVCar preset (released BEVCar .pth or this project's .pt)")
    p.add_argument("--frames", default=str(DEFAULT_FRAMES), help=f"frames to evaluate, one per simulated episode, spread over the scenarios and conditions, or over the nuScenes split ('all': every sample); default {DEFAULT_FRAMES}")
    p.add_argument("--seed", type=int, default=0, help=f"seed of the corruptions and of the simulated scenes (0..{MAX_SEED - 1})")
    p.add_argument("--out", default="runs/robustness", help="output folder")
    p.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--shard", help="K/N: evaluate only frames K, K+N, ... (merge with --resume)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes on this machine, each a shard with its share of the CPU threads; merged at the end (default 1)")
    p.add_argument("--scenarios", help=f"sim scenario names or YAML paths (default {','.join(DEFAULT_SCENARIOS)})")
    p.add_argument("--net", metavar="NET.net.xml", help="evaluate on this SUMO network: random traffic (20 vehicles per car-lane km) and a random ego route")
    p.add_argument("--conditions", help=f"sim: rendered conditions, each scenario in each in turn (default {','.join(DEFAULT_CONDITIONS)})")
    p.add_argument("--baseline", help="summary.json of a baseline run with the same corruptions, for mCE")
    return p



def _names(text: str, option: str, what: str) -> list[str]:
    """Comma-separated names; empty items dropped, an empty list or a repeated name refused."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise UsageError(f"{option} {text!r} names no {what}; give NAME[,NAME...]")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise UsageError(f"{option} names {dupes} more than once; give each {what} once")
    return names


def parse_severities(text: str) -> list[int]:
    """``all``, ``3``, ``1,3,5``, ``2-4`` or ``1,3-5`` -> sorted severities in 1..5."""
    if text == "all":
        return [1, 2, 3, 4, 5]
    out: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise UsageError(f"--severity {text!r}: use 1-5, a list like 1,3,5, a range like 2-4, or 'all'") from None
        if a > b:
            raise UsageError(f"--severity {text!r}: the range {part.strip()} is empty; write LOW-HIGH, e.g. 1-3")
        out.update(range(a, b + 1))
    if not out or min(out) < 1 or max(out) > 5:
        raise UsageError(f"--severity {text!r}: severities run from 1 to 5")
    return sorted(out)


def _corruption_runs(ns: argparse.Namespace) -> tuple[list[str], list[int], list[RunKey]]:
    """(corruptions, severities, runs) of --corruption/--severity or of --preset."""
    if ns.preset:
        if ns.corruption is not None or ns.severity is not None:
            raise UsageError(f"--preset {ns.preset} sets the corruptions and levels; drop --corruption/--severity")
        table = CORRUPTION_PRESETS[ns.preset]
        runs = [
            RunKey(name, sev, f"{bench} {lvl}")
            for bench, (name, sevs) in table.items()
            for lvl, sev in zip(ROBOBEV_LEVELS, sevs, strict=True)
        ]
        return [name for name, _ in table.values()], sorted({r.severity for r in runs}), runs
    text = DEFAULT_CORRUPTION if ns.corruption is None else ns.corruption
    names = list_corruptions() if text == "all" else _names(text, "--corruption", "corruption")
    resolved: dict[str, str] = {}
    for n in names:
        try:
            canonical = get_corruption(n).name
        except CorruptionError as err:
            raise UsageError(f"--corruption: {err}") from None
        if canonical in resolved:
            raise UsageError(f"--corruption names {canonical!r} twice ({resolved[canonical]!r} and {n!r}); give it once")
        resolved[canonical] = n
    sev = parse_severities("all" if ns.severity is None else ns.severity)
    return names, sev, [RunKey(c, s) for c in names for s in sev]


def _scenarios(ns: argparse.Namespace) -> list[str]:
    """The sim scenarios: --scenarios names/YAMLs plus a --net network, each checked."""
    if ns.data != "sim":
        if ns.net or ns.scenarios:
            raise UsageError(f"--net and --scenarios choose simulated scenes; they do not apply to --data {ns.data}")
        return []
    names = [] if ns.scenarios is None and ns.net else _names(ns.scenarios or ",".join(DEFAULT_SCENARIOS), "--scenarios", "scenario")
    for s in names:
        if s.endswith(NET_SUFFIXES):
            raise UsageError(f"--scenarios {s!r} is a SUMO network; pass it with --net")
        try:
            checked_scenario(s)
        except ScenarioError as err:
            raise UsageError(f"--scenarios: {err}") from None
    if ns.net:
        try:
            net_scenario(ns.net)
        except ScenarioError as err:
            raise UsageError(f"--net: {err}") from None
        names.append(str(Path(ns.net).expanduser().resolve()))
    return names


def _frames(ns: argparse.Namespace) -> int:
    """--frames as a count; nuScenes 'all' is the split size, more than the split is refused."""
    text = str(ns.frames).strip()
    if ns.data == "nuscenes":
        if not ns.dataroot:
            raise UsageError("--data nuscenes needs --dataroot (the folder holding the version folder, e.g. v1.0-mini)")
        from bevcar.data.nuscenes import check_dataroot  # noqa: PLC0415 - the devkit only for nuScenes runs

        check_dataroot(ns.dataroot, ns.version)  # a FileFormatError naming the folder and the fix
        n_split = len(nuscenes_split(str(ns.dataroot), ns.version, ns.split))
        if text == "all":
            return n_split
    try:
        n = int(text)
    except ValueError:
        raise UsageError(f"--frames {text!r}: give a positive number ('all' only with --data nuscenes)") from None
    if n <= 0:
        raise UsageError("--frames must be positive")
    if ns.data == "nuscenes" and n > n_split:
        raise UsageError(f"--frames {n}: split {ns.split!r} of {ns.version} has {n_split} samples; pass --frames {n_split} or 'all'")
    return n


def _shard(ns: argparse.Namespace) -> tuple[int, int] | None:
    if ns.shard:
        try:
            k, n = (int(v) for v in ns.shard.split("/"))
        except ValueError:
            raise UsageError(f"--shard {ns.shard!r}: use K/N, e.g. 0/2") from None
        if not (0 <= k < n):
            raise UsageError(f"--shard {ns.shard!r}: need 0 <= K < N")
        return k, n
    try:
        world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    except ValueError:
        raise UsageError("WORLD_SIZE and RANK must be integers (as torchrun sets them)") from None
    return (rank, world) if world > 1 else None


def parse_args(argv: Sequence[str] | None) -> EvalArgs:
    """The validated command line; bad input raises a BoundaryError that names the option.

    Nothing is written here (see :func:`prepare` for the checks that load files).
    """
    ns = build_parser().parse_args(argv)
    given = [f"--{k}" for k in ("dataroot", "version", "split") if getattr(ns, k) is not None]
    if ns.data == "sim" and given:
        raise UsageError(f"{' '.join(given)}: only used with --data nuscenes; the simulator makes its own frames (drop it, or add --data nuscenes)")
    ns.version, ns.split = ns.version or "v1.0-trainval", ns.split or "drn"
    names, sev, runs = _corruption_runs(ns)
    models = _names(ns.model, "--model", "model")
    for m in models:
        registry.check_spec(m)
    model_args = registry.parse_model_args(ns.model_arg, ns.model_args)
    if model_args and len(models) != 1:
        raise UsageError("--model-arg / --model-args need exactly one --model (run each plug-in with its own arguments)")
    if ns.checkpoint and len(models) != 1:
        raise UsageError("--checkpoint needs exactly one --model")
    if ns.checkpoint and Path(ns.checkpoint).is_dir():
        raise UsageError(f"--checkpoint {ns.checkpoint!r} is a folder; pass the weights file inside it")
    if ns.checkpoint and not Path(ns.checkpoint).is_file():
        raise UsageError(f"--checkpoint {ns.checkpoint!r} does not exist")
    if not 0 <= ns.seed < MAX_SEED:
        raise UsageError(
            f"--seed {ns.seed}: use 0..{MAX_SEED - 1} (episode seeds are {EVAL_SEED_OFFSET} + seed + episode; "
            "other values reach the training seeds or SUMO's 32-bit seed limit)"
        )
    if ns.conditions is not None and ns.data != "sim":
        raise UsageError("--conditions applies to --data sim; nuScenes scenes come with their own")
    conditions = _names(ns.conditions or ",".join(DEFAULT_CONDITIONS), "--conditions", "condition") if ns.data == "sim" else ["day"]
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad:
        raise UsageError(f"--conditions {bad}: the renderer draws {list(CONDITIONS)}")
    scenarios = _scenarios(ns)
    frames = _frames(ns)
    shard = _shard(ns)
    check_jobs(ns.jobs)
    if ns.jobs > 1 and shard is not None:
        raise UsageError("--jobs shards the run itself; drop --shard (or RANK/WORLD_SIZE), or use --jobs 1")
    baseline = Path(ns.baseline) if ns.baseline else None
    if baseline is not None and not baseline.is_file():
        raise UsageError(f"--baseline {ns.baseline!r} does not exist (pass a run's summary.json)")
    check_device(ns.device)
    args = EvalArgs(
        corruptions=names, severities=sev, data=ns.data, dataroot=ns.dataroot, version=ns.version,
        split=ns.split, models=models, checkpoint=ns.checkpoint, frames=frames, seed=ns.seed,
        out=check_out_folder(ns.out), resume=ns.resume, device=ns.device, shard=shard, scenarios=scenarios,
        baseline=baseline, conditions=conditions, preset=ns.preset, jobs=ns.jobs, model_args=model_args,
    )  # fmt: skip
    args.runs = [RunKey(CLEAN, 0)] + runs
    return args


def _run(argv: Sequence[str] | None) -> int:
    t0 = time.perf_counter()
    args = parse_args(argv)
    prepare(args)
    if args.jobs > 1:
        failure = run_shard_processes(args, list(sys.argv[1:] if argv is None else argv))
        if failure:
            print(f"{PROG}: {failure}", file=sys.stderr)
            return 1
    summary = evaluate(args)
    table = write_outputs(summary, args.out)
    print(to_text(table))
    for m, block in summary["robustness"].items():
        for metric, b in block.items():
            drops = ", ".join(f"{c} {v:.1f}%" for c, v in b["mean_relative_drop"].items())
            mrr_ci = ci_text(b.get("mRR_ci"))
            line = f"{m} {metric}: clean {b['clean']:.1f}, mRR {b['mRR']:.1f}{' ' + mrr_ci if mrr_ci else ''}; mean relative drop: {drops}"
            if "mCE" in b:
                mce_ci = ci_text(b.get("mCE_ci"))
                line += f", mCE {b['mCE']:.1f}{' ' + mce_ci if mce_ci else ''}"
            print(line)
    for line in sanity_lines(summary):
        print(f"sanity: {line}")
    print(f"wrote {args.out}/summary.{{json,md,csv,tex}} and per-frame records in {time.perf_counter() - t0:.0f} s")
    if not summary["complete"]:
        if args.shard is not None:  # a shard holds its share only; the merge completes the summary
            print("note: this shard's summary covers its frames; merge the shards with --resume (no --shard)")
            return 0
        print(
            f"{PROG}: incomplete: the summary misses frames (shards still running, or scenes that end "
            "early); run again with --resume once the shards are done",
            file=sys.stderr,
        )
        return EXIT_INCOMPLETE
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; bad input prints one ``error:`` line and exits 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    raise SystemExit(main())