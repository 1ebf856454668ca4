"""The worker side of worker mode: serves one model inside another interpreter.

Run by :class:`bevcar.models.worker.WorkerModel` as ``PYTHON path/to/worker_server.py``, in an
environment that has the standard library and numpy and nothing else of the testbed (an older
torch / mmcv stack, typically). The message format is documented in :mod:`bevcar.models.worker`;
this file holds its one implementation (:func:`encode`, :func:`parse_prefix`,
:func:`parse_header`, :func:`unpack_arrays`), which the client imports, so both sides frame
messages by the same code.

Written for Python 3.7+ and any numpy with ``frombuffer`` (old stacks run old interpreters): no
walrus, no ``match``, no runtime use of ``list[...]`` annotations. Importing this module does
nothing but define things; :func:`main` (run as a script) does the serving:

1. keeps the protocol channel to itself: stdout and stdin are duplicated for the messages, then
   file descriptor 1 is pointed at stderr (the client sends stderr to the log file) and 0 at
   ``/dev/null``, so the model's prints (Python or C level) never reach the channel;
2. reads ``init`` (factory spec, kwargs, log path, the contract's constants), resolves the spec
   with ``spec.py`` (imported from this file's folder), calls the factory, replies ``hello`` (or
   ``error`` and exits 1);
3. loops: ``predict`` -> ``model.predict(frames)`` -> ``probs``; ``reset`` -> ``model.reset(seed)``
   -> ``ok``; ``bye`` or end of input -> exit 0. An exception in the model becomes an ``error``
   reply with one line (``Type: message at file:line``), its traceback goes to the log file, and
   the worker keeps serving.
"""

from __future__ import annotations

import functools
import json
import operator
import os
import struct
import sys
import traceback
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

try:
    import numpy as np
except ImportError as _numpy_error:  # reported to the client as an "error" reply, stage "numpy"
    np = None  # type: ignore[assignment]
    NUMPY_IMPORT_ERROR = "{}: {}".format(type(_numpy_error).__name__, _numpy_error)
else:
    NUMPY_IMPORT_ERROR = ""

#: Version of the message format (fixed prefix, JSON header, payload layout). Bumped whenever a
#: reader of the old format would misread the new one.
FORMAT_VERSION = 1
#: The model protocol the worker serves (bevcontract.model.PROTOCOL_VERSION; checked by the
#: client, and by a test against the contract's constant).
PROTOCOL_VERSION = 1
#: First bytes of every message.
MAGIC = b"BEVW"
#: magic (4s), format version (H), flags (H, 0), JSON header length (I), payload length (Q).
PREFIX = struct.Struct("<4sHHIQ")
#: Array offsets in the payload are multiples of this.
ALIGN = 64
MAX_HEADER_BYTES = 64 << 20
MAX_PAYLOAD_BYTES = 64 << 30
KINDS = ("init", "hello", "predict", "probs", "reset", "ok", "error", "bye")
#: dtypes that may cross (little-endian or byte-sized; never object arrays).
DTYPES = (
    "|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8",
)  # fmt: skip
#: SensorFrame's array fields, in the order they are packed (radar.* are RadarPoints fields).
FRAME_ARRAYS = (
    "images", "pix_T_cam", "ego_T_cam", "radar.points", "radar.sensor", "radar.sweep",
    "ego_T_radar", "world_T_ego",
)  # fmt: skip
#: SensorFrame's other fields (JSON values in the header).
FRAME_VALUES = ("timestamp_us", "frame_id", "condition", "meta")
#: ModelNeeds' fields (a model in the other environment declares them on any object, or a dict).
NEEDS_FIELDS = ("cameras", "radar", "image_hw", "history", "device")


class WireError(ValueError):
    """A message that is not in this format (or not in this version of it); one line."""


# --- framing ---------------------------------------------------------------------------------------


def _wire_dtype(dtype: Any) -> Any:
    """``dtype`` as it crosses: little-endian (byte-sized dtypes keep '|')."""
    dt = np.dtype(dtype)
    if dt.str in DTYPES:
        return dt
    little = dt.newbyteorder("<")
    if little.str not in DTYPES:
        raise WireError("arrays of dtype {} cannot cross to the worker (numeric dtypes only)".format(dt))
    return little


