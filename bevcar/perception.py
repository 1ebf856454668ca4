"""The BEVCar network as a closed-loop perception provider (torch; built by the jobs, not by sim).

Why here and not in :mod:`sim.closedloop.perception`: ``sim`` stays torch-free and imports nothing
of ``bevcar`` but the data contract. The job that assembles an episode (:mod:`bevcar.suite`)
builds a :class:`NetworkProvider` and passes the instance to the environment. The provider does
no corruption: the environment passes every rendered frame through the episode's
:class:`corruptions.stream.CorruptionStream` first, the same stream type the open-loop sweep uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from bevcar.contract import BEVTarget, SensorFrame
from bevcar.network.checkpoint import load_model, shipped_weights
from bevcar.predictor import predict
from sim.closedloop.perception import PerceptionProvider
from sim.world.state import WorldState


class NetworkProvider(PerceptionProvider):
    """A BEVCar network on the (already corrupted, if any) rendered frames.

    ``config`` is a preset name (``tiny`` is the CPU config); ``checkpoint`` a file path, or None
    for the shipped weights of the preset if any, else seeded random weights (flagged in
    ``model``).
    """

    name = "network"
    needs_sensors = True

    def __init__(
        self,
        config: str = "tiny",
        checkpoint: str | Path | None = None,
        condition: str = "day",
        seed: int = 0,
        device: str = "cpu",
    ) -> None:
        super().__init__(condition)
        path = Path(checkpoint) if checkpoint else shipped_weights(config)
        self.net, self.weights_line = load_model(config, path, device, seed=seed)
        self.model = f"{config}:{path.name if path else f'untrained-seed{seed}'}"
        self.image_hw = (int(self.net.config.image_hw[0]), int(self.net.config.image_hw[1]))
        self.device = device

    def perceive(self, world: WorldState, target: BEVTarget, frame: SensorFrame | None) -> NDArray[np.float32]:
        if frame is None:
            raise ValueError("the network provider needs a rendered SensorFrame")
        with torch.inference_mode():
            return np.ascontiguousarray(predict(self.net, [frame], self.device)[0], dtype=np.float32)
