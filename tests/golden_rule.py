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


def rule_images(seed: int = 0) -> np.ndarray:
    """The six (448, 896) RGB uint8 images of RULE.md section 2.1, dataset camera order (S, H, W, 3).

    Integer triangle waves plus rounded Gaussian noise; regenerating them keeps the 7 MB input
    out of the shipped fixtures (their sha256 is stored to prove the regeneration exact).
    """
    H, W = 448, 896
    i = np.arange(H, dtype=np.int64)[:, None]
    j = np.arange(W, dtype=np.int64)[None, :]
    base = np.empty((6, H, W, 3), np.int64)
    for s in range(6):
        for c in range(3):
            px, py = 96 + 16 * s + 8 * c, 64 + 8 * s + 16 * c
            tx = np.abs((j + 37 * s + 50 * c) % px - px // 2)
            ty = np.abs((i + 23 * s + 30 * c) % py - py // 2)
            base[s, :, :, c] = 40 + (80 * tx) // (px // 2) + (80 * ty) // (py // 2) + (40 * i) // H
    g = torch.Generator(device="cpu")
    g.manual_seed(1000 + seed)
    noise = torch.round(torch.randn((6, H, W, 3), generator=g, dtype=torch.float32) * 4.0)
    return np.clip(base + noise.numpy().astype(np.int64), 0, 255).astype(np.uint8)


def rule_radar(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The (19, N) float32 ego-frame radar list and the cluster sizes of RULE.md section 2.3."""
    g = torch.Generator(device="cpu")
    g.manual_seed(2000 + seed)
    f, C = torch.float32, 160
    u_size = torch.rand(C, generator=g, dtype=f)
    u_xy = torch.rand((C, 2), generator=g, dtype=f)
    u_z = torch.rand(C, generator=g, dtype=f)
    u_rcs = torch.rand(C, generator=g, dtype=f)
    n_v = torch.randn((C, 2), generator=g, dtype=f)
    sizes = torch.floor(u_size * 5.0).long() + 1
    idx = torch.repeat_interleave(torch.arange(C), sizes)
    N = int(sizes.sum())
    jit = torch.randn((N, 3), generator=g, dtype=f)
    n_rcs = torch.randn(N, generator=g, dtype=f)
    n_pv = torch.randn((N, 2), generator=g, dtype=f)
    cx, cy, cz = u_xy[:, 0] * 112.0 - 56.0, u_xy[:, 1] * 112.0 - 56.0, u_z * 1.2 + 0.2
    P = torch.zeros(19, N, dtype=f)
    P[0] = cx[idx] + jit[:, 0] * 0.15
    P[1] = cy[idx] + jit[:, 1] * 0.15
    P[2] = cz[idx] + jit[:, 2] * 0.1
    P[5] = (u_rcs * 30.0 - 5.0)[idx] + n_rcs
    P[6] = (n_v[:, 0] * 3.0)[idx] + n_pv[:, 0] * 0.2
    P[7] = (n_v[:, 1] * 3.0)[idx] + n_pv[:, 1] * 0.2
    P[3], P[4], P[8], P[9], P[10], P[11], P[15] = 1, torch.arange(N) % 125, P[6], P[7], 1, 3, 1
    return P.numpy(), sizes.numpy()
