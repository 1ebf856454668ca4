"""The torch device an entry point runs on, checked before any work starts.

Why a module of its own: every job (robustness, train) takes ``--device`` and must refuse a device
that does not exist here with one line naming the option and the fix, before a model is built or
anything is written; jobs never import each other, so the check lives here.
"""

from __future__ import annotations

import torch

from bevcontract.errors import UsageError


def resolve_device(text: str, option: str = "--device") -> str:
    """A device torch can use here: ``cpu``, ``cuda``, ``cuda:N``, or ``auto`` (cuda if visible)."""
    if text == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise UsageError(f"{option} {text!r} is not a device; use cpu, cuda, cuda:N or auto") from None
    if dev.type == "cpu":
        return text
    if dev.type != "cuda":
        raise UsageError(f"{option} {text!r}: only cpu, cuda, cuda:N and auto are supported")
    if not torch.cuda.is_available():
        raise UsageError(f"{option} {text!r}: no CUDA GPU is visible to torch here; use {option} cpu or auto")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise UsageError(
            f"{option} {text!r}: only {torch.cuda.device_count()} GPU(s) are visible (cuda:0 .. "
            f"cuda:{torch.cuda.device_count() - 1})"
        )
    return text