def encode(kind: str, fields: Optional[Dict[str, Any]] = None, arrays: Tuple = (), default: Any = None) -> List[Any]:
    """One message as a list of buffers (prefix + JSON header, then each array and its padding),
    to be written in order; ``arrays`` is a sequence of (name, ndarray), ``default`` the JSON
    encoder's hook for values of ``fields`` that JSON does not know."""
    if kind not in KINDS:
        raise WireError("unknown message kind {!r}".format(kind))
    header = dict(fields or {})
    header["kind"] = kind
    descriptors = []
    buffers: List[Any] = []
    offset = 0
    for name, arr in arrays:
        a = np.asarray(arr)
        dt = _wire_dtype(a.dtype)
        a = np.ascontiguousarray(a, dtype=dt)
        pad = (-offset) % ALIGN
        if pad:
            buffers.append(bytes(pad))
            offset += pad
        descriptors.append({"name": name, "dtype": dt.str, "shape": list(a.shape), "offset": offset, "nbytes": a.nbytes})
        if a.nbytes:
            buffers.append(memoryview(a.reshape(-1).view(np.uint8)))
        offset += a.nbytes
    header["arrays"] = descriptors
    text = json.dumps(header, separators=(",", ":"), allow_nan=False, default=default).encode("utf-8")
    return [PREFIX.pack(MAGIC, FORMAT_VERSION, 0, len(text), offset) + text] + buffers


def parse_prefix(prefix: bytes) -> Tuple[int, int]:
    """(JSON header length, payload length) of a message prefix; WireError if it is not one of
    this format version."""
    if len(prefix) != PREFIX.size:
        raise WireError("truncated message prefix ({} of {} bytes)".format(len(prefix), PREFIX.size))
    magic, version, flags, n_header, n_payload = PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise WireError(
            "not a worker message (starts with {!r}, expected {!r}): something else wrote to the "
            "protocol channel (a print at interpreter start-up, e.g. a sitecustomize or .pth file?)".format(prefix[:8], MAGIC)
        )
    if version != FORMAT_VERSION:
        raise WireError(
            "message format version {} where this side speaks version {}: worker.py and "
            "worker_server.py come from different versions of the testbed".format(version, FORMAT_VERSION)
        )
    if flags != 0:
        raise WireError("message flags {:#x} are not defined in format version {}".format(flags, FORMAT_VERSION))
    if n_header > MAX_HEADER_BYTES or n_payload > MAX_PAYLOAD_BYTES:
        raise WireError("message sizes out of range (header {} bytes, payload {} bytes)".format(n_header, n_payload))
    return n_header, n_payload


def parse_header(text: bytes, n_payload: int) -> Dict[str, Any]:
    """The JSON header, checked: a known kind, and array descriptors that tile the payload
    (dtype allowed, nbytes = shape x itemsize, in order, inside it, ending where it ends)."""
    try:
        header = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise WireError("message header is not JSON ({})".format(err)) from None
    if not isinstance(header, dict) or header.get("kind") not in KINDS:
        raise WireError("message header without a known kind (one of {})".format(", ".join(KINDS)))
    arrays = header.get("arrays", [])
    if not isinstance(arrays, list):
        raise WireError("message header 'arrays' must be a list")
    end = 0
    names = set()
    for d in arrays:
        try:
            name, dtype, shape, offset, nbytes = d["name"], d["dtype"], d["shape"], d["offset"], d["nbytes"]
        except (KeyError, TypeError):
            raise WireError("array descriptor {!r} lacks name/dtype/shape/offset/nbytes".format(d)) from None
        if name in names:
            raise WireError("array {!r} appears twice in one message".format(name))
        names.add(name)
        if dtype not in DTYPES:
            raise WireError("array {!r} has dtype {!r}; allowed: {}".format(name, dtype, ", ".join(DTYPES)))
        if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise WireError("array {!r} has shape {!r}; expected a list of ints >= 0".format(name, shape))
        expected = functools.reduce(operator.mul, shape, 1) * int(dtype[2:])
        if not isinstance(nbytes, int) or nbytes != expected:
            raise WireError(
                "array {!r}: {} bytes declared, but shape {} of {} takes {}".format(name, nbytes, shape, dtype, expected)
            )
        if not isinstance(offset, int) or offset < end or offset - end >= ALIGN or offset % ALIGN:
            raise WireError("array {!r}: offset {!r} out of order or misaligned (previous array ends at {})".format(name, offset, end))
        end = offset + nbytes
    if end != n_payload:
        raise WireError("the arrays take {} bytes but the payload has {}".format(end, n_payload))
    return header


