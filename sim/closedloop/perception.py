"""Perception in the loop: WorldState / SensorFrame -> BEV probabilities (8, 200, 200) float32.

Three providers behind one interface (:class:`PerceptionProvider`), all in the contract grid
(OUTPUT_CHANNELS order, reference-camera frame):

* ``oracle``: the GT BEV (the rasterised target as 0/1 probabilities);
* ``surrogate``: a perception error model on the GT BEV, fitted to the paper's IoU figures
  (:mod:`sim.closedloop.surrogate`); no sensors rendered;
* ``network``: a BEVCar model (any preset and checkpoint) on rendered sensor frames, with an
  optional corruption from :mod:`corruptions` applied first. torch and bevcar are imported lazily
  in its constructor, so ``sim`` stays torch-free at import.

``FunctionProvider`` wraps any ``fn(world, target, frame) -> probs`` (tests inject empty or
ghost BEVs this way).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bevcar.contract import CONDITIONS, BEVTarget, SensorFrame
from sim.world.state import WorldState

PERCEPTION_MODES: tuple[str, ...] = ("oracle", "surrogate", "network")


class PerceptionProvider:
    """Base class: ``perceive`` returns new (8, Z, X) float32 probabilities every call.

    Attributes:
        name: "oracle", "surrogate", "network" or a custom name.
        needs_sensors: whether ``perceive`` needs a rendered SensorFrame (the env skips camera
            and radar rendering otherwise).
        condition: scene condition the sensors should render ("day", "rain", "night").
        model: a short model description for records.
    """

    name = "base"
    needs_sensors = False

    def __init__(self, condition: str = "day") -> None:
        if condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
        self.condition = condition
        self.model = ""

    def reset(self, seed: int) -> None:
        """New episode with seed ``seed`` (providers with randomness reseed from it)."""

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        raise NotImplementedError


class OracleProvider(PerceptionProvider):
    """The GT BEV as probabilities (what a perfect perception stack would output)."""

    name = "oracle"

    def __init__(self, condition: str = "day") -> None:
        super().__init__(condition)
        self.model = "gt"

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        return target.stack().astype(np.float32)


class FunctionProvider(PerceptionProvider):
    """Any callable ``fn(world, target, frame) -> (8, Z, X)`` as a provider (tests, ablations)."""

    def __init__(self, fn: Callable[[WorldState, BEVTarget, SensorFrame | None], NDArray[np.floating]], name: str = "custom", condition: str = "day") -> None:
        super().__init__(condition)
        self.fn = fn
        self.name = name
        self.model = name

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        return np.array(self.fn(world, target, frame), dtype=np.float32, copy=True)


class SurrogateProvider(PerceptionProvider):
    """The fitted perception error model (see :mod:`sim.closedloop.surrogate`)."""

    name = "surrogate"

    def __init__(self, condition: str = "day", profile: str = "bevcar", params: dict[str, Any] | None = None) -> None:
        super().__init__(condition)
        from sim.closedloop.surrogate import SurrogatePEM, load_params

        p = params if params is not None else load_params(profile, condition)
        self.pem = SurrogatePEM(p)
        self.model = f"surrogate:{profile}:{condition}"
        self._seed = 0
        self._t = 0

    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self.pem.reset(np.random.default_rng([self._seed, 0x5A77]))

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        return self.pem.apply(target)


class NetworkProvider(PerceptionProvider):
    """A BEVCar network on rendered frames (optionally corrupted first).

    ``config`` is a preset name (``tiny`` is the CPU config); ``checkpoint`` a file path, or None
    for the shipped weights of the preset if any, else seeded random weights (flagged in
    ``model``).
    """

    name = "network"
    needs_sensors = True

    def __init__(
        self,
        config: str = "tiny",
        checkpoint: str | None = None,
        corruption: str | None = None,
        severity: int = 3,
        condition: str = "day",
        seed: int = 0,
        device: str = "cpu",
    ) -> None:
        super().__init__(condition)
        from pathlib import Path

        import torch

        from bevcar.network.checkpoint import load_model, shipped_weights

        self._torch = torch
        path = Path(checkpoint) if checkpoint else shipped_weights(config)
        self.net, _ = load_model(config, path, device, seed=seed)
        self.model = f"{config}:{path.name if path else f'untrained-seed{seed}'}"
        self.device = device
        self.corruption = corruption if corruption not in (None, "", "none", "clean") else None
        self.severity = int(severity)
        if self.corruption is not None:
            from corruptions import get_corruption

            get_corruption(self.corruption)  # fail early on unknown names
        self._history: list[SensorFrame] = []
        self._seed = 0

    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self._history = []

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        from bevcar.predictor import predict

        if frame is None:
            raise ValueError("the network provider needs a rendered SensorFrame")
        if self.corruption is not None:
            from corruptions import apply

            seed = zlib.crc32(f"{self._seed}:{frame.frame_id}".encode())
            corrupted = apply(frame, self.corruption, self.severity, seed=seed, history=tuple(self._history))
            self._history = (self._history + [frame])[-4:]
            frame = corrupted
        with self._torch.inference_mode():
            return np.ascontiguousarray(predict(self.net, [frame], self.device)[0], dtype=np.float32)


def make_provider(spec: Any = "oracle", **kwargs: Any) -> PerceptionProvider:
    """A provider by name (``oracle``, ``surrogate``, ``network``), an instance, or a callable."""
    if isinstance(spec, PerceptionProvider):
        return spec
    if callable(spec):
        return FunctionProvider(spec, **kwargs)
    if spec == "oracle":
        return OracleProvider(**{k: v for k, v in kwargs.items() if k == "condition"})
    if spec == "surrogate":
        allowed = {"condition", "profile", "params"}
        return SurrogateProvider(**{k: v for k, v in kwargs.items() if k in allowed})
    if spec == "network":
        return NetworkProvider(**kwargs)
    raise ValueError(f"unknown perception {spec!r}; use one of {PERCEPTION_MODES}")
