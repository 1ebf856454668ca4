"""The evaluation frames of a robustness run, rebuilt from the run's arguments.

Why a module of its own: the robustness job evaluates these frames and the report's qualitative
panels regenerate one of them later (runs store IoU counts, not inputs). Both must see exactly
the same stream, so both build it here from the same :class:`EvalFrames` (the data part of a
run's ``run.json``), and neither imports the other. It chooses *which* frames a run evaluates
(simulated or nuScenes); ``sim.frame_source`` is what renders simulated frames.

How frames are spread, so that a small ``--frames`` still covers what the run names:

* **sim**: episodes visit the scenarios in turn (episode e runs scenario ``e % S`` with episode
  seed ``EVAL_SEED_OFFSET + seed + e``) and each episode gives only
  :data:`EVAL_FRAMES_PER_EPISODE` evaluated keyframe, so 8 frames of 3 scenarios come from 8
  episodes of 3 scenarios, not from one episode. With several conditions, each scenario is rendered
  in each condition in turn. The stream of N frames is the first N frames of any longer one.
* **nuScenes**: N frames evenly spaced over the split (every sample when N is the split size), so
  the day/rain/night order of the ``drn`` split is covered by a few frames too.

History: temporal corruptions (frozen frames, latency) read the previous frames of the scene, so
every evaluated frame is preceded by up to :data:`HISTORY_KEYFRAMES` earlier keyframes of its
episode or scene. :func:`eval_stream` yields them flagged as history (fed to the corruption
streams, never scored); :func:`eval_frames` yields only the evaluated frames.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

from bevcontract import CONDITIONS, BEVTarget, SensorFrame
from bevcontract.errors import ConfigError
if TYPE_CHECKING:
    from bevcar.data.nuscenes import NuScenesFrames
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

#: Simulated scenarios of an evaluation run unless it names others: city (crossings, walkways,
#: turns) and motorway (dense traffic, merges, cut-ins), so both map classes and vehicles at all
#: ranges are in the default frames.
DEFAULT_SCENARIOS: tuple[str, ...] = ("urban_grid", "highway", "unprotected_turn", "stop_and_go", "onramp_merge", "cut_in")
#: Rendered conditions of a simulated run unless it names others (each scenario in each in turn).
DEFAULT_CONDITIONS: tuple[str, ...] = ("day", "rain", "night")
#: Frames of a run unless it names a count. Why 60: at one frame per episode that is 60 scenes,
#: enough for the clean vehicle IoU of the shipped ``tiny`` model to carry a scene-bootstrap
#: interval of about +-5 points (benchmarks/main_job.py), and it still fits the 2-minute budget.
DEFAULT_FRAMES = 60
DATA_SOURCES: tuple[str, ...] = ("sim", "nuscenes")
#: Keyframes one evaluation episode contributes before the stream moves to the next scenario.
#: One: keyframes of one episode share road, traffic and light, so a second one adds little
#: information to the scene-bootstrap intervals while a new episode (0.3 s of simulation) does.
EVAL_FRAMES_PER_EPISODE = 1
#: Earlier keyframes kept before the evaluated ones as history (1.0 s at 2 Hz, the longest lag of
#: the corruption catalog); in sim every episode starts with them.
HISTORY_KEYFRAMES = 2
#: Evaluation seeds run from 0 to MAX_SEED - 1: episode seeds ``EVAL_SEED_OFFSET + seed + e`` then
#: stay above every training seed (all below EVAL_SEED_OFFSET) and far inside SUMO's 32-bit range.
MAX_SEED = 1_000_000
#: Camera size simulator frames are rendered at when no evaluated model asks for one (the tiny
#: presets' input size).
DEFAULT_RENDER_HW: tuple[int, int] = (112, 224)


@dataclass(frozen=True)
class EvalFrames:
    """Which frames a run evaluates: simulated scenarios or a nuScenes split, spread as above.

    Attributes:
        data: ``sim`` or ``nuscenes``.
        frames: how many frames.
        seed: seed of the simulated scenes (episode seeds start at ``EVAL_SEED_OFFSET + seed``).
        scenarios: scenario names, YAML paths or SUMO ``.net.xml`` paths (``data == "sim"``).
        conditions: rendered conditions, cycled per scenario round (``data == "sim"``).
        dataroot, version, split: the nuScenes source (``data == "nuscenes"``).
    """

    data: str = "sim"
    frames: int = DEFAULT_FRAMES
    seed: int = 0
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    conditions: tuple[str, ...] = DEFAULT_CONDITIONS
    dataroot: str | None = None
    version: str = "v1.0-trainval"
    split: str = "drn"

    @classmethod
    def from_run_args(cls, args: Mapping[str, Any], *, frames: int | None = None) -> EvalFrames:
        """The frames of a run from its ``run.json`` (or ``summary.json["args"]``) identity."""
        return cls(
            data=str(args.get("data", "sim")),
            frames=int(args.get("frames", DEFAULT_FRAMES) if frames is None else frames),
            seed=int(args.get("seed", 0)),
            scenarios=tuple(args.get("scenarios", DEFAULT_SCENARIOS)),
            conditions=tuple(args.get("conditions", ("day",))),
            dataroot=args.get("dataroot"),
            version=str(args.get("version", "v1.0-trainval")),
            split=str(args.get("split", "drn")),
        )

    def sim_spec(self, image_hw: tuple[int, int]) -> SimStreamSpec:
        """The simulator stream of a ``sim`` source (episodes spread over scenarios)."""
        if not 0 <= self.seed < MAX_SEED:
            raise ConfigError(f"evaluation seed {self.seed} is outside 0..{MAX_SEED - 1}")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ConfigError(f"conditions {list(self.conditions)}: choose from {list(CONDITIONS)}")
        per_episode = HISTORY_KEYFRAMES + EVAL_FRAMES_PER_EPISODE
        return SimStreamSpec(
            tuple(self.scenarios),
            # an upper bound: episodes that end early give fewer frames; the stream stops at N
            (self.frames + len(self.scenarios)) * per_episode * 4,
            EVAL_SEED_OFFSET + self.seed,
            image_hw,
            frames_per_episode=per_episode,
            condition_cycle=tuple(self.conditions),
        )


@lru_cache(maxsize=4)
def nuscenes_split(dataroot: str, version: str, split: str) -> NuScenesFrames:
    """The split's loader, opened once per process (loading v1.0-trainval's tables takes a while)."""
    # imported here: the devkit (and scikit-learn under it) costs ~1 s, which simulated runs and
    # every --help would pay for nothing
    from bevcar.data.nuscenes import NuScenesFrames  # noqa: PLC0415

    return NuScenesFrames(dataroot, version, split)


def spread_indices(n_available: int, n_frames: int) -> list[int]:
    """``n_frames`` indices evenly spaced over ``range(n_available)``; all of them if n >= available."""
    if n_frames >= n_available:
        return list(range(n_available))
    return [(i * n_available) // n_frames for i in range(n_frames)]


def eval_stream(
    source: EvalFrames, image_hw: tuple[int, int], *, history: bool = True
) -> Iterator[tuple[SensorFrame, BEVTarget, bool]]:
    """(frame, target, evaluated) in a fixed order: ``source.frames`` evaluated frames, each preceded
    by its history frames (``evaluated`` False) when ``history`` is set.

    Sim images are rendered at ``image_hw``. Raises ConfigError for an unknown data source,
    ScenarioError for a bad scenario and a NuScenesDataError (a FileFormatError) for a dataroot,
    version or split that cannot be read.
    """
    if source.frames <= 0:
        return
    if source.data == "sim":
        produced, episode, k = 0, None, 0
        for frame, target in sim_frames(source.sim_spec(image_hw)):
            ep = frame.meta.get("episode_seed")
            k = k + 1 if ep == episode else 0
            episode = ep
            if k < HISTORY_KEYFRAMES:
                if history:
                    yield frame, target, False
                continue
            yield frame, target, True
            produced += 1
            if produced >= source.frames:
                return
        return
    if source.data != "nuscenes":
        raise ConfigError(f"data source {source.data!r} is unknown; use one of {DATA_SOURCES}")
    if not source.dataroot:
        raise ConfigError("nuScenes frames need a dataroot (the folder holding the version folder)")
    ds = nuscenes_split(str(source.dataroot), source.version, source.split)
    last = -1
    for i in spread_indices(len(ds), source.frames):
        if history:
            scene = ds.items[i].scene_name
            for j in range(max(i - HISTORY_KEYFRAMES, last + 1), i):
                if ds.items[j].scene_name == scene:
                    yield (*ds[j], False)
        yield (*ds[i], True)
        last = i


def eval_frames(
    source: EvalFrames, image_hw: tuple[int, int]
) -> Iterator[tuple[SensorFrame, BEVTarget]]:
    """The evaluated (frame, target) pairs of ``source`` (:func:`eval_stream` without history)."""
    for frame, target, evaluated in eval_stream(source, image_hw, history=False):
        if evaluated:
            yield frame, target