def unpack_arrays(header: Dict[str, Any], payload: Any) -> Dict[str, Any]:
    """name -> ndarray viewing ``payload`` (writable when the payload is a bytearray)."""
    out = {}
    for d in header["arrays"]:
        dt = np.dtype(d["dtype"])
        count = d["nbytes"] // dt.itemsize
        arr = np.frombuffer(payload, dtype=dt, count=count, offset=d["offset"]) if count else np.zeros(0, dt)
        out[d["name"]] = arr.reshape(d["shape"])
    return out


def frame_arrays(index: int, frame: Any) -> List[Tuple[str, Any]]:
    """(name, array) of frame ``index``'s array fields, named ``index/field``."""
    out = []
    for f in FRAME_ARRAYS:
        obj = frame
        for part in f.split("."):
            obj = getattr(obj, part)
        out.append(("{}/{}".format(index, f), obj))
    return out


# --- frames on the worker side ---------------------------------------------------------------------


@dataclass
class Radar:
    """RadarPoints' fields (used when bevcontract is not importable here)."""

    points: Any
    sensor: Any
    sweep: Any
    fields: Tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def field(self, name: str) -> Any:
        """Column ``name`` (one of RADAR_FIELDS) of the points."""
        return self.points[:, list(self.fields).index(name)]


@dataclass
class Frame:
    """SensorFrame's attributes (used when bevcontract is not importable here)."""

    images: Any
    pix_T_cam: Any
    ego_T_cam: Any
    radar: Radar
    ego_T_radar: Any
    world_T_ego: Any
    timestamp_us: int
    frame_id: str
    condition: str = "day"
    meta: Dict[str, Any] = field(default_factory=dict)
    ref_camera_index: int = 1

    @property
    def image_hw(self) -> Tuple[int, int]:
        """(H, W) of the stored images."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    def ego_T_ref(self) -> Any:
        """The reference-camera pose in the ego frame (the BEV grid's frame)."""
        return self.ego_T_cam[self.ref_camera_index]


def _frame_classes() -> Tuple[Any, Any, str]:
    """(frame class, radar class, its name): the contract's when importable here, else ours."""
    try:
        from bevcontract import RadarPoints, SensorFrame
    except Exception:  # noqa: BLE001 - not installed here (the usual case) or broken: use ours
        return Frame, Radar, "worker_server.Frame"
    return SensorFrame, RadarPoints, "bevcontract.SensorFrame"


def build_frames(header: Dict[str, Any], arrays: Dict[str, Any], contract: Dict[str, Any]) -> List[Any]:
    """The frames of a ``predict`` message."""
    frame_cls, radar_cls, _ = _frame_classes()
    frames = []
    for i, values in enumerate(header.get("frames", [])):
        a = {f: arrays["{}/{}".format(i, f)] for f in FRAME_ARRAYS}
        if radar_cls is Radar:
            radar = Radar(a["radar.points"], a["radar.sensor"], a["radar.sweep"], tuple(contract.get("radar_fields", ())))
            extra = {"ref_camera_index": int(contract.get("ref_camera_index", 1))}
        else:
            radar = radar_cls(a["radar.points"], a["radar.sensor"], a["radar.sweep"])
            extra = {}
        frames.append(frame_cls(
            images=a["images"], pix_T_cam=a["pix_T_cam"], ego_T_cam=a["ego_T_cam"], radar=radar,
            ego_T_radar=a["ego_T_radar"], world_T_ego=a["world_T_ego"],
            timestamp_us=int(values["timestamp_us"]), frame_id=str(values["frame_id"]),
            condition=str(values["condition"]), meta=values.get("meta") or {}, **extra,
        ))  # fmt: skip
    return frames


# --- the server ------------------------------------------------------------------------------------


def _exception_line(err: BaseException) -> str:
    """``Type: message at file:line`` (spec.py's rule, when it is loaded; else the same here)."""
    spec = sys.modules.get("_bevcar_worker_spec")
    if spec is not None:
        return str(spec._exception_line(err))
    tb = traceback.extract_tb(err.__traceback__)
    at = " at {}:{}".format(os.path.basename(tb[-1].filename), tb[-1].lineno) if tb else ""
    msg = " ".join(str(err).split())
    return "{}: {}{}".format(type(err).__name__, msg, at) if msg else "{}{}".format(type(err).__name__, at)


def _load_spec() -> Any:
    """spec.py from this file's folder, under a private module name (so neither ``spec`` nor this
    folder's other modules shadow the model's own imports)."""
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, here)
    try:
        import spec  # noqa: PLC0415 - the one rule for specs, shared with the testbed
    finally:
        while here in sys.path:
            sys.path.remove(here)
    sys.modules["_bevcar_worker_spec"] = sys.modules.pop("spec")
    return spec


