"""A job's ``--help`` and argument checks do not pay for the heavy libraries it only needs at work:
torch (a preset model, training), the nuScenes devkit (``--data nuscenes``), Ray (``--executor
ray``). Measured on this 2-core machine: ``python -m bevcar.robustness --help`` 4.7 s -> 1.0 s,
``python -m bevcar.suite --help`` 2.9 s -> 1.9 s, ``python -m bevcar.train --help`` 6.2 s -> 0.2 s (the
training loop moved to the library module bevcar.training, imported after the arguments parsed)."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("torch", "nuscenes", "ray", "sklearn")


@pytest.mark.parametrize(
    "module", ["bevcar.robustness", "bevcar.suite", "bevcar.study", "bevcar.train", "bevcar.models.__main__", "corruptions.__main__"]
)
def test_importing_a_job_loads_no_heavy_library(module: str) -> None:
    code = f"import sys, {module}; print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"importing {module} loads {out}"
