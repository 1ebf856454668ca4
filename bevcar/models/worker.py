"""Worker mode: a model that runs in another interpreter, behind the model protocol.

A model pinned to an older stack (torch 2.1, mmcv 1.x, ...) lives in its own environment. The
testbed starts that environment's python on :mod:`bevcar.models.worker_server` (by file path: the
other environment needs only the standard library and numpy) and talks to it over the
subprocess's stdin/stdout pipes. :class:`WorkerModel` keeps the protocol of
:mod:`bevcontract.model` (``name``, ``channels``, ``needs``, ``predict``, ``reset``,
``provenance``), so the jobs cannot tell it from a model in process. ``--model SPEC@PYTHON``
(:mod:`bevcar.models.registry`) builds one.

Message format (version :data:`~bevcar.models.worker_server.FORMAT_VERSION` = 1)
------------------------------------------------------------------------------
Every message, either way, is three parts back to back:

1. a fixed 20-byte prefix, little-endian ``<4sHHIQ``: magic ``b"BEVW"``, format version (u16),
   flags (u16, 0), JSON header length (u32), payload length (u64). The magic and the version
   come first in every version, so a reader always knows when it cannot read a message, and says
   so (``message format version 2 where this side speaks version 1``);
2. the JSON header (UTF-8): ``kind`` (``init``, ``hello``, ``predict``, ``probs``, ``reset``,
   ``ok``, ``error``, ``bye``), the kind's fields, and ``arrays``: one descriptor per array,
   ``{"name", "dtype", "shape", "offset", "nbytes"}``, dtype a little-endian numpy string
   (``<f4``, ``|u1``, ...; numeric dtypes only);
3. the payload: the arrays' raw little-endian bytes, each at its offset (a multiple of 64,
   after the previous one). No pickle anywhere: the two sides may run different Python and numpy
   versions. The reader checks every descriptor against the payload (known dtype, ``nbytes`` =
   shape x itemsize, in order, inside the payload, the last one ending where it ends).

The conversation::

    client                                   worker
    init {spec, kwargs, log_path, protocol,
          contract: {camera_names, radar_fields,
          ref_camera_index, output_channels}}  ->
                                             <- hello {protocol, name, channels, needs (dict),
                                                       provenance, has_reset, python,
                                                       python_version, numpy, frame_class, pid}
                                                or error {stage, message}, then it exits 1
    predict {frames: [{timestamp_us, frame_id,
             condition, meta}]}, arrays "i/images",
             "i/pix_T_cam", "i/ego_T_cam",
             "i/radar.points", "i/radar.sensor",
             "i/radar.sweep", "i/ego_T_radar",
             "i/world_T_ego" per frame i          ->
                                             <- probs, array "probs" (B, C, Z, X) as returned
                                                or error {stage: "predict", message}
    reset {seed}                              -> <- ok, or error {stage: "reset", message}
    bye (or end of input)                     -> (exits 0)

``error`` messages carry one line (``Type: message at file:line``); the worker writes the full
traceback to the log file the client named in ``init`` and keeps serving. The client sends the
worker's stderr (where the model's prints go too) to the same log file.

Every error the caller sees is one line, a :class:`bevcontract.model.ModelError` (a boundary
error: CLIs print it and exit 2) that names the interpreter and, where a traceback exists, the log
file: interpreter missing or not executable, no numpy there, spec not importable there (the
SpecError text), factory or predict raising, worker dying (exit status, last stderr line) or
hanging (no reply within ``timeout_s``: it is killed). The outputs themselves are checked by the
caller (:func:`bevcontract.model.check_output`), the same as for a model in process.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcontract import (
    CAMERA_NAMES,
    OUTPUT_CHANNELS,
    RADAR_FIELDS,
    REF_CAMERA_INDEX,
    SensorFrame,
    json_default,
)
from bevcontract.errors import one_line
from bevcontract.model import PROTOCOL_VERSION, ModelError, ModelNeeds
from bevcar.models import worker_server as wire

#: The script the other interpreter runs (by path: the testbed is not installed there).
SERVER_SCRIPT = Path(__file__).with_name("worker_server.py")
#: How long a worker may take to exit after ``bye`` / end of input before it is killed.
EXIT_GRACE_S = 5.0
#: Pipe buffer asked for (Linux F_SETPIPE_SZ): fewer wake-ups per multi-megabyte frame.
PIPE_BYTES = 1 << 20


def _interpreter(python: str) -> str:
    """The executable to start for ``python`` (a path, or a name on PATH); ModelError if none."""
    hint = "pass the other environment's python after '@' (e.g. --model my_model.py:build@ENV/bin/python)"
    if os.sep not in python and not (os.altsep and os.altsep in python):
        found = shutil.which(python)
        if found is None:
            raise ModelError(f"worker interpreter {python!r} is not on PATH; {hint}")
        return found
    path = Path(python).expanduser()
    if not path.exists():
        if path.is_symlink():
            raise ModelError(f"worker interpreter {python!r} is a broken link (to {os.readlink(path)!r}); {hint}")
        raise ModelError(f"worker interpreter {python!r} does not exist; {hint}")
    if path.is_dir():
        raise ModelError(f"worker interpreter {python!r} is a folder; pass its python, e.g. {python.rstrip('/')}/bin/python")
    if not os.access(path, os.X_OK):
        raise ModelError(f"worker interpreter {python!r} is not executable (chmod +x it, or {hint})")
    return str(path)  # not resolved: a venv's python is a link, and resolving it leaves the venv


def _reap(proc: subprocess.Popen[bytes], owner_pid: int, grace_s: float, log: dict[str, Any] | None = None) -> None:
    """Close the pipes (the worker sees end of input and exits), wait ``grace_s``, then kill the
    worker's process group; always wait, so no zombie is left. Only in the process that started it.
    Then remove the temporary log ``log["path"]`` if ``log["drop"]`` (no error message named it)."""
    if os.getpid() != owner_pid:
        return
    for f in (proc.stdin, proc.stdout):
        try:
            if f is not None:
                f.close()
        except OSError:
            pass
    if proc.poll() is None and grace_s > 0:
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the group: the model's own children too
        except (ProcessLookupError, PermissionError):
            proc.kill()
        proc.wait()
    if log is not None and log["drop"]:
        try:
            os.unlink(log["path"])
        except OSError:
            pass


def _last_line(path: Path, since: int) -> str:
    """The last non-empty line written to ``path`` after byte ``since`` ('' if none)."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            start = max(since, size - 8192)
            f.seek(start)
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def _exit_text(rc: int | None) -> str:
    if rc is None:
        return "still running, killed"
    if rc < 0:
        try:
            return f"killed by signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit status {rc}"