class _Channel:
    """The protocol channel: duplicated stdin/stdout, messages in and out."""

    def __init__(self, fd_in: int, fd_out: int) -> None:
        self.fin = os.fdopen(fd_in, "rb", buffering=0)
        self.fout = os.fdopen(fd_out, "wb", buffering=0)

    def _read_into(self, buf: Any) -> bool:
        view = memoryview(buf)
        got = 0
        while got < len(view):
            n = self.fin.readinto(view[got:])
            if not n:
                return False
            got += n
        return True

    def receive(self) -> Optional[Tuple[Dict[str, Any], Dict[str, Any]]]:
        """(header, arrays) of the next message, or None at end of input."""
        prefix = bytearray(PREFIX.size)
        if not self._read_into(prefix):
            return None
        n_header, n_payload = parse_prefix(bytes(prefix))
        text = bytearray(n_header)
        payload = np.empty(n_payload, np.uint8)  # not zeroed: every byte is read into
        if not (self._read_into(text) and self._read_into(payload)):
            return None
        header = parse_header(bytes(text), n_payload)
        return header, unpack_arrays(header, payload)

    def send(self, kind: str, fields: Optional[Dict[str, Any]] = None, arrays: Tuple = ()) -> None:
        for buf in encode(kind, fields, arrays):
            view = memoryview(buf)
            while len(view):
                n = self.fout.write(view)
                view = view[n:]


def _send_error_raw(fd: int, stage: str, message: str) -> None:
    """An ``error`` message without numpy (arrays need numpy; this one has none)."""
    text = json.dumps({"kind": "error", "stage": stage, "message": message, "arrays": []}).encode("utf-8")
    data = PREFIX.pack(MAGIC, FORMAT_VERSION, 0, len(text), 0) + text
    while data:
        data = data[os.write(fd, data):]


def _needs_dict(needs: Any) -> Dict[str, Any]:
    if hasattr(needs, "to_json"):
        out = dict(needs.to_json())
    elif isinstance(needs, dict):
        out = dict(needs)
    else:
        out = {k: getattr(needs, k) for k in NEEDS_FIELDS if hasattr(needs, k)}
    if out.get("image_hw") is not None:
        out["image_hw"] = [int(v) for v in out["image_hw"]]
    return out


def _json_default(o: Any) -> Any:
    if np is not None and isinstance(o, np.generic):
        return o.item()
    if np is not None and isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (tuple, set, frozenset)):
        return list(o)
    raise TypeError("{} is not JSON-serialisable".format(type(o).__name__))


