"""Deterministic streams of simulated (SensorFrame, BEVTarget) pairs for evaluation and training.

A stream runs the named scenarios one after another, each with its own episode seed, and keeps
one keyframe every ``stride`` simulation steps. The same arguments give the same frames in any
process, which is what lets a killed evaluation resume by regenerating its inputs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bevcontract import REF_CAMERA_INDEX, BEVTarget, SensorFrame
from bevcontract.errors import UsageError
from scenarios import Scenario, load_scenario
from scenarios.spec import validate_scenario
from sim.sensors.camera import Lighting, RigJitter
from sim.sensors.gt import rasterize_target
from sim.sensors.rig import SensorRig, SensorRigConfig
from sim.world.state import WorldState
from sim.world.sumo import SumoWorld

#: Episode seeds of evaluation streams start here; training streams must stay below it.
EVAL_SEED_OFFSET = 100_000
#: Conditions the renderer draws for training streams, with their shares (drawn per episode).
TRAIN_CONDITIONS: tuple[tuple[str, float], ...] = (("day", 0.7), ("rain", 0.15), ("night", 0.15))


@dataclass(frozen=True)
class SimStreamSpec:
    """What to simulate.

    Attributes:
        scenarios: scenario names (or YAML paths), visited round-robin, one episode each.
        frames: total keyframes to yield.
        seed: base seed; episode e uses seed + e.
        image_hw: rendered camera size (H, W).
        stride: simulation steps between kept keyframes.
        warmup_steps: steps simulated before the first keyframe of an episode (traffic fills in).
        frames_per_episode: keyframes taken from one episode before moving on.
        randomise: cheap domain randomisation for training: per-episode rig jitter and ground
            palette, per-frame lighting (brightness, sun direction), vehicle colours and +-10 %
            vehicle sizes.
        conditions: (condition, share) pairs; each episode draws its condition from its seed and
            the renderer draws that look (day, rain or night; see sim.sensors.camera).
        condition_cycle: evaluation streams: when set, episode e renders
            ``condition_cycle[(e // len(scenarios)) % len(condition_cycle)]`` instead of a draw,
            so every scenario is seen in every condition in turn (overrides ``conditions``).
    """

    scenarios: tuple[str, ...]
    frames: int
    seed: int
    image_hw: tuple[int, int] = (112, 224)
    stride: int = 5
    warmup_steps: int = 20
    frames_per_episode: int = 8
    randomise: bool = False
    conditions: tuple[tuple[str, float], ...] = (("day", 1.0),)
    condition_cycle: tuple[str, ...] = ()


def sim_frames(spec: SimStreamSpec) -> Iterator[tuple[SensorFrame, BEVTarget]]:
    """Yield ``spec.frames`` (frame, target) pairs; frame ids are stable across runs."""
    if spec.frames <= 0:
        return
    h, w = spec.image_hw
    rig = SensorRig(
        SensorRigConfig(
            width=w,
            height=h,
            jitter=RigJitter() if spec.randomise else None,
            randomise_appearance=spec.randomise,
        )
    )
    produced = 0
    episode = 0
    empty_in_a_row = 0
    while produced < spec.frames:
        name = spec.scenarios[episode % len(spec.scenarios)]
        ep_seed = spec.seed + episode
        rig.new_episode(ep_seed)
        if spec.condition_cycle:
            condition = spec.condition_cycle[(episode // len(spec.scenarios)) % len(spec.condition_cycle)]
        else:
            condition = episode_condition(spec.conditions, ep_seed)
        world = SumoWorld(load_scenario(name))
        try:
            state = world.reset(seed=ep_seed)
            for _ in range(spec.warmup_steps):
                if world.done:
                    break
                state = world.step()
            taken = 0
            while taken < spec.frames_per_episode and produced < spec.frames and not world.done:
                frame_id = f"sim:{world.scenario.name}:seed{ep_seed}:t{state.time_s:.2f}"
                rng = np.random.default_rng([ep_seed, taken])
                lighting = None
                if spec.randomise:
                    state = randomise_vehicles(state, rng)
                    lo = 0.6 if condition == "day" else 0.8  # rain and night are dark already
                    lighting = Lighting(
                        brightness=float(rng.uniform(lo, 1.2)),
                        sun_azimuth_rad=float(rng.uniform(-np.pi, np.pi)),
                        sun_elevation_rad=float(rng.uniform(0.2, 1.2)),
                    )
                frame = rig.render(
                    state,
                    frame_id,
                    rng,
                    lighting=lighting,
                    meta={
                        "scene": f"{world.scenario.name}-{ep_seed}",
                        "scenario": world.scenario.name,
                        "episode_seed": ep_seed,
                    },
                    condition=condition,
                )
                target = rasterize_target(state, frame.ego_T_cam[REF_CAMERA_INDEX])
                yield frame, target
                produced += 1
                taken += 1
                for _ in range(spec.stride):
                    if world.done:
                        break
                    state = world.step()
        finally:
            world.close()
        episode += 1
        empty_in_a_row = 0 if taken else empty_in_a_row + 1
        if empty_in_a_row >= 3 * len(spec.scenarios):
            raise RuntimeError(
                f"scenarios {spec.scenarios} end before {spec.warmup_steps} warm-up steps; "
                "lower warmup_steps or lengthen the scenarios"
            )


#: File endings of a SUMO network that ``--net`` accepts.
NET_SUFFIXES = (".net.xml", ".net.xml.gz")


def checked_scenario(text: str) -> Scenario:
    """A scenario name, YAML path or ``.net.xml`` path, loaded and validated (network built and
    read, routes checked), so a bad one fails before a CLI writes anything."""
    scn = load_scenario(text)
    if text.endswith(NET_SUFFIXES):  # load_scenario wraps a bare network without reading it
        validate_scenario(scn)
    return scn


def net_scenario(path: str | Path, option: str = "--net") -> Scenario:
    """Random traffic and a random ego route on any SUMO network (``--net FILE.net.xml``), checked."""
    text = str(Path(path).expanduser())
    if not text.endswith(NET_SUFFIXES):
        raise UsageError(f"{option} {str(path)!r}: expected a SUMO network file ending in .net.xml or .net.xml.gz")
    return checked_scenario(text)


def episode_condition(conditions: tuple[tuple[str, float], ...], ep_seed: int) -> str:
    """The condition of episode ``ep_seed``: a draw from ``conditions`` (name, share) by the seed."""
    if len(conditions) == 1:
        return conditions[0][0]
    names = [c for c, _ in conditions]
    p = np.asarray([w for _, w in conditions], dtype=np.float64)
    if (p < 0).any() or p.sum() <= 0:
        raise ValueError(f"condition shares must be >= 0 and not all 0, got {conditions}")
    return names[int(np.random.default_rng([ep_seed, 0xC0]).choice(len(names), p=p / p.sum()))]


def randomise_vehicles(state: WorldState, rng: np.random.Generator) -> WorldState:
    """Random body colours and +-10 % sizes for every vehicle (a new WorldState)."""
    boxes = []
    for v in state.vehicles:
        k = float(rng.uniform(0.9, 1.1))
        colour = tuple(int(c) for c in rng.integers(20, 235, 3))
        boxes.append(dataclasses.replace(v, length_m=v.length_m * k, width_m=v.width_m * k, colour_rgb=colour))
    return dataclasses.replace(state, vehicles=tuple(boxes))
