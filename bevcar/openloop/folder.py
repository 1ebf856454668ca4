"""An open-loop run's folder: whether a run may join it, its records files, its locks.

Why a module of its own: the evaluation, the ``--resume`` merge and the summary all read the same
records files and must agree on which folder holds which run.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bevcontract import records
from bevcontract.errors import FileFormatError, UsageError
from bevcar.openloop.config import JOB, PROG, RUN_FORMAT, EvalArgs

#: Fields every record of this job holds (a folder whose records lack them is someone else's).
RECORD_FIELDS = ("model", "run", "frame_index", "sums")


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise FileFormatError(f"{path} is not valid JSON ({what}); restore it or choose another --out") from None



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



def records_path(args: EvalArgs) -> Path:
    """This process's records file: one per shard, so shards never append to the same file."""
    return args.out / (f"records-{args.shard[0]}-of-{args.shard[1]}.jsonl" if args.shard else "records.jsonl")


def read_records(out: Path) -> list[dict[str, Any]]:
    """The complete records of every records file of ``out`` (torn last lines do not count)."""
    return [r for f in records.read_all(sorted(out.glob("records*.jsonl"))) for r in f.records]


def write_json_atomic(path: Path, obj: Any) -> None:
    """Shards of one run write the same run.json: never let one read another's half-written file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    tmp.replace(path)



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