class Server:
    """One model behind the channel."""

    def __init__(self, channel: _Channel) -> None:
        self.channel = channel
        self.model: Any = None
        self.log_path: Optional[str] = None
        self.contract: Dict[str, Any] = {}

    def log_traceback(self, stage: str, err: BaseException) -> None:
        text = "--- worker {} (pid {}): {} ---\n{}".format(
            stage, os.getpid(), _exception_line(err), "".join(traceback.format_exception(type(err), err, err.__traceback__))
        )
        try:
            if self.log_path:
                with open(self.log_path, "a") as f:
                    f.write(text)
            else:
                sys.stderr.write(text)
                sys.stderr.flush()
        except OSError:
            sys.stderr.write(text)

    def fail(self, stage: str, message: str) -> None:
        self.channel.send("error", {"stage": stage, "message": " ".join(str(message).split())})

    def init(self, header: Dict[str, Any]) -> bool:
        """Build the model and reply hello; False (after an error reply) when it cannot be."""
        if header.get("kind") != "init":
            self.fail("protocol", "expected an init message first, got {!r}".format(header.get("kind")))
            return False
        self.log_path = header.get("log_path")
        self.contract = header.get("contract") or {}
        if header.get("protocol") != PROTOCOL_VERSION:
            self.fail("protocol", "the client speaks model protocol {!r}, this worker {}".format(header.get("protocol"), PROTOCOL_VERSION))
            return False
        spec_text = str(header.get("spec", ""))
        try:
            spec = _load_spec()
            factory, _module = spec.resolve_factory(spec_text)
        except Exception as err:  # noqa: BLE001 - SpecError or a broken spec.py: reported, not raised
            self.log_traceback("import", err)
            self.fail("spec", str(err) if type(err).__name__ == "SpecError" else _exception_line(err))
            return False
        kwargs = dict(header.get("kwargs") or {})
        try:
            model = factory(**kwargs)
        except Exception as err:  # noqa: BLE001 - the factory's own bug
            self.log_traceback("factory", err)
            tb = traceback.extract_tb(err.__traceback__)
            if isinstance(err, TypeError) and len(tb) == 1:  # raised by the call itself, not inside it
                self.fail("factory", "--model {!r}: the factory rejected its arguments {}: {}".format(spec_text, sorted(kwargs), err))
            else:
                self.fail("factory", "--model {!r}: the factory raised {}".format(spec_text, _exception_line(err)))
            return False
        missing = [a for a in ("name", "channels", "needs", "predict") if not hasattr(model, a)]
        if missing:
            self.fail("model", "--model {!r}: the factory returned {}, which lacks {}; a model needs name, channels, "
                      "needs and predict(frames)".format(spec_text, type(model).__name__, missing))
            return False
        try:
            provenance = model.provenance() if callable(getattr(model, "provenance", None)) else None
            fields = {
                "protocol": PROTOCOL_VERSION, "name": model.name, "channels": list(model.channels),
                "needs": _needs_dict(model.needs), "provenance": provenance,
                "has_reset": callable(getattr(model, "reset", None)), "python": sys.executable,
                "python_version": "{}.{}.{}".format(*sys.version_info[:3]), "numpy": np.__version__,
                "frame_class": _frame_classes()[2], "pid": os.getpid(),
            }  # fmt: skip
            fields = json.loads(json.dumps(fields, default=_json_default, allow_nan=False))
        except Exception as err:  # noqa: BLE001 - provenance() raising or not JSON-able
            self.log_traceback("hello", err)
            self.fail("model", "--model {!r}: name, channels, needs or provenance() cannot be sent (JSON): {}".format(
                spec_text, _exception_line(err)))
            return False
        self.model = model
        self.channel.send("hello", fields)
        return True

    def handle(self, header: Dict[str, Any], arrays: Dict[str, Any]) -> bool:
        """Serve one request; False when the worker should exit."""
        kind = header["kind"]
        if kind == "bye":
            return False
        if kind == "predict":
            try:
                frames = build_frames(header, arrays, self.contract)
            except Exception as err:  # noqa: BLE001 - a frame this side cannot rebuild
                self.log_traceback("frames", err)
                self.fail("frames", "rebuilding the frames failed: {}".format(_exception_line(err)))
                return True
            try:
                probs = self.model.predict(frames)
            except Exception as err:  # noqa: BLE001 - the model's own bug: report, keep serving
                self.log_traceback("predict", err)
                self.fail("predict", _exception_line(err))
                return True
            if not isinstance(probs, np.ndarray) or probs.dtype.kind not in "biuf":
                what = type(probs).__name__ if not isinstance(probs, np.ndarray) else "an array of dtype {}".format(probs.dtype)
                self.fail("predict", "predict() returned {}; return a numpy float32 array (frames, channels, Z, X) "
                          "(call .cpu().numpy() on a tensor)".format(what))
                return True
            self.channel.send("probs", {}, (("probs", probs),))
            return True
        if kind == "reset":
            try:
                if callable(getattr(self.model, "reset", None)):
                    self.model.reset(header.get("seed"))
            except Exception as err:  # noqa: BLE001
                self.log_traceback("reset", err)
                self.fail("reset", _exception_line(err))
                return True
            self.channel.send("ok")
            return True
        self.fail("protocol", "unexpected message kind {!r} after init".format(kind))
        return False


def main() -> int:
    # The protocol channel is ours alone: dup the pipes, then point fd 1 at stderr (the log) and
    # fd 0 at /dev/null before anything of the model runs.
    fd_in, fd_out = os.dup(0), os.dup(1)
    os.dup2(2, 1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.stdout = sys.stderr
    if np is None:
        _send_error_raw(fd_out, "numpy", NUMPY_IMPORT_ERROR)
        return 1
    channel = _Channel(fd_in, fd_out)
    server = Server(channel)
    try:
        first = channel.receive()
        if first is None:
            return 0
        if not server.init(first[0]):
            return 1
        while True:
            msg = channel.receive()
            if msg is None or not server.handle(*msg):
                return 0
    except WireError as err:
        try:
            server.fail("protocol", str(err))
        except OSError:
            pass
        return 1
    except BrokenPipeError:  # the client went away
        return 0


if __name__ == "__main__":
    sys.exit(main())
