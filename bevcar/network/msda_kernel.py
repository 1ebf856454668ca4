"""Build-on-first-use C++/OpenMP kernel for multi-scale deformable attention on the CPU.

The plain-PyTorch path in ``bevcar.network.deform_attn`` spends most of a CPU forward copying
each level into a (N*M, D, H, W) layout for ``grid_sample`` and reducing the samples; the kernel
in ``csrc/msda.cpp`` reads the (N, S, M, D) values in place. It is compiled lazily by
``torch.utils.cpp_extension`` into the torch extensions cache (``$TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions/<python>_<cuda>/``), never at install time. The build folder is named
after a hash of the source and flags, so checkouts with different sources that share the cache
never rebuild over each other, and an unchanged source is compiled once per machine (about
40 s of g++ on an idle 2-core machine; a few minutes under load).

``BEVCAR_MSDA`` selects the path: ``auto`` (default: the kernel, or the reference with one
warning when it cannot be built), ``kernel`` (the kernel or an error), ``reference`` (always the
plain-PyTorch path, announced once).
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
import time
import warnings
from pathlib import Path
from types import ModuleType

import torch

ENV_VAR = "BEVCAR_MSDA"
MODES = ("auto", "kernel", "reference")
SOURCE = Path(__file__).resolve().parent / "csrc" / "msda.cpp"
_EXT_NAME = "bevcar_msda_cpu"
# Vector ISA flags per torch CPU capability (~1.3x over the baseline x86-64 build). The
# capability is part of the extension name, so a cache shared by different CPUs never hands a
# binary to one that lacks its instructions.
_ISA_FLAGS = {
    "AVX512": ["-mavx2", "-mfma", "-mavx512f", "-mavx512bw", "-mavx512dq", "-mavx512vl"],
    "AVX2": ["-mavx2", "-mfma"],
}

_ext: dict[str, ModuleType | None] = {}  # "ext" -> built module, or None once the build failed
_build_error: list[str] = []
_announced: set[str] = set()


class MSDAFallbackWarning(RuntimeWarning):
    """Multi-scale deformable attention runs on the slower plain-PyTorch path."""


class MSDAKernelError(RuntimeError):
    """BEVCAR_MSDA=kernel was asked for but the CPU kernel could not be built."""


def mode() -> str:
    """The path ``BEVCAR_MSDA`` asks for; an unknown value is an error naming the valid ones."""
    value = os.environ.get(ENV_VAR, "auto").strip().lower() or "auto"
    if value not in MODES:
        raise ValueError(f"{ENV_VAR}={value!r} is not one of {', '.join(MODES)}; unset it for the default 'auto'")
    return value


def _announce(key: str, message: str) -> None:
    """One warning per reason and process, so a fallback is visible but not repeated per call."""
    if key not in _announced:
        _announced.add(key)
        warnings.warn(message, MSDAFallbackWarning, stacklevel=4)


def build_name(isa: str, cflags: list[str]) -> str:
    """Extension (and cache folder) name: ISA plus a hash of the source text and the flags.

    Why: ``cpp_extension`` keys its cache folder by name only and rebuilds when another source
    path or text was built there last; two checkouts sharing one cache would recompile on every
    process start. With the hash of the text and of the path each checkout gets its own folder
    (the path counts: two checkouts of the same text rebuilt each other's folder, ~35 s each).
    """
    digest = hashlib.sha1(SOURCE.read_bytes() + f"{SOURCE}|{' '.join(cflags)}".encode()).hexdigest()[:10]
    return f"{_EXT_NAME}_{isa.lower()}_{digest}"


def _build() -> ModuleType | None:
    if "ext" in _ext:
        return _ext["ext"]
    try:
        # Function-local: cpp_extension pulls in setuptools and the compiler toolchain, which only
        # the first deformable attention of a process needs. Its import logs "No CUDA runtime is
        # found" on every CPU-only machine although this CPU kernel needs none: kept quiet there.
        cpp_log = logging.getLogger("torch.utils.cpp_extension")
        level = cpp_log.level
        if not torch.cuda.is_available():
            cpp_log.setLevel(logging.ERROR)
        try:
            from torch.utils import cpp_extension
        finally:
            cpp_log.setLevel(level)

        isa = torch.backends.cpu.get_cpu_capability()
        isa_flags = _ISA_FLAGS.get(isa, [])
        cflags = ["-O3", "-fopenmp", *isa_flags]
        name = build_name(isa if isa_flags else "generic", cflags)
        build_dir = Path(cpp_extension._get_build_directory(name, verbose=False))  # noqa: SLF001
        t0 = time.perf_counter()
        fresh = not (build_dir / f"{name}.so").is_file()
        if fresh:  # the one-time build says what it does and how long it takes
            print(
                f"bevcar: compiling the CPU kernel of multi-scale deformable attention into {build_dir} "
                "(once per machine: about 40 s on 2 idle cores, a few minutes under load) ...",
                file=sys.stderr, flush=True,
            )  # fmt: skip
        ext = cpp_extension.load(name=name, sources=[str(SOURCE)], extra_cflags=cflags, extra_ldflags=["-fopenmp"], verbose=False)
        if fresh:
            print(f"bevcar: kernel built in {time.perf_counter() - t0:.0f} s; later runs load it", file=sys.stderr, flush=True)
    except Exception as exc:  # noqa: BLE001 - any toolchain failure means "use the reference"
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        _build_error.append(f"{type(exc).__name__}: {first[:200]}")
        ext = None
    _ext["ext"] = ext
    return ext


def get_kernel() -> ModuleType | None:
    """The compiled kernel module, or None when the reference path is to be used (announced)."""
    m = mode()
    if m == "reference":
        _announce("reference", f"{ENV_VAR}=reference: multi-scale deformable attention uses the plain-PyTorch path")
        return None
    ext = _build()
    if ext is None:
        reason = _build_error[-1] if _build_error else "unknown error"
        if m == "kernel":
            raise MSDAKernelError(
                f"{ENV_VAR}=kernel but the CPU kernel {SOURCE.name} did not build ({reason}); "
                "install g++ and ninja, or unset the variable to fall back to the plain-PyTorch path"
            )
        _announce(
            "build",
            f"multi-scale deformable attention CPU kernel unavailable ({reason}); using the slower "
            f"plain-PyTorch path. Install g++ and ninja, or set {ENV_VAR}=reference to choose it explicitly",
        )
    return ext
