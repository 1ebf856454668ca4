"""Find and load any BEV model by one spec string, the same way in every job.

A spec is one of

* a BEVCar preset name (``tiny``, ``bevcar-dinov2``, ...; :data:`bevcar.network.config.PRESETS`);
* the name of a pip-installed plug-in: an entry point in the group :data:`ENTRY_POINT_GROUP`
  (``[project.entry-points."bevcar.models"] my-model = "my_pkg.model:build"``);
* ``pkg.module:factory`` or ``path/to/file.py:factory``;
* any of the last two followed by ``@PYTHON``: the model runs in that other interpreter
  (:mod:`bevcar.models.worker`), e.g. a model pinned to an older torch.

The factory is called with the ``--model-arg key=value`` pairs (strings) or the mapping of a
``--model-args FILE.yaml`` as keyword arguments and returns an object that keeps the model
protocol (:mod:`bevcontract.model`). :func:`load` wraps it in a :class:`CheckedModel`, which
checks every output against the contract and expands it to the eight contract channels (NaN
where a channel is not predicted), and records the model's provenance (spec, module, version,
factory arguments, the source file's and the weights' sha256).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from bevcontract import OUTPUT_CHANNELS, SensorFrame
from bevcontract.errors import CheckpointError, UsageError
from bevcontract.model import (
    PLANNER_CHANNELS,
    PROTOCOL_VERSION,
    BEVModel,
    ModelError,
    check_model,
    check_output,
    expand_channels,
)
from bevcar.data.pipeline import resize_images
from bevcar.models.cache import ArrayKeyedCache
from bevcar.models.spec import SpecError, is_factory_spec, module_version, resolve_factory
from bevcar.models.worker import WorkerModel
from bevcar.network.config import PRESETS

#: Entry-point group through which pip-installed packages offer models.
ENTRY_POINT_GROUP = "bevcar.models"

#: ``--model-arg worker.KEY=VALUE`` sets an option of the worker (``SPEC@PYTHON``), not a factory
#: argument: ``timeout_s`` (longest wait for a reply, default 120) and ``log`` (its log file).
WORKER_ARG_PREFIX = "worker."
WORKER_OPTIONS = ("timeout_s", "log")


def entry_points() -> dict[str, str]:
    """Installed plug-ins: entry-point name -> ``module:factory``."""
    return {ep.name: ep.value for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def known_names() -> list[str]:
    """Presets and installed plug-in names (what a bare ``--model NAME`` may be)."""
    return sorted(PRESETS) + sorted(n for n in entry_points() if n not in PRESETS)


def check_spec(spec: str) -> None:
    """Refuse a spec that cannot name a model (no import yet: cheap, for argument parsing)."""
    if spec in PRESETS or spec in entry_points():
        return
    target, at, python = spec.rpartition("@")
    if at and is_factory_spec(target):
        if not python:
            raise UsageError(f"--model {spec!r}: give the worker's interpreter after '@', e.g. {target}@ENV/bin/python")
        return
    if is_factory_spec(spec):
        return
    raise UsageError(
        f"--model {spec!r} is unknown; choose a preset or installed plug-in {known_names()}, "
        "or give MODULE:FACTORY, PATH.py:FACTORY (python -m bevcar.models list)"
    )


def parse_model_args(pairs: Sequence[str] | None, yaml_file: str | None) -> dict[str, Any]:
    """``--model-arg key=value`` pairs (strings) and/or ``--model-args FILE.yaml`` (a mapping)."""
    out: dict[str, Any] = {}
    if yaml_file:
        path = Path(yaml_file)
        if not path.is_file():
            raise UsageError(f"--model-args {yaml_file!r} does not exist; pass a YAML file of factory arguments")
        try:
            loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (yaml.YAMLError, UnicodeDecodeError) as err:
            raise UsageError(f"--model-args {yaml_file!r} is not valid YAML ({type(err).__name__})") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict) or not all(isinstance(k, str) for k in loaded):
            raise UsageError(f"--model-args {yaml_file!r} must hold a mapping of argument names to values")
        out.update(loaded)
    for pair in pairs or ():
        key, eq, value = pair.partition("=")
        worker_key = key.strip().startswith(WORKER_ARG_PREFIX)
        if not eq or not (key.strip().isidentifier() or worker_key):
            raise UsageError(f"--model-arg {pair!r}: write KEY=VALUE with KEY a Python identifier")
        if worker_key and key.strip()[len(WORKER_ARG_PREFIX) :] not in WORKER_OPTIONS:
            raise UsageError(
                f"--model-arg {pair!r}: the worker options are {[WORKER_ARG_PREFIX + k for k in WORKER_OPTIONS]}"
            )
        out[key.strip()] = value
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v if isinstance(v, (str, int, float, bool)) or v is None else repr(v)


class CheckedModel:
    """A protocol model as the jobs use it: outputs checked, channels expanded, provenance kept.

    Attributes:
        model: the plug-in's (or preset's) own object.
        spec: the spec it was loaded from; ``args`` the factory arguments.
        name, channels, needs: the model's declaration.
        provenance: JSON-able record (spec, kind, module, version, args, sha256s, model's own).
    """

    def __init__(self, model: BEVModel, spec: str, args: Mapping[str, Any], provenance: dict[str, Any]) -> None:
        self.model = model
        self.spec = spec
        self.args = dict(args)
        self.name: str = model.name
        self.channels: tuple[str, ...] = tuple(model.channels)
        self.needs = model.needs
        self.provenance = provenance
        self.weights_line = provenance_line(provenance)
        # Resized images (and intrinsics) of recent source images, shared by a frame's variants.
        self._resized: ArrayKeyedCache[tuple[NDArray[np.uint8], NDArray[np.float64]]] = ArrayKeyedCache(8)

    @property
    def predicts_all(self) -> bool:
        return self.channels == OUTPUT_CHANNELS

    @property
    def stats(self) -> dict[str, int] | None:
        stats = getattr(self.model, "stats", None)
        return dict(stats) if isinstance(stats, dict) else None

    def predict(self, frames: Sequence[SensorFrame]) -> NDArray[np.float32]:
        """(B, 8, Z, X) float32 in OUTPUT_CHANNELS order; NaN in channels the model does not predict."""
        frames = [self._at_model_size(f) for f in frames]
        try:
            probs = self.model.predict(frames)
        except ModelError:
            raise
        except Exception as err:  # the model's own bug: one line naming it (traceback kept as cause)
            raise ModelError(
                f"model {self.name!r} ({self.spec}) raised {type(err).__name__}: {' '.join(str(err).split())[:300]}"
            ) from err
        probs = check_output(probs, len(frames), self.channels, self.name)
        return expand_channels(probs, self.channels)

    def _at_model_size(self, frame: SensorFrame) -> SensorFrame:
        """``frame`` with its images resized to ``needs.image_hw`` (intrinsics scaled), if it has one."""
        hw = self.needs.image_hw
        if hw is None or frame.image_hw == tuple(hw):
            return frame
        check = frame.pix_T_cam.tobytes()
        hit = self._resized.get(frame.images, check)
        if hit is None:
            images, K = resize_images(frame.images, frame.pix_T_cam, (int(hw[0]), int(hw[1])))
            hit = (images, K.astype(np.float64))
            self._resized.put(frame.images, check, hit)
        return frame.replace(images=hit[0], pix_T_cam=hit[1])

    def reset(self, seed: int) -> None:
        reset = getattr(self.model, "reset", None)
        if callable(reset):
            reset(int(seed))

    def close(self) -> None:
        close = getattr(self.model, "close", None)
        if callable(close):
            close()

    def check_planner_channels(self, option: str = "--model") -> None:
        """The closed loop's planner reads drivable area and vehicles: refuse a model without them."""
        missing = [c for c in PLANNER_CHANNELS if c not in self.channels]
        if missing:
            raise UsageError(
                f"{option} {self.spec!r}: the planner drives on {list(PLANNER_CHANNELS)}, and model "
                f"{self.name!r} does not predict {missing}; evaluate it open loop (python -m bevcar.robustness)"
            )


def _plugin(spec: str, args: Mapping[str, Any], *, kind: str) -> CheckedModel:
    try:
        factory, module = resolve_factory(spec)
    except SpecError as err:
        raise ModelError(str(err)) from None
    try:
        model = factory(**args)
    except TypeError as err:
        raise ModelError(f"--model {spec!r}: the factory rejected its arguments {sorted(args)}: {err}") from None
    except ModelError:
        raise
    except Exception as err:  # the plug-in's own failure while building: one line naming it
        raise ModelError(f"--model {spec!r}: the factory raised {type(err).__name__}: {' '.join(str(err).split())[:300]}") from err
    try:
        check_model(model, f"--model {spec!r}")
    except BaseException:
        close = getattr(model, "close", None)
        if callable(close):
            close()
        raise
    target = spec.rpartition(":")[0]
    own = getattr(model, "provenance", None)
    prov: dict[str, Any] = {
        "spec": spec, "kind": kind, "name": model.name, "protocol": PROTOCOL_VERSION,
        "module": getattr(module, "__name__", target), "version": module_version(module),
        "factory_args": _jsonable(dict(args)), "channels": list(model.channels), "needs": model.needs.to_json(),
        "model": _jsonable(own()) if callable(own) else None,
    }  # fmt: skip
    if target.endswith(".py"):
        prov["source_sha256"] = _sha256(Path(target).expanduser())
    return CheckedModel(model, spec, args, prov)


def load(
    spec: str,
    args: Mapping[str, Any] | None = None,
    *,
    device: str = "cpu",
    checkpoint: str | Path | None = None,
    seed: int = 0,
) -> CheckedModel:
    """The model named by ``spec`` (see the module docstring), ready for every job.

    ``checkpoint`` and ``seed`` apply to presets (their weights, or seeded random weights);
    ``args`` to factories. Errors are BoundaryErrors with one line naming the spec and the fix.
    """
    args = dict(args or {})
    check_spec(spec)
    if spec in PRESETS:
        # torch only for presets: plug-in, oracle and surrogate runs never import it
        from bevcar.models.bevcar_adapter import build_preset  # noqa: PLC0415

        if args:
            raise UsageError(f"--model {spec!r} is a BEVCar preset; it takes --checkpoint, not factory arguments {sorted(args)}")
        try:
            model = build_preset(spec, checkpoint, device, seed=seed)
        except CheckpointError as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise CheckpointError(first if first.startswith("--checkpoint") else f"--checkpoint: {first}") from None
        prov = {"spec": spec, "kind": "preset", "name": spec, "protocol": PROTOCOL_VERSION, **model.provenance()}
        checked = CheckedModel(model, spec, {}, prov)
        checked.weights_line = model.weights_line
        return checked
    if checkpoint:
        raise UsageError(f"--checkpoint applies to BEVCar presets; pass {spec!r}'s weights as a factory argument (--model-arg)")
    target, at, python = spec.rpartition("@")
    options = {k[len(WORKER_ARG_PREFIX) :]: args.pop(k) for k in list(args) if k.startswith(WORKER_ARG_PREFIX)}
    if options and not (at and is_factory_spec(target)):
        raise UsageError(f"--model-arg {WORKER_ARG_PREFIX}*: {spec!r} is not a worker model (SPEC@PYTHON)")
    if at and is_factory_spec(target):
        worker = WorkerModel(
            python, target, {k: str(v) for k, v in args.items()},
            timeout_s=_worker_timeout(options.get("timeout_s", 120.0)), log_path=options.get("log") or None,
        )  # fmt: skip
        try:
            check_model(worker, f"--model {spec!r}")
        except BaseException:
            worker.close()
            raise
        prov = {
            "spec": spec, "kind": "worker", "name": worker.name, "protocol": PROTOCOL_VERSION,
            "factory_args": _jsonable(args), "channels": list(worker.channels), "needs": worker.needs.to_json(),
            "model": _jsonable(worker.provenance()),
        }  # fmt: skip
        if target.rpartition(":")[0].endswith(".py"):
            prov["source_sha256"] = _sha256(Path(target.rpartition(":")[0]).expanduser())
        return CheckedModel(worker, spec, args, prov)
    eps = entry_points()
    if spec in eps:
        checked = _plugin(eps[spec], args, kind="entry-point")
        checked.provenance["entry_point"] = spec
        checked.spec = spec
        return checked
    return _plugin(spec, args, kind="plugin")


def _worker_timeout(value: Any) -> float:
    try:
        timeout_s = float(value)
    except (TypeError, ValueError):
        timeout_s = float("nan")
    if not (timeout_s > 0 and timeout_s < float("inf")):
        raise UsageError(f"--model-arg {WORKER_ARG_PREFIX}timeout_s={value!r}: give a positive number of seconds")
    return timeout_s


def provenance_line(prov: Mapping[str, Any]) -> str:
    """One line naming what was loaded (printed by the jobs before they start)."""
    if prov.get("kind") == "preset":
        sha = str(prov.get("sha256") or "")[:12]
        return f"{prov.get('name')}: weights {prov.get('weights')} sha256 {sha}" if sha else f"{prov.get('name')}: {prov.get('training')}"
    version = f" {prov['version']}" if prov.get("version") else ""
    weights = (prov.get("model") or {}).get("sha256") if isinstance(prov.get("model"), Mapping) else None
    return (
        f"{prov.get('name')}: {prov.get('kind')} {prov.get('spec')}{version}, channels {len(prov.get('channels', []))}/8"
        + (f", weights sha256 {str(weights)[:12]}" if weights else "")
        + (f", args {prov.get('factory_args')}" if prov.get("factory_args") else "")
    )


#: The provenance keys that must match for a reader (the report) to re-run "the same" model.
IDENTITY_KEYS = ("spec", "kind", "name", "version", "factory_args", "channels", "source_sha256", "sha256", "weights")


def identity(prov: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a provenance record that says which model this is (compared on resume/report)."""
    out = {k: prov.get(k) for k in IDENTITY_KEYS if k in prov}
    if prov.get("kind") == "preset" and prov.get("trained") is False:  # random weights: their seed
        out["training"] = prov.get("training")
    own = prov.get("model")
    if isinstance(own, Mapping) and own.get("sha256"):
        out["model_sha256"] = own.get("sha256")
    return out


def same_model(recorded: Mapping[str, Any] | None, loaded: CheckedModel) -> str | None:
    """None if ``loaded`` is the model a run recorded, else one phrase saying what differs."""
    if not recorded:
        return f"the run does not record which model {loaded.name!r} was"
    a, b = identity(recorded), identity(loaded.provenance)
    diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    if diff:
        return f"{loaded.name!r} loaded now differs from the run's in {diff}"
    return None
