"""Which weights made a result: file, sha256, preset and training provenance (or UNTRAINED).

Why: a table is only a result if it says which model produced it, and a report that re-runs a
model (the qualitative panels) must re-run *that* model. The robustness job writes
:func:`provenance` of every evaluated model into ``run.json`` and ``summary.json`` and each table
caption; ``bevcar.models.registry.same_model`` is how a reader checks that the model it would load
now is the one the run used.
"""

from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from bevcontract.errors import CheckpointError
from bevcar.network.checkpoint import load_checkpoint, load_model, shipped_weights
from bevcar.network.model import BEVCar

#: Training-metadata keys copied from a checkpoint into the provenance (when present).
TRAINING_KEYS = ("note", "step", "samples_consumed", "final_loss", "train_seconds", "source")
#: Training arguments worth naming (the full set stays in the checkpoint).
TRAIN_ARG_KEYS = ("config", "data", "scenarios", "conditions", "steps", "batch_size", "lr", "seed")


def sha256_file(path: Path | str) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _looks_like_torch_save(path: Path) -> bool:
    """torch.save writes a zip archive (PyTorch >= 1.6) or a pickle (protocol byte 0x80)."""
    with open(path, "rb") as fh:
        first = fh.read(1)
    return first == b"\x80" or zipfile.is_zipfile(path)


def resolve_weights(preset: str, checkpoint: str | Path | None) -> Path | None:
    """The file an entry point loads for ``preset``: ``checkpoint``, else the shipped weights, else
    None (seeded random weights)."""
    if checkpoint:
        path = Path(checkpoint)
        if path.is_dir():
            raise CheckpointError(f"--checkpoint {str(path)!r} is a folder; pass the weights file inside it")
        if not path.is_file():
            raise CheckpointError(f"--checkpoint {str(path)!r} does not exist")
        if not _looks_like_torch_save(path):
            raise CheckpointError(
                f"--checkpoint {str(path)!r} is not a PyTorch checkpoint (neither a torch.save zip "
                "archive nor a pickle); pass a .pt/.pth weights file"
            )
        return path
    return shipped_weights(preset)


def load_with_provenance(
    preset: str, checkpoint: str | Path | None, device: str | torch.device = "cpu", seed: int = 0
) -> tuple[BEVCar, dict[str, Any]]:
    """The model an entry point evaluates and its provenance record (JSON-able).

    The record holds ``preset``, ``weights`` (file name, or None), ``path``, ``sha256``,
    ``trained`` and ``training`` (metadata from the checkpoint, or the UNTRAINED note).
    """
    path = resolve_weights(preset, checkpoint)
    if path is None:
        model, line = load_model(preset, None, device, seed=seed)
        return model, {
            "preset": preset, "weights": None, "path": None, "sha256": None, "trained": False,
            "shipped": False, "training": f"UNTRAINED random weights (seed {seed})", "line": line,
        }  # fmt: skip
    model, meta = load_checkpoint(path, preset, device)
    training: dict[str, Any] = {k: meta[k] for k in TRAINING_KEYS if meta.get(k) is not None}
    args = meta.get("train_args")
    if isinstance(args, Mapping):
        training["train_args"] = {k: args[k] for k in TRAIN_ARG_KEYS if k in args}
    shipped = checkpoint is None
    note = training.get("note", training.get("source", "no training metadata in the file"))
    record = {
        "preset": preset, "weights": path.name, "path": str(path), "sha256": sha256_file(path),
        "trained": True, "shipped": shipped, "training": training,
    }  # fmt: skip
    record["line"] = f"{preset}: weights {path.name} sha256 {record['sha256'][:12]} ({note})"
    return model, record


def caption_text(prov: Mapping[str, Any]) -> str:
    """One short phrase for a table caption: ``tiny = tiny.pt (sha256 1a2b3c4d5e6f, trained ...)``."""
    if not prov.get("trained"):
        return f"{prov.get('preset')} = {prov.get('training', 'UNTRAINED random weights')}"
    training = prov.get("training") or {}
    note = training.get("note", training.get("source", "")) if isinstance(training, Mapping) else ""
    sha = str(prov.get("sha256") or "")[:12]
    return f"{prov.get('preset')} = {prov.get('weights')} (sha256 {sha}{', ' + note if note else ''})"
