"""Results written as they go: JSON Lines record files and the lock of a run folder.

Every long job (the robustness sweep, the closed-loop suite, training logs) appends one JSON object
per finished unit of work, so a killed run resumes without losing finished work. One file format,
one writer, one reader, one rule for what a kill leaves behind:

* :func:`append` writes whole lines (``json + "\\n"``) and fsyncs before returning, so a record
  that was reported written survives a power cut.
* **The torn-line rule**: a record counts only if its line ends with a newline. A kill during a
  write can leave a last line without one; that line is *torn*, even if it happens to parse as
  JSON, and its unit of work is redone. :func:`read` reports torn lines (it never silently drops
  them), and :func:`repair` cuts the torn tail before a resumed run appends.
* A complete line that is not valid JSON is not a kill artefact but a damaged file:
  :func:`read` raises :class:`~bevcontract.errors.FileFormatError` naming the file and line.
* :class:`RunLock` holds an exclusive ``flock`` on ``OUT/.lock`` for the lifetime of a run, so two
  processes never compute into the same folder (shards of one run use one lock file each).
* **One folder, one job**: ``OUT/run.json`` names the job that owns the folder (its ``job`` key).
  :func:`check_owner` refuses a folder that another job's run (or a job's tell-tale outputs)
  already holds, so a suite and a robustness run can never overwrite each other's ``summary.*``.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from bevcontract.errors import FileFormatError, UsageError


@dataclass
class RecordFile:
    """What :func:`read` found in one file: complete records and the torn tail, if any."""

    path: Path
    records: list[dict[str, Any]] = field(default_factory=list)
    torn_bytes: int = 0  #: length of a last line without its newline (0: none)

    @property
    def torn(self) -> bool:
        return self.torn_bytes > 0


def append(path: Path | str, records: Iterable[Mapping[str, Any]]) -> int:
    """Append ``records`` as whole lines, flushed and fsynced; returns how many were written."""
    lines = [json.dumps(dict(r), default=_jsonable) + "\n" for r in records]
    if not lines:
        return 0
    with open(path, "a", encoding="utf-8") as fh:
        fh.write("".join(lines))
        fh.flush()
        os.fsync(fh.fileno())
    return len(lines)


def read(path: Path | str) -> RecordFile:
    """The complete records of ``path`` (missing file: none) under the torn-line rule."""
    path = Path(path)
    out = RecordFile(path)
    if not path.is_file():
        return out
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    out.torn_bytes = len(data) - end
    for lineno, raw in enumerate(data[:end].split(b"\n")[:-1], start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise FileFormatError(
                f"{path}:{lineno} is not a JSON record (the file is damaged, not torn by a kill); "
                "remove that line or start a new run folder"
            ) from None
        if not isinstance(rec, dict):
            raise FileFormatError(f"{path}:{lineno} holds a JSON {type(rec).__name__}, not a record object")
        out.records.append(rec)
    return out


def read_all(paths: Iterable[Path | str]) -> list[RecordFile]:
    """:func:`read` of several files (e.g. the shards of one run), in the given order."""
    return [read(p) for p in paths]


def repair(path: Path | str) -> int:
    """Cut a torn last line so the next :func:`append` starts on a fresh line; bytes removed."""
    path = Path(path)
    if not path.is_file():
        return 0
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end == len(data):
        return 0
    with open(path, "r+b") as fh:
        fh.truncate(end)
        fh.flush()
        os.fsync(fh.fileno())
    return len(data) - end


class RunLock:
    """Exclusive lock of a run folder: a second process on the same folder is refused at once.

    Example::

        with RunLock(out_dir):          # raises UsageError if another process holds it
            ...                         # compute and append records
    """

    def __init__(self, folder: Path | str, name: str = ".lock") -> None:
        self.path = Path(folder) / name
        self._fh: Any = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+", encoding="utf-8")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise UsageError(
                f"{self.path.parent} is in use by {holder}; wait for it to finish, "
                "or give this run its own --out (or --shard K/N to split one run)"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self._fh = fh

    def release(self) -> None:
        if self._fh is not None:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


#: The file that names a run folder's job (and, per job, its configuration).
RUN_FILE = "run.json"
#: Outputs that tell which job wrote a folder that has no run.json (runs of older versions).
JOB_OUTPUTS = {"episodes.jsonl": "bevcar.suite", "records.jsonl": "bevcar.robustness", "index.html": "reports"}


def folder_owner(folder: Path | str) -> str | None:
    """The job that owns ``folder`` (from its run.json, else from its outputs), or None."""
    folder = Path(folder)
    marker = folder / RUN_FILE
    if marker.is_file():
        try:
            data = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return f"unreadable {RUN_FILE}"
        if isinstance(data, dict) and data.get("job"):
            return str(data["job"])
    for name, job in JOB_OUTPUTS.items():  # no run.json, or one of a version that named no job
        if (folder / name).exists() or (name == "records.jsonl" and any(folder.glob("records-*-of-*.jsonl"))):
            return job
    return f"foreign {RUN_FILE}" if marker.is_file() else None


def check_owner(folder: Path | str, job: str, option: str = "--out") -> None:
    """Refuse to write ``job``'s outputs into a folder that holds another job's run (read only)."""
    owner = folder_owner(folder)
    if owner is not None and owner != job:
        raise UsageError(
            f"{option} {str(folder)!r} holds a {owner} run; a run folder belongs to one job: "
            "give this run its own --out"
        )


def write_json_atomic(path: Path | str, obj: Any) -> None:
    """Write JSON to a temporary name and rename it: a kill never leaves a half-written file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_jsonable) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _jsonable(v: Any) -> Any:
    """numpy scalars and arrays, Paths and tuples inside records become plain JSON values."""
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"a record value of type {type(v).__name__} is not JSON-serialisable")
