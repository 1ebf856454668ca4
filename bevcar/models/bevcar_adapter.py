"""The BEVCar presets behind the model protocol: the one inference path of every job.

Why reuse lives here: a robustness run scores each frame clean and under every corruption. A
radar-only corruption leaves the images and calibration untouched, so the image encoder's output
(and, for a camera-only model, the whole output) is the clean frame's. The adapter recognises
that from its inputs (the same ``images`` array object and equal calibration as the previous
call) and reuses the encoding; no job needs to know the network's stages. Frames are values
(the contract's rule: corruptions return new arrays, never edit in place), so the same array
object means the same pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from bevcontract import OUTPUT_CHANNELS, SensorFrame
from bevcontract.model import ModelNeeds
from bevcar.data.pipeline import collate
from bevcar.models.cache import ArrayKeyedCache
from bevcar.network.model import BEVCar, ImageFeatures
from bevcar.predictor import batch_to_tensors
from bevcar.provenance import load_with_provenance


class BEVCarModel:
    """A loaded BEVCar preset as a :class:`bevcontract.model.BEVModel`.

    ``stats`` counts forwards, image encodings and outputs reused whole (camera-only models under
    radar-only corruptions), for the run's ``speed.json``.
    """

    channels: tuple[str, ...] = OUTPUT_CHANNELS

    def __init__(self, net: BEVCar, record: dict[str, Any], device: str = "cpu") -> None:
        self.net = net.eval()
        self.name = net.config.name
        self.device = device
        self._record = {k: v for k, v in record.items() if k != "line"}
        self.weights_line = str(record.get("line", ""))
        hw = (int(net.config.image_hw[0]), int(net.config.image_hw[1]))
        self.needs = ModelNeeds(cameras=True, radar=bool(net.config.use_radar), image_hw=hw, device=device)
        self.stats = {"forwards": 0, "image_encodes": 0, "reused_outputs": 0}
        # The image encoding (and a camera-only model's output) of recent images (see the module docstring).
        self._cache: ArrayKeyedCache[_Entry] = ArrayKeyedCache(CACHE_ENTRIES)

    def provenance(self) -> dict[str, Any]:
        return dict(self._record)

    def predict(self, frames: Sequence[SensorFrame]) -> NDArray[np.float32]:
        """Sigmoid probabilities (B, 8, Z, X) in OUTPUT_CHANNELS order."""
        frames = list(frames)
        cfg = self.net.config
        if len(frames) != 1:  # batches: one plain forward, no reuse
            batch = collate(frames, cfg.image_hw, self.net.grid, radar=cfg.use_radar)
            rgb, pix, cam0, radar = batch_to_tensors(batch, self.device)
            with torch.inference_mode():
                logits = self.net(rgb, pix, cam0, radar)
            self.stats["forwards"] += 1
            self.stats["image_encodes"] += 1
            return torch.sigmoid(logits).cpu().numpy()
        frame = frames[0]
        calib = _calibration(frame)
        entry = self._cache.get(frame.images, calib)
        if entry is not None and entry.probs is not None:  # camera-only: the output depends on images only
            self.stats["reused_outputs"] += 1
            return entry.probs.copy()
        batch = collate([frame], cfg.image_hw, self.net.grid, radar=cfg.use_radar)
        rgb, pix, cam0, radar = batch_to_tensors(batch, self.device)
        with torch.inference_mode():
            self.net.check_inputs(rgb, pix, cam0, radar)
            if entry is None:
                entry = _Entry(self.net.encode_images(rgb))
                self._cache.put(frame.images, calib, entry)
                self.stats["image_encodes"] += 1
            logits = self.net.forward_from_features(entry.feats, pix, cam0, radar)
        self.stats["forwards"] += 1
        probs = torch.sigmoid(logits).cpu().numpy()
        if not cfg.use_radar:
            entry.probs = probs.copy()
        return probs


#: Image encodings kept per model: a frame's clean images plus its camera-corrupted variants.
CACHE_ENTRIES = 8


@dataclass
class _Entry:
    feats: ImageFeatures
    probs: NDArray[np.float32] | None = None


def _calibration(frame: SensorFrame) -> bytes:
    return frame.pix_T_cam.tobytes() + frame.ego_T_cam.tobytes() + bytes(str(frame.image_hw), "ascii")


def build_preset(
    preset: str, checkpoint: str | Path | None = None, device: str = "cpu", seed: int = 0
) -> BEVCarModel:
    """A preset with ``checkpoint``, else its shipped weights, else seeded random weights."""
    net, record = load_with_provenance(preset, checkpoint, device, seed=seed)
    return BEVCarModel(net, record, device)
