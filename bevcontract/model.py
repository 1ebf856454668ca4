"""The model protocol: what any BEV model gives the testbed, and what the testbed gives it.

Why a protocol and not a base class: a researcher's model should conform by having the right
attributes, without importing anything of the testbed (``typing.Protocol``, checked at run time
by :func:`check_model`). The BEVCar presets implement it too (``bevcar.models.bevcar_adapter``),
so every job has one inference path.

A model declares

* ``name``: a short label for records and tables (``[A-Za-z0-9_.+-]``, no ``:`` or ``/``);
* ``channels``: the subset of :data:`OUTPUT_CHANNELS` it predicts, in the order it returns them.
  The others are "not predicted": every table shows them as n/a, never as 0;
* ``needs``: a :class:`ModelNeeds` (cameras, radar, camera image size, history, device);

and implements ``predict(frames) -> probs``: ``frames`` is a list of B :class:`SensorFrame` (already
corrupted, if the run corrupts), ``probs`` a float32 array (B, len(channels), Z, X) of
probabilities in [0, 1] in the contract grid (:data:`DEFAULT_GRID`: 200 x 200 cells of 0.5 m,
rows forward, columns right, in the reference-camera frame; docs/data-contract.md). Optional:
``provenance() -> dict`` (JSON-able: weights file, sha256, training notes) and ``reset(seed)``.

The testbed checks the first output of every model against this contract
(:func:`check_output`) and expands it to all eight channels with NaN where a channel is not
predicted (:func:`expand_channels`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from bevcontract import DEFAULT_GRID, OUTPUT_CHANNELS, BEVGrid, SensorFrame
from bevcontract.errors import ConfigError

#: Version of the model protocol (the worker message format carries it too).
PROTOCOL_VERSION = 1
#: What a model name may hold: it becomes part of record keys, profile names and file names.
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.+-]{1,64}$")
#: The channels the closed-loop planner reads (it cannot drive without them).
PLANNER_CHANNELS: tuple[str, ...] = ("drivable_area", "vehicle")


class ModelError(ConfigError):
    """A model that does not keep the protocol (declaration or output); names the fix."""


@dataclass(frozen=True)
class ModelNeeds:
    """What a model needs from the frames it is given.

    Attributes:
        cameras: reads ``frame.images`` (False: the renderer may skip the cameras).
        radar: reads ``frame.radar``.
        image_hw: camera size (H, W) the model was built for; frames are rendered (simulator) or
            resized (nuScenes) to it. None: any size.
        history: previous keyframes the model reads (0: single-frame). Frames carry no history
            themselves; a model with history > 0 keeps its own, reset by ``reset(seed)``.
        device: where it runs ("cpu", "cuda", ...), for the run's records.
    """

    cameras: bool = True
    radar: bool = True
    image_hw: tuple[int, int] | None = None
    history: int = 0
    device: str = "cpu"

    def to_json(self) -> dict[str, Any]:
        return {
            "cameras": self.cameras, "radar": self.radar,
            "image_hw": list(self.image_hw) if self.image_hw else None,
            "history": self.history, "device": self.device,
        }  # fmt: skip


@runtime_checkable
class BEVModel(Protocol):
    """Any BEV segmentation model (see the module docstring for the contract)."""

    name: str
    channels: tuple[str, ...]
    needs: ModelNeeds

    def predict(self, frames: Sequence[SensorFrame]) -> NDArray[np.float32]: ...


def check_model(model: Any, where: str) -> BEVModel:
    """``model`` if it declares the protocol correctly, else a :class:`ModelError` naming ``where``
    (the factory) and the attribute at fault."""
    missing = [a for a in ("name", "channels", "needs", "predict") if not hasattr(model, a)]
    if missing:
        raise ModelError(
            f"{where} returned {type(model).__name__}, which lacks {missing}; a model needs name, "
            "channels, needs and predict(frames) (docs/evaluate-your-model.md)"
        )
    if not callable(model.predict):
        raise ModelError(f"{where}: predict must be a method predict(frames) -> probabilities")
    if not isinstance(model.name, str) or not NAME_PATTERN.match(model.name):
        raise ModelError(
            f"{where}: name {model.name!r} must be 1-64 characters of letters, digits and _.+- "
            "(it becomes part of record keys and file names)"
        )
    chans = model.channels
    if isinstance(chans, str) or not isinstance(chans, Sequence) or not chans:
        raise ModelError(f"{where}: channels must be a non-empty tuple of names from {list(OUTPUT_CHANNELS)}")
    unknown = [c for c in chans if c not in OUTPUT_CHANNELS]
    if unknown:
        raise ModelError(f"{where}: channels {unknown} do not exist; choose from {list(OUTPUT_CHANNELS)}")
    dupes = sorted({c for c in chans if list(chans).count(c) > 1})
    if dupes:
        raise ModelError(f"{where}: channels {dupes} are declared twice")
    needs = model.needs
    if not isinstance(needs, ModelNeeds):
        raise ModelError(f"{where}: needs must be a bevcontract.model.ModelNeeds, got {type(needs).__name__}")
    if needs.image_hw is not None and (
        len(needs.image_hw) != 2 or any(not isinstance(v, int) or v <= 0 for v in needs.image_hw)
    ):
        raise ModelError(f"{where}: needs.image_hw must be None or two positive ints (H, W), got {needs.image_hw!r}")
    if not isinstance(needs.history, int) or needs.history < 0:
        raise ModelError(f"{where}: needs.history must be an int >= 0, got {needs.history!r}")
    return model  # type: ignore[no-any-return]


def check_output(
    probs: Any, n_frames: int, channels: Sequence[str], name: str, grid: BEVGrid = DEFAULT_GRID
) -> NDArray[np.float32]:
    """``probs`` as float32 if it keeps the output contract, else a :class:`ModelError` that says
    what was returned and what was expected."""
    expected = (n_frames, len(channels), grid.Z, grid.X)
    what = f"model {name!r} predict() returned"
    if not isinstance(probs, np.ndarray):
        raise ModelError(
            f"{what} {type(probs).__name__}; return a numpy float32 array {expected} "
            f"(frames, channels {list(channels)}, Z, X); call .cpu().numpy() on a tensor"
        )
    if probs.shape != expected:
        raise ModelError(
            f"{what} shape {probs.shape}; expected {expected}: (frames, the {len(channels)} declared "
            f"channels, {grid.Z} rows forward, {grid.X} columns right) in the contract grid"
        )
    if not np.issubdtype(probs.dtype, np.floating):
        raise ModelError(f"{what} dtype {probs.dtype}; expected float32 probabilities in [0, 1]")
    if not np.all(np.isfinite(probs)):
        bad = sorted({channels[c] for c in np.nonzero(~np.isfinite(probs))[1]})
        raise ModelError(f"{what} NaN or inf in channels {bad}; return finite probabilities in [0, 1]")
    lo, hi = float(probs.min()), float(probs.max())
    if lo < 0.0 or hi > 1.0:
        raise ModelError(
            f"{what} values in [{lo:.3g}, {hi:.3g}]; expected probabilities in [0, 1] "
            "(apply a sigmoid to logits)"
        )
    return probs.astype(np.float32, copy=False)


def expand_channels(probs: NDArray[np.float32], channels: Sequence[str]) -> NDArray[np.float32]:
    """(B, C, Z, X) in the declared order -> (B, 8, Z, X) in OUTPUT_CHANNELS order, NaN where a
    channel is not predicted (so no metric can mistake it for a prediction of "nothing")."""
    if tuple(channels) == OUTPUT_CHANNELS:
        return probs
    out = np.full((probs.shape[0], len(OUTPUT_CHANNELS), *probs.shape[2:]), np.nan, np.float32)
    for i, c in enumerate(channels):
        out[:, OUTPUT_CHANNELS.index(c)] = probs[:, i]
    return out


def predicted_mask(channels: Sequence[str]) -> list[bool]:
    """Per OUTPUT_CHANNELS entry, whether ``channels`` predicts it."""
    return [c in channels for c in OUTPUT_CHANNELS]
