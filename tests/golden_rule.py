"""The weight and input rule of ../shared/fixtures/official-golden/RULE.md (version 1), for tests.

Each state-dict tensor is drawn from torch.randn seeded with crc32 of its key (aliases use the key
they alias) and scaled by the first matching line of the rule table.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch

EMBEDDINGS = {
    "bev_queries", "bev_queries_enc_pos", "bev_fuse_queries", "bev_queries_fuse_pos",
    "encoder.cls_token", "encoder.pos_embed", "encoder.level_embed",
}  # fmt: skip


def rule_tensor(key: str, shape: tuple[int, ...], alias_of: str | None = None) -> torch.Tensor:
    """The tensor the rule assigns to ``key`` with ``shape``."""
    name = key.rsplit(".", 1)[-1]
    if name == "num_batches_tracked":
        return torch.zeros((), dtype=torch.int64)
    g = torch.Generator(device="cpu")
    g.manual_seed(zlib.crc32((alias_of or key).encode("utf-8")))
    z = torch.randn(shape, generator=g, dtype=torch.float32)
    if name == "running_mean":
        return z * 0.1
    if name == "running_var":
        return z.abs() * 0.1 + 1.0
    if len(shape) == 0:
        return z * 0.1
    if key in EMBEDDINGS:
        return z * 0.25
    if key.endswith("sampling_offsets.bias"):
        return z * 1.0
    if name == "bias":
        return z * 0.02
    if name == "gamma":
        return z * 0.1 + 0.5
    if name == "weight" and len(shape) == 1:
        return z * 0.1 + 1.0
    if name == "weight":
        fan_in = int(np.prod(shape[1:]))
        return z * (fan_in**-0.5)
    raise KeyError(f"the golden rule has no line for key {key!r}")


def rule_state_dict(manifest: dict) -> dict[str, torch.Tensor]:
    """Every key of a checkpoint manifest with its rule tensor, in manifest order."""
    return {
        k: rule_tensor(k, tuple(v["shape"]), v.get("alias_of")) for k, v in manifest["state_dict"].items()
    }
