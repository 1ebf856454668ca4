"""Evaluate BEVCar under corruptions: ``python -m bevcar.robustness --corruption night``.

With no dataset and no download it evaluates the project's shipped model on simulator frames it
generates, spread over scenarios and episodes (:mod:`bevcar.frames`); ``--net MAP.net.xml``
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
import contextlib
import json
import os
import subprocess
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from bevcontract import CONDITIONS, MAP_CLASSES, SensorFrame, records
from bevcontract.errors import FileFormatError, UsageError, check_jobs, check_out_folder, run_cli
from bevcontract.model import ModelError
from bevcar.frames import DATA_SOURCES, DEFAULT_CONDITIONS, DEFAULT_FRAMES, DEFAULT_RENDER_HW, DEFAULT_SCENARIOS, MAX_SEED, EvalFrames, eval_stream, nuscenes_split
from bevcar.models import registry
from bevcar.models.registry import CheckedModel
from corruptions import CorruptionError, CorruptionStream, get_corruption, list_corruptions
from corruptions.registry import PRESETS as CORRUPTION_PRESETS
from corruptions.registry import ROBOBEV_LEVELS
from metrics.intervals import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    INTERVAL_NOTE,
    ci_text,
    drop_text,
    flag_text,
    open_loop_intervals,
    severity_flags,
)
from metrics.iou import IoUAccumulator
from metrics.robustness import mce, mean_relative_drop, mrr, relative_drop
from reports.format import Column, Table, to_csv, to_latex, to_markdown, to_text
from scenarios import ScenarioError
from sim.frame_source import EVAL_SEED_OFFSET, NET_SUFFIXES, checked_scenario, net_scenario

PROG = "python -m bevcar.robustness"
#: ``run.json["job"]``: how a resumed run recognises a folder this job wrote.
JOB = "bevcar.robustness"
#: Version of the run folder layout; a run of another version is not resumed into.
RUN_FORMAT = 2
CLEAN = "clean"
DEFAULT_CORRUPTION = "night"
#: Fields every record of this job holds (a folder whose records lack them is someone else's).
RECORD_FIELDS = ("model", "run", "frame_index", "sums")
#: Exit status of an unsharded run (or a merge) whose summary misses frames.
EXIT_INCOMPLETE = 1
#: How summaries and tables name a corruption preset's benchmark.
PRESET_TITLES = {"robobev": "RoboBEV"}


@dataclass(frozen=True)
class RunKey:
    """One evaluation condition: clean, or a corruption at a severity (and its benchmark name)."""

    corruption: str
    severity: int
    label: str | None = None  #: e.g. "Brightness easy" for ``--preset robobev``

    @property
    def key(self) -> str:
        return CLEAN if self.corruption == CLEAN else f"{self.corruption}@{self.severity}"


@dataclass
class EvalArgs:
    """The parsed and validated command line (``prepare`` adds the models and the baseline)."""

    corruptions: list[str]
    severities: list[int]
    data: str
    dataroot: str | None
    version: str
    split: str
    models: list[str]  #: specs as given (presets, plug-in names, MODULE:FACTORY, PATH.py:FACTORY[@PYTHON])
    checkpoint: str | None
    frames: int
    seed: int
    out: Path
    resume: bool
    device: str
    shard: tuple[int, int] | None
    scenarios: list[str]
    baseline: Path | None
    conditions: list[str] = field(default_factory=lambda: ["day"])
    preset: str | None = None
    jobs: int = 1
    model_args: dict[str, Any] = field(default_factory=dict)
    runs: list[RunKey] = field(default_factory=list)
    #: model name (records, tables) -> the loaded model, in --model order (set by prepare)
    loaded: dict[str, CheckedModel] = field(default_factory=dict)
    provenance: dict[str, dict[str, Any]] = field(default_factory=dict)
    baseline_results: dict[str, Any] | None = None

    def identity(self) -> dict[str, Any]:
        """What must match between a run and its --resume (written to ``run.json``)."""
        return {
            "job": JOB, "format": RUN_FORMAT,
            "corruptions": self.corruptions, "severities": self.severities, "preset": self.preset,
            "runs": [r.key for r in self.runs], "data": self.data,
            "dataroot": self.dataroot, "version": self.version, "split": self.split,
            "models": self.models, "model_args": self.model_args, "checkpoint": self.checkpoint,
            "frames": self.frames, "seed": self.seed, "scenarios": self.scenarios, "conditions": self.conditions,
            "weights": {m: registry.identity(p) for m, p in self.provenance.items()},
        }  # fmt: skip

    @property
    def names(self) -> list[str]:
        """The models' names (record and table keys), in --model order; known after prepare."""
        return list(self.loaded)

    @property
    def source(self) -> EvalFrames:
        """The frames this run evaluates (the report rebuilds them from ``run.json`` the same way)."""
        return EvalFrames.from_run_args(self.identity())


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


