"""Checkpoint loading and saving.

* Released BEVCar checkpoints: ``torch.save`` dicts with the weights under ``model_state_dict``
  and no ``module.`` prefix. The official loader uses ``strict=False`` and silently ignores
  mismatches; here every missing, unexpected or mis-shaped key is an error that lists them and
  names the preset the file does fit, if any.
* The project's own checkpoints (format ``bevcar-testbed/1``) also carry the config and metadata,
  so they load without naming a config.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from bevcontract.errors import CheckpointError

from bevcar.network.config import PRESETS, BEVCarConfig, get_config
from bevcar.network.model import BEVCar

FORMAT = "bevcar-testbed/1"
#: Keys the official state dict holds twice (one module under two names).
ALIASED_KEYS = (
    ("shared_decoder.upsample_conv_layer.0.weight", "shared_decoder.first_conv_block.0.0.weight"),
    ("shared_decoder.upsample_skip_layer.0.weight", "shared_decoder.skip_conv1_1.0.weight"),
)


#: Weights shipped inside the package, trained on simulated data (see bevcar/weights/MODEL_CARD.md).
SHIPPED_WEIGHTS = {"tiny": "weights/tiny.pt", "tiny-camera-only": "weights/tiny-camera-only.pt"}


@lru_cache(maxsize=None)
def expected_shapes(config: BEVCarConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the state dict of ``config`` (built on the meta device: no memory)."""
    with torch.device("meta"):
        model = BEVCar(config)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def diff_state_dict(
    state_dict: dict[str, torch.Tensor], config: BEVCarConfig
) -> tuple[list[str], list[str], list[str]]:
    """(missing, unexpected, mis-shaped 'key: file shape vs model shape') against ``config``."""
    want = expected_shapes(config)
    missing = sorted(set(want) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(want))
    bad = sorted(
        f"{k}: file {tuple(state_dict[k].shape)} vs model {want[k]}"
        for k in set(want) & set(state_dict)
        if tuple(state_dict[k].shape) != want[k]
    )
    return missing, unexpected, bad


def fitting_presets(state_dict: dict[str, torch.Tensor]) -> list[str]:
    """Names of the presets whose state dict matches the file exactly."""
    return [name for name, cfg in PRESETS.items() if not any(diff_state_dict(state_dict, cfg))]


def load_state_dict_strict(model: BEVCar, state_dict: dict[str, torch.Tensor]) -> None:
    """Load with every key checked; aliased keys must hold the same tensor."""
    missing, unexpected, bad = diff_state_dict(state_dict, model.config)
    if missing or unexpected or bad:
        fits = fitting_presets(state_dict)
        hint = f"the file fits config {fits[0]!r}" if fits else "the file fits none of the presets " + str(sorted(PRESETS))
        raise CheckpointError(
            f"checkpoint does not match config {model.config.name!r}: {len(missing)} missing "
            f"{missing[:8]}, {len(unexpected)} unexpected {unexpected[:8]}, {len(bad)} mis-shaped "
            f"{bad[:4]}; {hint}"
        )
    for a, b in ALIASED_KEYS:
        if a in state_dict and not torch.equal(state_dict[a], state_dict[b]):
            raise CheckpointError(f"aliased keys {a} and {b} must hold the same tensor, but differ")
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()}, strict=True)


def _read(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"checkpoint file {str(p)!r} does not exist")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt / foreign files
        raise CheckpointError(f"cannot read {str(p)!r} as a PyTorch checkpoint: {err}") from err
    if not isinstance(obj, dict):
        raise CheckpointError(f"{str(p)!r} holds a {type(obj).__name__}, not a checkpoint dict")
    return obj