def _needs(d: Any, where: str) -> ModelNeeds:
    """ModelNeeds from the hello's dict (missing fields take ModelNeeds' defaults)."""
    if not isinstance(d, dict):
        raise ModelError(f"{where}: needs must be a ModelNeeds-like object or a dict, the worker sent {d!r}")
    unknown = sorted(set(d) - set(wire.NEEDS_FIELDS))
    if unknown:
        raise ModelError(f"{where}: needs has unknown fields {unknown}; ModelNeeds has {list(wire.NEEDS_FIELDS)}")
    hw = d.get("image_hw")
    return ModelNeeds(
        cameras=d.get("cameras", True), radar=d.get("radar", True),
        image_hw=tuple(hw) if isinstance(hw, list) else hw,  # type: ignore[arg-type]
        history=d.get("history", 0), device=d.get("device", "cpu"),
    )  # fmt: skip


class WorkerModel:
    """A model served by ``python`` running :data:`SERVER_SCRIPT` (see the module docstring).

    Args:
        python: the other environment's interpreter (a path such as ``ENV/bin/python``, or a name
            on PATH).
        spec: the factory there, ``pkg.mod:factory`` or ``path/file.py:factory`` (a relative path
            is taken from the current folder: the worker starts in it).
        kwargs: keyword arguments for the factory.
        timeout_s: longest wait for any reply, the hello (import and build) included; a worker
            that takes longer is killed.
        log_path: where the worker's stderr, the model's prints and tracebacks go (appended);
            None: a temporary file, removed when the worker ends unless an error names it.
    """

    def __init__(
        self,
        python: str,
        spec: str,
        kwargs: Mapping[str, str] | None = None,
        timeout_s: float = 120.0,
        log_path: Path | str | None = None,
    ) -> None:
        self.python, self.spec, self.kwargs = python, spec, dict(kwargs or {})
        self.timeout_s = float(timeout_s)
        exe = _interpreter(python)
        self._own_log = log_path is None
        if log_path is None:
            fd, name = tempfile.mkstemp(prefix="bevcar-worker-", suffix=".log")
            os.close(fd)
            log_path = name
        self.log_path = Path(log_path).absolute()
        # shared with the finaliser: whether the log is a temporary one no error has named yet
        self._log = {"path": str(self.log_path), "drop": self._own_log}
        self.bytes_sent = self.bytes_received = self.requests = 0
        self.last_request_bytes = self.last_reply_bytes = 0
        self._proc: subprocess.Popen[bytes] | None = None
        self._dead: str | None = None  # why the worker is gone, once it is
        self._closed = False
        self._lock = threading.Lock()
        self._owner_pid = os.getpid()
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.log_path, "ab") as log:
            try:
                self._proc = subprocess.Popen(
                    [exe, "-X", "faulthandler", str(SERVER_SCRIPT)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env,
                    start_new_session=True, close_fds=True,
                )  # fmt: skip
            except OSError as err:
                raise ModelError(
                    f"worker interpreter {python!r} could not be started ({type(err).__name__}: {err.strerror}); "
                    "pass the other environment's python after '@'"
                ) from None
        self._finalizer = weakref.finalize(self, _reap, self._proc, self._owner_pid, 2.0, self._log)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._fd_out, self._fd_in = self._proc.stdin.fileno(), self._proc.stdout.fileno()
        for fd in (self._fd_out, self._fd_in):
            try:
                import fcntl  # noqa: PLC0415 - POSIX only

                fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)  # type: ignore[attr-defined]
            except (ImportError, AttributeError, OSError):
                pass  # not Linux, or above pipe-max-size: the default buffer works, only slower
        os.set_blocking(self._fd_out, False)
        self._poll_out = select.poll()
        self._poll_out.register(self._fd_out, select.POLLOUT)
        self._poll_in = select.poll()
        self._poll_in.register(self._fd_in, select.POLLIN)
        init = {
            "spec": spec, "kwargs": self.kwargs, "log_path": str(self.log_path), "protocol": PROTOCOL_VERSION,
            "contract": {
                "camera_names": list(CAMERA_NAMES), "radar_fields": list(RADAR_FIELDS),
                "ref_camera_index": REF_CAMERA_INDEX, "output_channels": list(OUTPUT_CHANNELS),
            },
        }  # fmt: skip
        try:
            hello, _ = self._request("init", init, (), "start-up (import and build of the model)")
            self._hello(hello)
        except BaseException:
            self._finish(grace_s=EXIT_GRACE_S)
            raise

    # --- the protocol ------------------------------------------------------------------------

    def _hello(self, hello: dict[str, Any]) -> None:
        where = f"--model {self.spec}@{self.python}"
        if hello.get("protocol") != PROTOCOL_VERSION:
            raise ModelError(
                f"{where}: the worker serves model protocol {hello.get('protocol')!r}, this testbed {PROTOCOL_VERSION}; "
                "worker_server.py and the testbed come from different versions"
            )
        self.name: str = hello["name"]
        self.channels: tuple[str, ...] = tuple(hello["channels"])
        self.needs: ModelNeeds = _needs(hello["needs"], where)
        self._provenance = hello.get("provenance")
        self._has_reset = bool(hello.get("has_reset"))
        self.worker_info: dict[str, Any] = {
            "python": hello.get("python"), "python_version": hello.get("python_version"),
            "numpy": hello.get("numpy"), "frame_class": hello.get("frame_class"),
        }  # fmt: skip

    def predict(self, frames: Sequence[SensorFrame]) -> NDArray[np.float32]:
        """Probabilities (B, len(channels), Z, X) of the worker's model on ``frames``."""
        frames = list(frames)
        arrays: list[tuple[str, Any]] = []
        values = []
        for i, f in enumerate(frames):
            arrays += wire.frame_arrays(i, f)
            values.append({"timestamp_us": int(f.timestamp_us), "frame_id": str(f.frame_id),
                           "condition": str(f.condition), "meta": f.meta})  # fmt: skip
        _, out = self._request("predict", {"frames": values}, tuple(arrays), "predict")
        if "probs" not in out:
            self._finish(grace_s=0)
            raise ModelError(f"worker {self._who()}: a probs reply without the 'probs' array (protocol error)")
        return out["probs"]  # type: ignore[no-any-return]

    def reset(self, seed: int | None = None) -> None:
        """Forward ``reset(seed)`` to the model (nothing to do if it has no reset)."""
        if self._has_reset:
            self._request("reset", {"seed": None if seed is None else int(seed)}, (), "reset")

    def provenance(self) -> dict[str, Any]:
        """The model's own provenance plus ``worker``: the interpreter and its versions."""
        prov = self._provenance
        out: dict[str, Any] = json.loads(json.dumps(prov)) if isinstance(prov, dict) else ({} if prov is None else {"provenance": prov})
        out["worker"] = dict(self.worker_info)
        return out

    # --- transport ---------------------------------------------------------------------------

    def _who(self) -> str:
        return f"{self.python!r} running {self.spec!r}"

    def _request(
        self, kind: str, fields: dict[str, Any], arrays: tuple[tuple[str, Any], ...], what: str
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        with self._lock:
            if self._closed or self._dead is not None or self._proc is None:
                raise ModelError(f"worker {self._who()} is not running ({self._dead or 'closed'}); build a new model")
            try:
                buffers = wire.encode(kind, fields, arrays, default=json_default)
            except (TypeError, ValueError) as err:  # frame.meta that is not JSON, an object array
                raise ModelError(f"worker {self._who()}: cannot send {kind}: {one_line(str(err))}") from None
            try:
                self._log_mark = self.log_path.stat().st_size
            except OSError:
                self._log_mark = 0
            deadline = time.monotonic() + self.timeout_s
            try:
                self.last_request_bytes = self._write(buffers, deadline, what)
                header, out, n = self._read(deadline, what)
            except ModelError:
                raise
            except BaseException:  # Ctrl-C mid-message: the stream is out of step, end the worker
                self._finish(grace_s=0)
                self._dead = f"interrupted during {what}"
                raise
            self.last_reply_bytes = n
            self.bytes_sent += self.last_request_bytes
            self.bytes_received += n
            self.requests += 1
        if header["kind"] == "error":
            self._raise_error(header)
        return header, out

    def _raise_error(self, header: dict[str, Any]) -> None:
        stage, msg = header.get("stage"), one_line(str(header.get("message", "")))
        log = f"traceback in {self.log_path}"
        if stage != "numpy":
            self._keep_log()
        if stage == "numpy":
            self._finish(grace_s=EXIT_GRACE_S)
            raise ModelError(
                f"worker interpreter {self.python!r} cannot import numpy ({msg}); install it there "
                f"({self.python} -m pip install numpy)"
            )
        if stage in ("spec", "factory", "model"):
            self._finish(grace_s=EXIT_GRACE_S)
            raise ModelError(f"{msg} (in worker {self.python!r}; {log})")
        if stage in ("predict", "reset", "frames"):
            name = getattr(self, "name", self.spec)
            raise ModelError(f"model {name!r} in worker {self.python!r} raised in {stage}: {msg}; {log}")
        self._finish(grace_s=0)
        self._dead = f"protocol error: {msg}"
        raise ModelError(f"worker {self._who()}: protocol error: {msg}; log {self.log_path}")

    def _wait(self, poller: select.poll, deadline: float, what: str) -> None:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not poller.poll(int(remaining * 1000) + 1) and time.monotonic() >= deadline:
            raise self._hung(what)

    def _write(self, buffers: list[Any], deadline: float, what: str) -> int:
        sent = 0
        for buf in buffers:
            view = memoryview(buf).cast("B")
            while len(view):
                try:
                    n = os.write(self._fd_out, view)
                except BlockingIOError:
                    n = 0
                except (BrokenPipeError, ConnectionResetError):
                    raise self._died(what) from None
                if n:
                    view = view[n:]
                    sent += n
                else:
                    self._wait(self._poll_out, deadline, what)
        return sent

    def _read_into(self, buf: bytearray | NDArray[np.uint8], deadline: float, what: str) -> None:
        view = memoryview(buf)
        got = 0
        while got < len(view):
            self._wait(self._poll_in, deadline, what)
            n = os.readv(self._fd_in, [view[got:]])
            if n == 0:
                raise self._died(what)
            got += n

    def _read(self, deadline: float, what: str) -> tuple[dict[str, Any], dict[str, Any], int]:
        prefix = bytearray(wire.PREFIX.size)
        self._read_into(prefix, deadline, what)
        try:
            n_header, n_payload = wire.parse_prefix(bytes(prefix))
            text = bytearray(n_header)
            self._read_into(text, deadline, what)
            header = wire.parse_header(bytes(text), n_payload)
            payload = np.empty(n_payload, np.uint8)  # not zeroed: every byte is read into
            self._read_into(payload, deadline, what)
            arrays = wire.unpack_arrays(header, payload)
        except wire.WireError as err:
            self._keep_log()
            self._finish(grace_s=0)
            self._dead = f"protocol error: {err}"
            raise ModelError(f"worker {self._who()} during {what}: {err}; log {self.log_path}") from None
        return header, arrays, len(prefix) + n_header + n_payload

    def _died(self, what: str) -> ModelError:
        assert self._proc is not None
        try:
            self._proc.wait(timeout=EXIT_GRACE_S)
        except subprocess.TimeoutExpired:
            pass
        rc = self._proc.poll()
        self._keep_log()
        self._finish(grace_s=0)
        line = _last_line(self.log_path, getattr(self, "_log_mark", 0))
        last = f"last stderr line: {line!r}" if line else "nothing on stderr"
        self._dead = f"died during {what}, {_exit_text(rc)}"
        return ModelError(f"worker {self._who()} died during {what} ({_exit_text(rc)}); {last}; log {self.log_path}")

    def _hung(self, what: str) -> ModelError:
        self._keep_log()
        self._finish(grace_s=0)
        self._dead = f"no reply to {what} within {self.timeout_s:g} s, killed"
        return ModelError(
            f"worker {self._who()} gave no reply to {what} within timeout_s={self.timeout_s:g} s and was killed "
            f"(pass a larger timeout_s if the model is only slow); log {self.log_path}"
        )

    # --- life cycle --------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        """The worker's process id (None before it started)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def alive(self) -> bool:
        """Whether the worker process is running and serving."""
        return self._proc is not None and self._dead is None and not self._closed and self._proc.poll() is None

    def _finish(self, grace_s: float) -> None:
        """End the worker (after ``grace_s`` to exit by itself) and reap it."""
        if self._proc is not None and self._finalizer.alive:
            self._finalizer.detach()
            _reap(self._proc, self._owner_pid, grace_s, self._log)

    def _keep_log(self) -> None:
        """An error message names the log: keep it, temporary or not."""
        self._log["drop"] = False

    def close(self) -> None:
        """Say bye, let the worker exit (killed after a grace period), reap it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._proc is not None and self._dead is None and self._proc.poll() is None:
                try:
                    os.write(self._fd_out, b"".join(bytes(b) for b in wire.encode("bye")))
                except OSError:
                    pass
            self._finish(grace_s=EXIT_GRACE_S)

    def __enter__(self) -> WorkerModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # weakref.finalize reaps at garbage collection and at exit; this covers a worker whose
        # __init__ raised before the finaliser existed.
        proc = getattr(self, "_proc", None)
        fin = getattr(self, "_finalizer", None)
        if proc is not None and fin is None:
            _reap(proc, self._owner_pid, 0)

    def __repr__(self) -> str:
        state = "alive" if self.alive else (self._dead or "closed")
        return f"WorkerModel({self.spec!r} @ {self.python!r}, pid {self.pid}, {state})"
