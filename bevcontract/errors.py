"""Error types of the testbed's boundaries, and the one way a CLI turns them into one line.

Every input that crosses a boundary (command line, config, file, checkpoint, scenario) is checked
there; a bad one raises the error type of that boundary kind with a message that names the problem
and the fix. The entry points catch :class:`BoundaryError` in :func:`run_cli` and print it as one
``prog: error: ...`` line with exit status 2, the same status argparse uses for its own errors.
Anything else is a bug and keeps its traceback.

Domain errors (``CorruptionError``, ``ContractError``, ``ReportError``, ...) subclass one of these
kinds, so callers can catch either the precise type or the kind.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
from collections.abc import Callable
from pathlib import Path

#: Exit status of a run stopped by bad input (argparse's own usage errors exit 2 as well).
EXIT_USAGE = 2


class BoundaryError(ValueError):
    """Bad input at a boundary of the testbed; shown to the user as one line, exit status 2."""


class UsageError(BoundaryError):
    """A command-line argument or option value that cannot work (names the option and the fix)."""


class ConfigError(BoundaryError):
    """A configuration value (preset, corruption, profile, planner setting) that does not exist
    or is out of range."""


class FileFormatError(BoundaryError):
    """A file or folder that is missing, of the wrong kind, or not in the expected format."""


class CheckpointError(BoundaryError):
    """A weights file that cannot be loaded into the requested model (missing, unexpected or
    mis-shaped keys are listed, and the preset that would fit is named)."""


class ScenarioError(BoundaryError):
    """A scenario, suite or SUMO network that is malformed or missing."""


def one_line(message: str) -> str:
    """``message`` on one line: multi-line texts (YAML parser errors, tool output) are joined
    with ``; `` and caret-only pointer lines are dropped, so a CLI error stays one line."""
    parts = [p.strip() for p in str(message).splitlines()]
    return "; ".join(p for p in parts if p and set(p) != {"^"})


#: Longest file name (one path component) common file systems allow.
NAME_MAX_BYTES = 255
#: Exit status after SIGINT (128 + 2, as shells report it).
EXIT_INTERRUPTED = 130


def check_out_folder(path: Path | str, option: str = "--out") -> Path:
    """Refuse an output path that cannot become a folder, before anything is written.

    Nothing is created here: the caller creates the folder once every other argument passed.
    """
    if not str(path).strip():
        raise UsageError(f"{option} is empty; pass a folder path (it would write into the current folder)")
    p = Path(path)
    long = next((part for part in p.parts if len(part.encode()) > NAME_MAX_BYTES), None)
    if long is not None:
        raise UsageError(f"{option}: the name {long[:40]!r}... is {len(long.encode())} bytes; file systems allow {NAME_MAX_BYTES}")
    for here in (p, *p.parents):
        try:
            os.stat(here)  # follows links: ELOOP, or ENOENT for a dangling one
        except FileNotFoundError:
            if here.is_symlink():
                raise UsageError(f"{option} {str(p)!r}: {str(here)!r} is a dangling symbolic link (to {os.readlink(here)!r})") from None
            continue
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise UsageError(f"{option} {str(p)!r}: {str(here)!r} is a symbolic link loop") from None
            raise UsageError(f"{option} {str(p)!r}: {str(here)!r} cannot be read ({err.strerror})") from None
        if not here.is_dir():
            where = "is a file" if here == p else f"lies under {str(here)!r}, which is a file"
            raise UsageError(f"{option} {str(p)!r} {where}; pass a folder path (new or existing)")
        if not os.access(here, os.W_OK | os.X_OK):
            raise UsageError(f"{option} {str(p)!r}: {str(here)!r} is not writable; pass a folder you can write to")
        break  # the first existing folder decides
    return p


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_jobs(jobs: int, option: str = "--jobs") -> int:
    """Refuse a process count below 1 or above the usable cores (more only thrash and swap)."""
    cores = usable_cores()
    if jobs < 1:
        raise UsageError(f"{option} {jobs}: use 1 or more worker processes")
    if jobs > cores:
        raise UsageError(f"{option} {jobs} is more than the {cores} cores this machine gives the run; use at most {option} {cores}")
    return jobs


class UsageParser(argparse.ArgumentParser):
    """argparse whose errors are UsageErrors (one line, exit code 2 through run_cli), so a job's
    bad option reads like every other bad input."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{message} (see --help)")


def out_path(text: str) -> Path:
    """argparse ``type`` of an ``--out`` folder: an empty path (the current folder) is refused."""
    if not text.strip():
        raise argparse.ArgumentTypeError("empty path; pass a folder (an empty --out would write into the current folder)")
    return Path(text)


def run_cli(prog: str, body: Callable[[], int]) -> int:
    """Run a CLI body; a :class:`BoundaryError` becomes ``prog: error: message`` and exit 2, an
    interrupt (Ctrl-C, SIGINT) one line and exit 130 (finished records are already on disk)."""
    try:
        return body()
    except BoundaryError as err:
        print(f"{prog}: error: {one_line(str(err))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted (SIGINT); finished work is kept: rerun the command (with --resume where it has one)", file=sys.stderr)
        return EXIT_INTERRUPTED