def load_checkpoint(
    path: str | Path, config: str | BEVCarConfig | None = None, device: str | torch.device = "cpu"
) -> tuple[BEVCar, dict[str, Any]]:
    """Build the model and load a checkpoint; returns (model in eval mode, metadata).

    Args:
        path: a released BEVCar ``model-*.pth`` or a checkpoint saved by :func:`save_checkpoint`.
        config: preset name or config; required for released files unless exactly one preset fits,
            checked for the project's own files, whose saved config is used: it may differ from
            ``config`` in the camera input size alone (``bevcar.train --image-hw``), since no
            weight depends on it, and the model then runs at the size it was trained at.
    """
    obj = _read(path)
    if obj.get("format") == FORMAT:
        cfg = BEVCarConfig.from_dict(obj["config"])
        if config is not None:
            want = get_config(config) if isinstance(config, str) else config
            if dataclasses.replace(want, image_hw=cfg.image_hw) != cfg:
                differ = [f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(want, f.name)]
                raise CheckpointError(
                    f"{path} was saved for config {cfg.name!r}, not {want.name!r} (they differ in "
                    f"{', '.join(differ)}); use it with the {cfg.name!r} preset"
                )
        meta = dict(obj.get("meta", {}))
    elif "model_state_dict" in obj:
        sd = obj["model_state_dict"]
        if config is None:
            fits = fitting_presets(sd)
            if len(fits) != 1:
                raise CheckpointError(
                    f"{path}: cannot tell the config from the keys (fits {fits or 'none'}); pass --model"
                )
            config = fits[0]
        cfg = get_config(config) if isinstance(config, str) else config
        meta = {"source": "released BEVCar checkpoint", "path": str(path)}
    else:
        raise CheckpointError(
            f"{path}: no 'model_state_dict' in the file (keys {sorted(obj)[:6]}); not a BEVCar checkpoint"
        )
    model = BEVCar(cfg)
    load_state_dict_strict(model, obj["model_state_dict"])
    model.to(device).eval()
    meta["step"] = obj.get("step")
    return model, meta


def load_dinov2_backbone(model: BEVCar, path: str | Path) -> None:
    """Initialise the ViT of a DINOv2 config from the released ``dinov2_vitb14_pretrain.pth``.

    This is how the official training starts (the BEVCar checkpoints already contain these
    weights); ``mask_token`` is dropped, every other key must match the ViT-B/14.
    """
    if model.config.image_encoder != "dinov2_vitb14":
        raise CheckpointError(f"config {model.config.name!r} has no DINOv2 backbone")
    obj = _read(path)
    try:
        model.encoder.load_dinov2_weights(obj)  # type: ignore[operator]
    except ValueError as err:
        raise CheckpointError(f"{path}: {err}") from err


def save_checkpoint(
    path: str | Path,
    model: BEVCar,
    meta: dict[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    step: int | None = None,
    half: bool = False,
    extra: dict[str, Any] | None = None,
) -> None:
    """Save weights with their config and metadata (optionally optimizer/scheduler for resume).

    ``half`` stores floating weights as float16 to keep shipped files small; they are cast back to
    float32 on load. ``extra`` adds top-level entries (tensors or plain values), e.g. RNG states.
    """
    sd = model.state_dict()
    if half:
        sd = {k: v.half() if v.is_floating_point() else v for k, v in sd.items()}
    obj: dict[str, Any] = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "meta": meta or {},
        "model_state_dict": sd,
        "step": step,
    }
    if optimizer is not None:
        obj["optimizer_state_dict"] = optimizer.state_dict()
    if scheduler is not None:
        obj["scheduler_state_dict"] = scheduler.state_dict()
    obj.update(extra or {})
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(str(path) + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)  # atomic: a killed save never leaves a truncated checkpoint


def shipped_weights(config: str) -> Path | None:
    """The packaged checkpoint of preset ``config``, or None if the package ships none."""
    rel = SHIPPED_WEIGHTS.get(config)
    if rel is None:
        return None
    cand = resources.files("bevcar").joinpath(rel)
    return Path(str(cand)) if cand.is_file() else None


def load_model(
    config: str, checkpoint: str | Path | None = None, device: str | torch.device = "cpu", seed: int = 0
) -> tuple[BEVCar, str]:
    """The model every entry point evaluates, and one line saying what its weights are.

    ``checkpoint`` wins; else the shipped weights of the preset; else seeded random weights,
    which the returned line flags as UNTRAINED so no table is mistaken for a result.
    """
    path = Path(checkpoint) if checkpoint else shipped_weights(config)
    if path is None:
        torch.manual_seed(seed)
        model = BEVCar(get_config(config)).to(device).eval()
        return model, f"{config}: UNTRAINED random weights (seed {seed}); numbers are not meaningful"
    model, meta = load_checkpoint(path, config, device)
    return model, f"{config}: weights {path.name} ({meta.get('note', meta.get('source', 'project checkpoint'))})"
