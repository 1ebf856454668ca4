"""The evaluation frames of a robustness run, rebuilt from the run's arguments.

Why a module of its own: the robustness job evaluates these frames and the report's qualitative
panels regenerate one of them later (runs store IoU counts, not inputs). Both must see exactly
the same stream, so both build it here from the same :class:`EvalFrames` (the data part of a
run's ``run.json``), and neither imports the other.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from bevcar.contract import BEVTarget, SensorFrame
from bevcar.contract.errors import ConfigError
from bevcar.data.nuscenes import NuScenesFrames
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

#: Simulated scenarios of an evaluation run unless it names others.
DEFAULT_SCENARIOS: tuple[str, ...] = ("urban_grid", "highway", "unprotected_turn")
DATA_SOURCES: tuple[str, ...] = ("sim", "nuscenes")


@dataclass(frozen=True)
class EvalFrames:
    """Which frames a run evaluates: the first ``frames`` of simulated scenarios or a nuScenes split.

    Attributes:
        data: ``sim`` or ``nuscenes``.
        frames: how many frames (sim: generated; nuScenes: the first N of the split).
        seed: seed of the simulated scenes (episode seeds start at ``EVAL_SEED_OFFSET + seed``).
        scenarios: scenario names or YAML paths (``data == "sim"``).
        dataroot, version, split: the nuScenes source (``data == "nuscenes"``).
    """

    data: str = "sim"
    frames: int = 8
    seed: int = 0
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    dataroot: str | None = None
    version: str = "v1.0-trainval"
    split: str = "drn"

    @classmethod
    def from_run_args(cls, args: Mapping[str, Any], *, frames: int | None = None) -> EvalFrames:
        """The frames of a run from its ``run.json`` (or ``summary.json["args"]``) identity."""
        return cls(
            data=str(args.get("data", "sim")),
            frames=int(args.get("frames", 8) if frames is None else frames),
            seed=int(args.get("seed", 0)),
            scenarios=tuple(args.get("scenarios", DEFAULT_SCENARIOS)),
            dataroot=args.get("dataroot"),
            version=str(args.get("version", "v1.0-trainval")),
            split=str(args.get("split", "drn")),
        )


def eval_frames(
    source: EvalFrames, image_hw: tuple[int, int]
) -> Iterator[tuple[SensorFrame, BEVTarget]]:
    """The (frame, target) pairs of ``source`` in a fixed order, images rendered at ``image_hw``.

    Raises ConfigError for an unknown data source, ScenarioError for a bad scenario and a
    NuScenesDataError (a FileFormatError) for a dataroot, version or split that cannot be read.
    """
    if source.data == "sim":
        spec = SimStreamSpec(
            tuple(source.scenarios), source.frames, EVAL_SEED_OFFSET + source.seed, image_hw
        )
        yield from sim_frames(spec)
        return
    if source.data != "nuscenes":
        raise ConfigError(f"data source {source.data!r} is unknown; use one of {DATA_SOURCES}")
    if not source.dataroot:
        raise ConfigError("nuScenes frames need a dataroot (the folder holding the version folder)")
    ds = NuScenesFrames(source.dataroot, source.version, source.split)
    for i in range(min(source.frames, len(ds))):
        yield ds[i]
