"""Perception in the loop: WorldState / SensorFrame -> BEV probabilities (8, 200, 200) float32.

Three providers behind one interface (:class:`PerceptionProvider`), all in the contract grid
(OUTPUT_CHANNELS order, reference-camera frame):

* ``oracle``: the GT BEV (the rasterised target as 0/1 probabilities);
* ``surrogate``: a perception error model on the GT BEV, fitted to the paper's IoU figures
  (:mod:`sim.closedloop.surrogate`); no sensors rendered;
* ``network``: any BEV model of the model protocol (:mod:`bevcontract.model`: a BEVCar
  preset or a plug-in) on rendered sensor frames, as :class:`ModelProvider`. Loading a model may
  need torch, so the job loads it (``bevcar.models.registry.load``) and passes the instance.

Providers never corrupt: a corruption is a transform of the frame stream
(:class:`corruptions.stream.CorruptionStream`) that the environment applies to every rendered frame
before perception, the same way the open-loop sweep does.

``FunctionProvider`` wraps any ``fn(world, target, frame) -> probs`` (tests inject empty or
ghost BEVs this way).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from bevcontract import CONDITIONS, BEVTarget, SensorFrame
from bevcontract.errors import UsageError
from bevcontract.model import ModelError, ModelNeeds
from sim.closedloop.surrogate import SurrogatePEM, load_params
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
        image_hw: the camera size (H, W) the provider was built for, or None; the env renders
            at it unless told otherwise, so a network never sees images resized from another size.
    """

    name = "base"
    needs_sensors = False
    image_hw: tuple[int, int] | None = None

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


class ProtocolModel(Protocol):
    """What :class:`ModelProvider` needs: a loaded model whose ``predict`` returns all eight
    channels, NaN where not predicted (``bevcar.models.registry.CheckedModel``)."""

    name: str
    channels: tuple[str, ...]
    needs: ModelNeeds

    def predict(self, frames: Sequence[SensorFrame]) -> NDArray[np.float32]: ...

    def reset(self, seed: int) -> None: ...


class ModelProvider(PerceptionProvider):
    """A BEV model (a preset or any plug-in) on the rendered, already corrupted (if any) frames.

    ``label`` names the model in episode records (default: the model's name). Channels the
    model does not predict stay NaN: the planner never fires on them and the per-frame IoU
    skips them.
    """

    name = "network"

    def __init__(self, model: ProtocolModel, condition: str = "day", label: str | None = None) -> None:
        super().__init__(condition)
        self.net = model
        self.model = label or model.name
        self.needs_sensors = bool(model.needs.cameras or model.needs.radar)
        hw = model.needs.image_hw
        self.image_hw = (int(hw[0]), int(hw[1])) if hw is not None else None

    def reset(self, seed: int) -> None:
        self.net.reset(seed)

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        if frame is None:
            raise ModelError(f"model {self.model!r} needs rendered sensor frames; the environment gave none")
        return np.ascontiguousarray(self.net.predict([frame])[0], dtype=np.float32)


class SurrogateProvider(PerceptionProvider):
    """The fitted perception error model (see :mod:`sim.closedloop.surrogate`)."""

    name = "surrogate"

    def __init__(
        self, condition: str = "day", profile: str = "bevcar", params: dict[str, Any] | None = None, profiles: str | None = None
    ) -> None:
        super().__init__(condition)
        # one resolver for every profile name (paper:*, measured:*, aliases; ``profiles``: a user file)
        p = params if params is not None else load_params(profile, condition, profiles)
        self.pem = SurrogatePEM(p)
        self.model = f"surrogate:{profile}:{condition}"
        self._seed = 0

    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self.pem.reset(np.random.default_rng([self._seed, 0x5A77]))

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        return self.pem.apply(target)


def make_provider(spec: Any = "oracle", **kwargs: Any) -> PerceptionProvider:
    """A provider by name (``oracle``, ``surrogate``), an instance, or a callable.

    ``"network"`` is refused by name: load the model in the job and pass
    ``ModelProvider(bevcar.models.registry.load(spec))`` (loading may need torch, which ``sim``
    does not import).
    """
    if isinstance(spec, PerceptionProvider):
        return spec
    if callable(spec):
        return FunctionProvider(spec, **kwargs)
    if spec == "oracle":
        return OracleProvider(**{k: v for k, v in kwargs.items() if k == "condition"})
    if spec == "surrogate":
        allowed = {"condition", "profile", "params", "profiles"}
        return SurrogateProvider(**{k: v for k, v in kwargs.items() if k in allowed})
    if spec == "network":
        raise UsageError(
            "perception='network' needs a loaded model: pass "
            "perception=ModelProvider(bevcar.models.registry.load(spec)) (sim.closedloop.perception)"
        )
    raise UsageError(f"unknown perception {spec!r}; use one of {PERCEPTION_MODES}")