def _resolve_device(name: str) -> str:
    """bevcar.device.resolve_device, imported on use: torch costs ~1.5 s that --help need not pay."""
    from bevcar.device import resolve_device  # noqa: PLC0415

    return resolve_device(name)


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
    _resolve_device(ns.device)
    args = EvalArgs(
        corruptions=names, severities=sev, data=ns.data, dataroot=ns.dataroot, version=ns.version,
        split=ns.split, models=models, checkpoint=ns.checkpoint, frames=frames, seed=ns.seed,
        out=check_out_folder(ns.out), resume=ns.resume, device=ns.device, shard=shard, scenarios=scenarios,
        baseline=baseline, conditions=conditions, preset=ns.preset, jobs=ns.jobs, model_args=model_args,
    )  # fmt: skip
    args.runs = [RunKey(CLEAN, 0)] + runs
    return args


# ----------------------------------------------------------------------------- checks that read files


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise FileFormatError(f"{path} is not valid JSON ({what}); restore it or choose another --out") from None


def load_baseline(args: EvalArgs) -> dict[str, Any] | None:
    """The baseline's results for this run's corruption runs (first model of its summary)."""
    if args.baseline is None:
        return None
    try:
        base = json.loads(args.baseline.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UsageError(f"--baseline {str(args.baseline)!r} is not JSON; pass the summary.json of a baseline run") from None
    results = base.get("results") if isinstance(base, dict) else None
    if not isinstance(results, dict) or not results or not isinstance(next(iter(results.values())), dict):
        raise UsageError(f"--baseline {str(args.baseline)!r} has no results; pass the summary.json of a {PROG} run")
    model, bres = next(iter(results.items()))
    missing = [r.key for r in args.runs if r.corruption != CLEAN and r.key not in bres]
    if missing:
        raise UsageError(
            f"--baseline {str(args.baseline)!r} ({model}) lacks {missing[:6]}{' ...' if len(missing) > 6 else ''}; "
            "pass the summary of a run with the same corruptions and severities"
        )
    return bres


def check_run_folder(args: EvalArgs, *, compare: bool = True) -> None:
    """Refuse to mix this run into another one in ``--out`` (read-only; repeated under the lock).

    ``compare=False`` skips the comparison with the run's identity, which needs the loaded
    models' provenance: the folder checks then run before any model is loaded."""
    out = args.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {str(out)!r} is a file; pass a folder")
    records.check_owner(out, JOB)
    run_file = out / "run.json"
    rec_files = sorted(out.glob("records*.jsonl")) if out.is_dir() else []
    recs = [r for f in records.read_all(rec_files) for r in f.records]
    foreign = next((r for r in recs if any(k not in r for k in RECORD_FIELDS)), None)
    if foreign is not None:
        raise UsageError(f"--out {str(out)!r} holds records that are not {PROG} records; choose another --out")
    if not run_file.is_file():
        if rec_files:
            raise UsageError(f"--out {str(out)!r} holds records*.jsonl but no run.json: not a {PROG} run; choose another --out")
        return
    old = _read_json(run_file, "the run's arguments")
    if not isinstance(old, dict) or old.get("job") != JOB or old.get("format") != RUN_FORMAT:
        raise UsageError(
            f"--out {str(out)!r} holds a run.json that this version of {PROG} did not write; choose another --out"
        )
    joins_existing = args.resume or args.shard is not None
    if not joins_existing:
        if recs:
            raise UsageError(f"--out {str(out)!r} already holds a run; pass --resume or choose another --out")
        return  # a run stopped before its first frame: start it again
    if not compare:
        return
    mine = args.identity()
    old_identity = {k: v for k, v in old.items() if k != "provenance"}
    if old_identity != mine:
        diff = sorted(k for k in old_identity.keys() | mine.keys() if old_identity.get(k) != mine.get(k))
        raise UsageError(f"this command differs from the run in {str(out)!r} in {diff}")
    runs = {r.key for r in args.runs}
    outside = next(
        (r for r in recs if not (0 <= int(r["frame_index"]) < args.frames and r["run"] in runs and r["model"] in args.loaded)),
        None,
    )  # e.g. appended by hand or by another version: refused, never counted
    if outside is not None:
        raise UsageError(
            f"--out {str(out)!r} holds a record outside this run (model {outside['model']!r}, run {outside['run']!r}, "
            f"frame {outside['frame_index']} of {args.frames}); remove it or choose another --out"
        )


def check_out_writable(out: Path) -> None:
    """Create ``--out`` (the last check, after every argument was accepted) and probe it."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise UsageError(f"--out {str(out)!r} is not writable ({err.strerror})") from None


def prepare(args: EvalArgs, log: Callable[[str], None] = print) -> None:
    """Load the models and the baseline and check the run folder: every check before a write.

    The cheap file checks come first, so a bad --baseline or --out is refused before a model is
    loaded; the weights' provenance lines are printed once everything passed."""
    args.device = _device(args)
    args.baseline_results = load_baseline(args)
    check_run_folder(args, compare=False)
    if args.out.is_dir():  # a run in progress there is refused now, not after the models loaded
        with run_locks(args):
            pass
    for spec in args.models:
        model = registry.load(spec, args.model_args, device=args.device, checkpoint=args.checkpoint, seed=args.seed)
        if model.name in args.loaded:
            raise UsageError(
                f"--model {spec!r} is named {model.name!r}, as {args.loaded[model.name].spec!r} is; "
                "records and tables key on the name: give the models distinct names"
            )
        args.loaded[model.name] = model
        args.provenance[model.name] = model.provenance
    check_run_folder(args)
    check_out_writable(args.out)
    for model in args.loaded.values():
        log(model.weights_line)


# ----------------------------------------------------------------------------- records


def records_path(args: EvalArgs) -> Path:
    """This process's records file: one per shard, so shards never append to the same file."""
    return args.out / (f"records-{args.shard[0]}-of-{args.shard[1]}.jsonl" if args.shard else "records.jsonl")


def read_records(out: Path) -> list[dict[str, Any]]:
    """The complete records of every records file of ``out`` (torn last lines do not count)."""
    return [r for f in records.read_all(sorted(out.glob("records*.jsonl"))) for r in f.records]


def _write_json_atomic(path: Path, obj: Any) -> None:
    """Shards of one run write the same run.json: never let one read another's half-written file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    tmp.replace(path)


# ----------------------------------------------------------------------------- evaluation


def _device(args: EvalArgs) -> str:
    device = _resolve_device(args.device)
    if device.startswith("cuda") and args.shard and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    return device


@contextlib.contextmanager
def run_locks(args: EvalArgs) -> Iterator[None]:
    """Lock the run folder: a shard its own lock; an unsharded run (and the merge) every lock, so
    it never computes while a shard of the same folder still does."""
    if args.shard:
        names = [f".lock-{args.shard[0]}-of-{args.shard[1]}"]
    else:
        names = [".lock"] + sorted(p.name for p in args.out.glob(".lock-*-of-*"))
    with contextlib.ExitStack() as stack:
        for name in names:
            stack.enter_context(records.RunLock(args.out, name))
        yield


def evaluate(args: EvalArgs, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) the evaluation of a prepared run and return the summary."""
    with run_locks(args):
        check_run_folder(args)  # again, now that no other process can write here
        _write_json_atomic(args.out / "run.json", {**args.identity(), "provenance": _provenance(args)})
        try:
            _evaluate_locked(args, log)
        except ModelError as err:  # a model that fails mid-run (a worker that died, hung, a bad output)
            kept = len({(r["model"], r["run"], r["frame_index"]) for r in read_records(args.out)})
            if not kept:
                raise
            raise ModelError(f"{err}; the {kept} finished records are kept: rerun with --resume to go on") from err
    return summarise(args)


def run_shard_processes(args: EvalArgs, argv: Sequence[str], log: Callable[[str], None] = print) -> str | None:
    """Evaluate ``--jobs N`` as N shard processes of this same command; None when all succeeded
    (the caller then merges), else one line naming the failed shard and its log.

    Why processes and not threads: most of a frame outside the network (corruptions, collation,
    IoU counting, the simulator) runs in single-threaded NumPy/OpenCV, so one process leaves a
    core idle there; N shards with ``cores // N`` intra-op threads each keep every core busy.
    Shards are the documented ``--shard K/N`` runs (same records, tested equal to one process),
    each logging to ``--out/shard-K-of-N.log``. A failed shard stops the others and is an error
    naming its log; finished frames stay recorded, so ``--resume`` continues.
    """
    n = args.jobs
    threads = max(1, (os.cpu_count() or 1) // n)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    log(f"{n} shard processes, {threads} thread(s) each; logs in {args.out}/shard-K-of-{n}.log")
    procs: list[tuple[int, subprocess.Popen[bytes], Path]] = []
    try:
        for k in range(n):
            log_path = args.out / f"shard-{k}-of-{n}.log"
            cmd = [sys.executable, "-m", JOB, *argv, "--jobs", "1", "--shard", f"{k}/{n}", "--resume"]
            with log_path.open("wb") as fh:
                procs.append((k, subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env), log_path))
        # Poll, so a shard that fails early stops its siblings at once; the bar counts record
        # lines (one per model and run of a frame) as the shards append them.
        per_frame = len(args.loaded) * len(args.runs)
        seen: dict[Path, tuple[int, int]] = {}  # records file -> (bytes read, newlines)
        bar = tqdm(total=args.frames, desc=f"frames ({n} shards)", unit="frame", file=sys.stderr, dynamic_ncols=True)
        failed: tuple[int, int, Path] | None = None
        while failed is None and any(proc.poll() is None for _, proc, _ in procs):
            time.sleep(0.5)
            failed = next(((k, proc.returncode, lp) for k, proc, lp in procs if proc.poll() not in (None, 0)), None)
            for path in args.out.glob("records-*-of-*.jsonl"):
                pos, lines = seen.get(path, (0, 0))
                with path.open("rb") as fh:
                    fh.seek(pos)
                    chunk = fh.read()
                seen[path] = (pos + len(chunk), lines + chunk.count(b"\n"))
            done = min(args.frames, sum(v[1] for v in seen.values()) // per_frame)
            if done > bar.n:
                bar.update(done - bar.n)
        bar.close()
        failed = failed or next(((k, proc.returncode, lp) for k, proc, lp in procs if proc.returncode != 0), None)
        if failed is not None:
            k, code, log_path = failed
            lines = log_path.read_text(errors="replace").strip().splitlines()
            return (
                f"shard {k}/{n} exited with status {code} ({lines[-1] if lines else 'no output'}); see {log_path}, "
                "then rerun the same command with --resume"
            )
    finally:
        for _, proc, _ in procs:
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
    args.resume = True  # the merge joins the run the shards wrote
    return None


def _provenance(args: EvalArgs) -> dict[str, Any]:
    return {m: dict(p) for m, p in args.provenance.items()}


def render_hw(models: Sequence[CheckedModel]) -> tuple[int, int]:
    """The camera size frames are rendered at: the largest any model needs (each model's frames are
    resized to its own size), or the simulator's default when none names one."""
    sizes = [tuple(m.needs.image_hw) for m in models if m.needs.image_hw is not None]
    return max(sizes) if sizes else DEFAULT_RENDER_HW  # type: ignore[return-value]


def _evaluate_locked(args: EvalArgs, log: Callable[[str], None]) -> None:
    models = args.loaded
    image_hw = render_hw(list(models.values()))

    rec_path = records_path(args)
    cut = records.repair(rec_path)  # a kill mid-write: that frame is not done and is redone
    if cut:
        log(f"{rec_path.name}: cut a torn last line ({cut} bytes) left by a kill; its frame is computed again")
    done = {(r["model"], r["run"], r["frame_index"]) for r in read_records(args.out)}
    if len(done) >= args.frames * len(models) * len(args.runs):
        return  # e.g. the merge after --jobs or shards: nothing to compute, no frame to render
    corr = {r.key: get_corruption(r.corruption) for r in args.runs if r.corruption != CLEAN}
    run_sev = {r.key: r.severity for r in args.runs if r.corruption != CLEAN}
    # One corruption stream per run: each sees every clean frame in order (the history temporal
    # corruptions read), whether or not this shard evaluates it. Frames are shared, not copied.
    streams = {key: CorruptionStream(c, run_sev[key], seed=args.seed) for key, c in corr.items()}
    # closed on an error too, so the one-line error message starts a line of its own
    with tqdm(total=args.frames, desc="frames", unit="frame", file=sys.stderr, dynamic_ncols=True) as bar:
        history = any(c.needs_history for c in corr.values())
        index = -1
        for frame, target, evaluated in eval_stream(args.source, image_hw, history=history):
            if not evaluated:  # an earlier keyframe of the scene: history of the temporal corruptions
                for stream in streams.values():
                    stream.push(frame)
                continue
            index += 1
            where = _where(frame)
            mine = args.shard is None or index % args.shard[1] == args.shard[0]
            recs: list[dict[str, Any]] = []
            corrupted: dict[str, SensorFrame] = {}
            for name, model in models.items():
                for run in args.runs:
                    if not mine or (name, run.key, index) in done:
                        continue
                    if run.corruption == CLEAN:
                        f = frame
                    else:
                        if run.key not in corrupted:  # once per frame, shared by all models
                            corrupted[run.key] = streams[run.key](frame)
                        f = corrupted[run.key]
                    # One inference path for every model; a BEVCar preset reuses the clean image
                    # encoding itself when a radar-only corruption leaves the images untouched.
                    probs = model.predict([f])[0]
                    acc = IoUAccumulator()
                    acc.update(probs, target, frame.condition, scene=where["scene"])
                    recs.append({
                        "model": name, "run": run.key, "frame_index": index, "frame_id": frame.frame_id,
                        "condition": frame.condition, **where, "sums": acc.sums(),
                    })  # fmt: skip
            records.append(rec_path, recs)  # one fsynced write per frame: a kill loses at most this frame
            for key, stream in streams.items():
                if key not in corrupted:
                    stream.push(frame)  # not evaluated here: still part of the history
            bar.update(1)
    stats = {k: sum((m.stats or {}).get(k, 0) for m in models.values()) for k in ("forwards", "image_encodes", "reused_outputs")}
    if stats["forwards"] or not args.shard:  # counts of this process (a merge that computes nothing keeps the shards')
        name = f"speed-{args.shard[0]}-of-{args.shard[1]}.json" if args.shard else "speed.json"
        (args.out / name).write_text(json.dumps(stats))


def _where(frame: SensorFrame) -> dict[str, Any]:
    """Where a frame comes from: scene, and for simulated frames scenario and episode seed."""
    meta = frame.meta
    out: dict[str, Any] = {"scene": str(meta.get("scene", meta.get("scene_name", "scene")))}
    if "scenario" in meta:
        out["scenario"] = str(meta["scenario"])
    if "episode_seed" in meta:
        out["episode_seed"] = int(meta["episode_seed"])
    return out


def evaluated_block(recs: Sequence[dict[str, Any]], data: str) -> dict[str, Any]:
    """Exactly which frames the records cover: per scenario (sim) or scene (nuScenes), the frame
    count, episode seeds and conditions, and the conditions overall."""
    frames: dict[int, dict[str, Any]] = {}
    for r in recs:
        frames.setdefault(int(r["frame_index"]), r)
    group_key = "scenario" if data == "sim" else "scene"
    groups: dict[str, dict[str, Any]] = {}
    for idx in sorted(frames):
        r = frames[idx]
        g = groups.setdefault(str(r.get(group_key, r.get("scene", "?"))), {"frames": 0, "conditions": Counter()})
        g["frames"] += 1
        g["conditions"][r.get("condition", "day")] += 1
        if "episode_seed" in r:
            g.setdefault("episode_seeds", set()).add(int(r["episode_seed"]))
    out_groups = {
        name: {**g, "conditions": dict(g["conditions"]), **({"episode_seeds": sorted(g["episode_seeds"])} if "episode_seeds" in g else {})}
        for name, g in groups.items()
    }  # fmt: skip
    conditions = Counter(str(r.get("condition", "day")) for r in frames.values())
    return {
        "frames": len(frames),
        "conditions": dict(conditions),
        ("scenarios" if data == "sim" else "scenes"): out_groups,
        "frame_ids": [frames[i].get("frame_id") for i in sorted(frames)],
    }


def summarise(args: EvalArgs) -> dict[str, Any]:
    """Merge all records into per-(model, run) results and robustness figures."""
    recs = read_records(args.out)
    groups: dict[tuple[str, str], dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in recs:
        groups[(r["model"], r["run"])][r["frame_index"]] = r
    results: dict[str, dict[str, Any]] = {}
    complete = True
    for m in args.names:
        results[m] = {}
        for run in args.runs:
            recs_mr = groups.get((m, run.key), {})
            if len(recs_mr) < args.frames:
                complete = False
            acc = None
            for idx in sorted(recs_mr):
                part = IoUAccumulator.from_result({"sums": recs_mr[idx]["sums"]})
                acc = part if acc is None else acc.merge(part)
            if acc is not None:
                res = acc.result()
                res.pop("sums", None)
                res["n_frames"] = acc.n_frames
                results[m][run.key] = res
    summary: dict[str, Any] = {
        "job": JOB, "args": args.identity(), "weights": _provenance(args),
        "evaluated": evaluated_block(recs, args.data), "complete": complete, "results": results,
    }  # fmt: skip
    summary["robustness"] = {m: robustness_block(results[m], args) for m in args.names}
    add_intervals(summary, groups, args)
    if args.preset:
        summary["preset"] = {
            "name": args.preset, "benchmark": PRESET_TITLES.get(args.preset, args.preset),
            "levels": list(ROBOBEV_LEVELS), "runs": {r.label: r.key for r in args.runs if r.label},
        }  # fmt: skip
    return summary


def add_intervals(summary: dict[str, Any], groups: Mapping[tuple[str, str], Mapping[int, dict[str, Any]]], args: EvalArgs) -> None:
    """Scene-bootstrap intervals (metrics.intervals) into each result (``intervals``) and the mRR
    figures (``mRR_ci``); the printed drops get their paired intervals."""
    corruption_of = {r.key: (r.corruption, r.severity) for r in args.runs if r.corruption != CLEAN}
    for m in args.names:
        frames = {
            r.key: [(str(rec.get("scene", "scene")), rec["sums"]["all"]) for _, rec in sorted(groups.get((m, r.key), {}).items())]
            for r in args.runs
        }  # fmt: skip
        per_run, mrr_ci = open_loop_intervals(frames, CLEAN, corruption_of)
        triples = {
            key: [(str(rec.get("scene", "scene")), str(rec.get("frame_id", i)), rec["sums"]["all"]) for i, rec in sorted(g.items())]
            for key, g in ((r.key, groups.get((m, r.key), {})) for r in args.runs)
        }  # fmt: skip
        summary.setdefault("sanity", {})[m] = severity_flags(triples, corruption_of)
        for key, block in per_run.items():
            if key in summary["results"][m]:
                summary["results"][m][key]["intervals"] = block
        for metric, ci in mrr_ci.items():
            if metric in summary["robustness"].get(m, {}):
                summary["robustness"][m][metric]["mRR_ci"] = ci
    summary["intervals"] = INTERVAL_NOTE.format(n=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED)


def _run_scores(res: dict[str, Any], args: EvalArgs, metric: str) -> dict[str, dict[int, float]]:
    """{corruption: {severity: score}} of this run's corruption runs that have results."""
    scores: dict[str, dict[int, float]] = {}
    for r in args.runs:
        if r.corruption != CLEAN and r.key in res and res[r.key].get(metric) is not None:
            scores.setdefault(r.corruption, {})[r.severity] = res[r.key][metric]
    return scores


def robustness_block(res: dict[str, Any], args: EvalArgs) -> dict[str, Any]:
    """Relative drop, RR / mRR (and mCE against --baseline) for vehicle IoU and map mIoU."""
    if CLEAN not in res:
        return {}
    out: dict[str, Any] = {}
    for metric in ("vehicle_iou", "map_miou"):
        scores = _run_scores(res, args, metric)
        clean = res[CLEAN][metric]
        if not scores or not clean:
            continue
        block: dict[str, Any] = {
            "clean": clean,
            "relative_drop": relative_drop(scores, clean),
            "mean_relative_drop": mean_relative_drop(scores, clean),
            "mRR": mrr(scores, clean),
        }
        if args.baseline_results is not None:
            bres = args.baseline_results  # every key was checked by load_baseline
            bscores = {c: {s: bres[f"{c}@{s}"][metric] for s in v} for c, v in scores.items()}
            block["mCE"] = mce(scores, bscores)
        out[metric] = block
    return out


# ----------------------------------------------------------------------------- output


def evaluated_text(ev: dict[str, Any], args: dict[str, Any]) -> str:
    """The caption phrase that says what was evaluated."""
    conds = ", ".join(f"{c} {n}" for c, n in ev.get("conditions", {}).items())
    if "scenarios" in ev:
        parts = []
        for name, g in ev["scenarios"].items():
            seeds = ", ".join(str(s) for s in g.get("episode_seeds", []))
            parts.append(f"{Path(name).name} {g['frames']} (episode seeds {seeds})")
        where = "; ".join(parts)
    else:
        where = f"{len(ev.get('scenes', {}))} scenes of {args.get('version')}/{args.get('split')}"
    return f"Evaluated {ev.get('frames', 0)} frames: {where}; conditions {conds}."


def _drop_cell(key: str, clean: Mapping[str, Any], res: Mapping[str, Any], iv: Mapping[str, Any], metric: str) -> str | None:
    """``"9.2 [6.1, 12.0]"``: clean minus this run in IoU points, with its paired interval."""
    if key == CLEAN or clean.get(metric) is None or res.get(metric) is None:
        return None
    return drop_text(clean[metric] - res[metric], (iv.get("drop") or {}).get(metric))


def summary_table(summary: dict[str, Any]) -> Table:
    """One row per (model, run): vehicle IoU, rings, conditions, each map class, mIoU both ways."""
    preset = summary.get("preset") or {}
    labels = {key: label for label, key in preset.get("runs", {}).items()}
    rows = []
    for m, runs in summary["results"].items():
        for key, r in runs.items():
            row: dict[str, Any] = {"model": m, "run": key}
            if labels:
                row[preset.get("benchmark", "benchmark")] = labels.get(key, "clean" if key == CLEAN else "")
            iv = r.get("intervals") or {}
            row.update({"frames": r["n_frames"], "vehicle": r["vehicle_iou"], "veh 95% CI": ci_text(iv.get("vehicle_iou"))})
            clean = runs.get(CLEAN, {})
            # the clean row's drop is n/a; the column sits beside the figure it is the drop of
            row["veh drop [95% CI]"] = _drop_cell(key, clean, r, iv, "vehicle_iou")
            for ring, v in r["vehicle_iou_rings"].items():
                row[f"veh {ring}"] = v
            for cond in ("day", "rain", "night"):
                c = r["conditions"].get(cond)
                row[f"veh {cond}"] = None if c is None else c["vehicle_iou"]
            for cls, v in zip(MAP_CLASSES, r["map_iou"].values() if isinstance(r["map_iou"], dict) else r["map_iou"]):
                row[cls] = v
            row["map mIoU"] = r["map_miou"]
            row["mIoU 95% CI"] = ci_text(iv.get("map_miou"))
            row["mIoU drop [95% CI]"] = _drop_cell(key, clean, r, iv, "map_miou")
            row["map classes"] = r.get("map_n_defined", len(MAP_CLASSES))
            row["map mIoU (official)"] = r["map_miou_official"]
            rows.append(row)
    cols = list(dict.fromkeys(k for row in rows for k in row)) if rows else ["model", "run"]
    models = "; ".join(registry.provenance_line(p) for p in summary.get("weights", {}).values())
    return Table(
        columns=[Column(c, decimals=(0 if c in ("frames", "map classes") else 1)) for c in cols],
        rows=rows,
        caption="BEV IoU (%) clean and under corruptions. map mIoU: mean over the defined classes "
        "(their number in 'map classes'); (official): mean over classes with non-zero IoU, as the "
        "official eval.py. n/a: undefined, never 0: a channel the model does not predict, a class "
        "or ring with no true and no predicted cell in the evaluated frames, or a condition "
        f"with no frames. Intervals: {summary.get('intervals', 'none')}; n/a with fewer than 2 scenes. "
        f"{evaluated_text(summary.get('evaluated', {}), summary.get('args', {}))} Models: {models}.",
        label="tab:robustness",
    )


def sanity_lines(summary: Mapping[str, Any]) -> list[str]:
    """Wrong-way figures (metrics.intervals.severity_flags), one line each."""
    return [flag_text(m, f) for m, flags in (summary.get("sanity") or {}).items() for f in flags]


def write_outputs(summary: dict[str, Any], out: Path) -> Table:
    table = summary_table(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    flags = sanity_lines(summary)
    sanity = "".join(f"\n- {line}" for line in flags)
    (out / "summary.md").write_text(to_markdown(table) + (f"\nSanity flags (a figure that rises with severity beyond its interval):{sanity}\n" if flags else ""))
    (out / "summary.csv").write_text(to_csv(table))
    (out / "summary.tex").write_text(to_latex(table))
    return table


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
            line = f"{m} {metric}: clean {b['clean']:.1f}, mRR {b['mRR']:.1f}; mean relative drop: {drops}"
            if "mCE" in b:
                line += f", mCE {b['mCE']:.1f}"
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
