"""Graded, seeded corruptions of the testbed's SensorFrames (camera, camera failures, radar).

Public API::

    from corruptions import apply, get_corruption, list_corruptions, CorruptionError
    out = apply(frame, "night_rain", severity=3, seed=0)
    fog = get_corruption("fog"); out = fog(frame, 2, seed=7)

Every corruption maps SensorFrame -> SensorFrame without touching the input, is bit-identical for
the same (frame, severity, seed, history), and appends what it did to ``meta['corruptions']``.
See corruptions.base (seeding), corruptions.compose (composites), corruptions.stream (the one
way to run a corruption over a drive, in both loops) and
``python -m corruptions list``. Rules, catalog and metrics: docs/corruptions.md.
"""

from __future__ import annotations

from collections.abc import Sequence

from bevcontract import SensorFrame

from .base import Context, Corruption, CorruptionError, make_rng, stable_hash
from .compose import compose
from .registry import all_corruptions, compose_names, get_corruption, list_corruptions
from .stream import CorruptionStream

__all__ = [
    "Context",
    "Corruption",
    "CorruptionError",
    "CorruptionStream",
    "all_corruptions",
    "apply",
    "compose",
    "compose_names",
    "get_corruption",
    "list_corruptions",
    "make_rng",
    "stable_hash",
]


def apply(
    frame: SensorFrame,
    name: str,
    severity: int,
    seed: int = 0,
    history: Sequence[SensorFrame] = (),
) -> SensorFrame:
    """Apply the corruption ``name`` (registry name or "a+b" spec) at ``severity``."""
    return get_corruption(name)(frame, severity, seed=seed, history=history)
