"""Resolve a model spec (``pkg.module:factory`` or ``path/to/file.py:factory``) to its factory.

Standard library only, on purpose: the worker server (:mod:`bevcar.models.worker_server`) runs
this same code inside another interpreter that has neither torch nor this package installed, so
the two sides resolve a spec by one rule.

Errors are :class:`SpecError` (a ``ValueError``) with one line that names the spec, the problem
and the fix; :mod:`bevcar.models.registry` turns them into the testbed's boundary errors.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import re
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: ``module.path:attr`` (dotted identifiers on both sides; attr may be dotted, e.g. Class.build).
_MODULE_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


class SpecError(ValueError):
    """A spec that names no importable factory (one line: what, why, how to fix)."""


def is_factory_spec(text: str) -> bool:
    """Whether ``text`` looks like ``module:factory`` or ``file.py:factory`` (not a preset name)."""
    if ":" not in text:
        return False
    target, _, attr = text.rpartition(":")
    return bool(attr) and (target.endswith(".py") or bool(_MODULE_SPEC.match(text)))


def _exception_line(err: BaseException) -> str:
    """``Type: message`` of ``err`` on one line, with the file and line it was raised at."""
    tb = traceback.extract_tb(err.__traceback__)
    at = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    msg = " ".join(str(err).split())
    return f"{type(err).__name__}: {msg}{at}" if msg else f"{type(err).__name__}{at}"


def _import_file(path: Path, spec: str) -> Any:
    if not path.is_file():
        raise SpecError(f"--model {spec!r}: file {str(path)!r} does not exist; pass PATH.py:FACTORY with an existing file")
    # A stable module name per file, so a re-import (shard processes, a second model) finds it.
    name = "bevcar_plugin_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
    if name in sys.modules:
        return sys.modules[name]
    mod_spec = importlib.util.spec_from_file_location(name, path)
    if mod_spec is None or mod_spec.loader is None:
        raise SpecError(f"--model {spec!r}: {str(path)!r} cannot be imported as a Python file")
    module = importlib.util.module_from_spec(mod_spec)
    sys.modules[name] = module
    # The file's folder on sys.path, so the plug-in can import its sibling modules.
    folder = str(path.resolve().parent)
    if folder not in sys.path:
        sys.path.insert(0, folder)
    try:
        mod_spec.loader.exec_module(module)
    except Exception as err:  # a plug-in's own bug: name the file and the exception
        del sys.modules[name]
        raise SpecError(f"--model {spec!r}: importing {str(path)!r} raised {_exception_line(err)}") from err
    return module


def _import_module(module_name: str, spec: str) -> Any:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and (module_name == err.name or module_name.startswith(err.name + ".")):
            raise SpecError(
                f"--model {spec!r}: no module named {err.name!r}; install the package (pip install -e PATH) "
                "or pass a file as PATH.py:FACTORY"
            ) from None
        raise SpecError(f"--model {spec!r}: importing {module_name!r} raised {_exception_line(err)}") from err
    except Exception as err:
        raise SpecError(f"--model {spec!r}: importing {module_name!r} raised {_exception_line(err)}") from err


def resolve_factory(spec: str) -> tuple[Callable[..., Any], Any]:
    """(factory, module) named by ``spec``; a :class:`SpecError` when it cannot be had."""
    target, sep, attr = spec.rpartition(":")
    if not sep or not target or not attr:
        raise SpecError(f"--model {spec!r}: give MODULE:FACTORY or PATH.py:FACTORY")
    module = _import_file(Path(target).expanduser(), spec) if target.endswith(".py") else _import_module(target, spec)
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            public = sorted(n for n in dir(module) if not n.startswith("_") and callable(getattr(module, n)))
            raise SpecError(f"--model {spec!r}: {target} has no {attr!r}; callables there: {public[:12]}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise SpecError(f"--model {spec!r}: {attr!r} in {target} is a {type(obj).__name__}, not a factory (callable)")
    return obj, module


def module_version(module: Any) -> str | None:
    """The installed distribution version of ``module``'s top-level package, or its
    ``__version__``, or None (a loose file)."""
    from importlib import metadata  # stdlib; kept local so this module stays import-light

    top = getattr(module, "__name__", "").split(".")[0]
    try:
        packages = metadata.packages_distributions().get(top, [])
        if packages:
            return metadata.version(packages[0])
    except Exception:  # noqa: BLE001 - broken metadata of another package must not stop a run
        pass
    version = getattr(module, "__version__", None)
    return str(version) if version is not None else None
