"""Multi-scale deformable attention in plain PyTorch (grid_sample), CPU and GPU.

Follows the Deformable-DETR conventions the official BEVCar code uses: reference points in [0, 1]
with (0, 0) at the top-left corner of a feature map, given as (x, y); offsets divided by each
level's (W, H); bilinear sampling with zero padding and ``align_corners=False`` (pixel =
loc * size - 0.5), softmax over the levels x points of each head.

On the CPU the sampling runs in a C++/OpenMP kernel (``bevcar.network.msda_kernel``, built on
first use, forward and backward); the plain-PyTorch ``ms_deform_attn_reference`` is the
reference it is tested against and the path on GPUs, for other dtypes, and wherever the kernel
cannot be built (announced once) or ``BEVCAR_MSDA=reference`` asks for it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from bevcar.network import msda_kernel

_KERNEL_DTYPES = (torch.float32, torch.float64)


def ms_deform_attn_core(
    value: torch.Tensor,
    spatial_shapes: list[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Sample and weight the value maps: (N, S, M, D) -> (N, Lq, M * D).

    Same contract as :func:`ms_deform_attn_reference`; uses the CPU kernel when it applies.
    """
    ext = None
    if (
        value.device.type == "cpu"
        and value.dtype in _KERNEL_DTYPES
        and sampling_locations.dtype == value.dtype
        and attention_weights.dtype == value.dtype
    ):
        ext = msda_kernel.get_kernel()
    if ext is None:
        return ms_deform_attn_reference(value, spatial_shapes, sampling_locations, attention_weights)
    N, _, M, D = value.shape
    Lq = sampling_locations.shape[1]
    shapes = torch.tensor(spatial_shapes, dtype=torch.int64).view(-1, 2)
    starts = torch.cat([shapes.new_zeros(1), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]])
    # Head-major (N, M, S, D): the kernel samples one head's maps at a time (cache locality).
    value_h = value.transpose(1, 2).contiguous()
    loc, aw = sampling_locations.contiguous(), attention_weights.contiguous()
    if torch.is_grad_enabled() and (value.requires_grad or loc.requires_grad or aw.requires_grad):
        out = _MSDAFunction.apply(value_h, loc, aw, shapes, starts, ext)
    else:
        out = ext.forward(value_h, shapes, starts, loc, aw)
    return out.view(N, Lq, M * D)


class _MSDAFunction(torch.autograd.Function):
    """Autograd wrapper of the CPU kernel (first-order gradients for value, locations, weights)."""

    @staticmethod
    def forward(ctx, value, loc, aw, shapes, starts, ext):  # noqa: ANN001, ANN205, D102
        ctx.save_for_backward(value, loc, aw, shapes, starts)
        ctx.ext = ext
        return ext.forward(value, shapes, starts, loc, aw)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # noqa: ANN001, ANN205, D102
        value, loc, aw, shapes, starts = ctx.saved_tensors
        g_value, g_loc, g_aw = ctx.ext.backward(value, shapes, starts, loc, aw, grad_out)
        return g_value, g_loc, g_aw, None, None, None


def ms_deform_attn_reference(
    value: torch.Tensor,
    spatial_shapes: list[tuple[int, int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Sample and weight the value maps with ``grid_sample`` (the reference implementation).

    Args:
        value: (N, S, M, D) values of all levels, flattened row-major per level and concatenated.
        spatial_shapes: [(H_l, W_l)] per level, summing to S.
        sampling_locations: (N, Lq, M, L, P, 2) normalised (x, y) locations in [0, 1].
        attention_weights: (N, Lq, M, L, P) weights (softmaxed over L * P).

    Returns:
        (N, Lq, M * D).
    """
    N, _, M, D = value.shape
    _, Lq, _, L, P, _ = sampling_locations.shape
    values = value.split([h * w for h, w in spatial_shapes], dim=1)
    grids = 2 * sampling_locations - 1
    out = None
    for lvl, (h, w) in enumerate(spatial_shapes):
        # (N, H*W, M, D) -> (N*M, D, H, W)
        v = values[lvl].flatten(2).transpose(1, 2).reshape(N * M, D, h, w)
        # (N, Lq, M, P, 2) -> (N*M, Lq, P, 2)
        g = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)
        sampled = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        # weights (N, Lq, M, P) -> (N*M, 1, Lq, P); accumulating level by level keeps memory at
        # one level's samples instead of all L levels stacked.
        wl = attention_weights[:, :, :, lvl].transpose(1, 2).reshape(N * M, 1, Lq, P)
        part = (sampled * wl).sum(-1)
        out = part if out is None else out + part
    assert out is not None
    return out.view(N, M * D, Lq).transpose(1, 2).contiguous()


class MSDeformAttn(nn.Module):
    """Deformable-DETR multi-scale deformable attention (value and output projections inside)."""

    def __init__(self, d_model: int, n_levels: int, n_heads: int, n_points: int) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} must be divisible by n_heads {n_heads}")
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable-DETR init: zero offsets except a per-head ring of unit directions."""
        reset_deform_offsets(self.sampling_offsets, self.n_heads, self.n_levels, self.n_points)
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.constant_(lin.bias, 0.0)

    def sampling(
        self, query: torch.Tensor, reference_points: torch.Tensor, spatial_shapes: list[tuple[int, int]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (locations (N, Lq, M, L, P, 2), weights (N, Lq, M, L, P)) for ``query``."""
        N, Lq, _ = query.shape
        M, L, P = self.n_heads, self.n_levels, self.n_points
        off = divide_by_level_size(self.sampling_offsets(query), spatial_shapes, P).view(N, Lq, M, L, P, 2)
        aw = softmax_last(self.attention_weights(query).view(N, Lq, M, L * P)).view(N, Lq, M, L, P)
        loc = reference_points[:, :, None, :, None, :] + off
        return loc, aw

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        input_flatten: torch.Tensor,
        spatial_shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        """Attend from ``query`` (N, Lq, C) into ``input_flatten`` (N, S, C).

        ``reference_points`` is (N or 1, Lq, L, 2) in normalised (x, y).
        """
        N, S, _ = input_flatten.shape
        value = self.value_proj(input_flatten).view(N, S, self.n_heads, self.d_model // self.n_heads)
        loc, aw = self.sampling(query, reference_points, spatial_shapes)
        return self.output_proj(ms_deform_attn_core(value, spatial_shapes, loc, aw))


class MSDeformAttn3D(nn.Module):
    """BEVFormer's 3-D variant used by the lifting cross-attention.

    The P sampling points are split evenly over the Z height anchors of each query (point p goes
    with anchor p * Z // P ... here one point per anchor), offsets are divided by each level's
    (W, H), and there is **no output projection** (the wrapper applies one after the camera mean).
    """

    def __init__(self, d_model: int, n_levels: int, n_heads: int, n_points: int) -> None:
        super().__init__()
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        reset_deform_offsets(self.sampling_offsets, n_heads, n_levels, n_points)
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.constant_(self.value_proj.bias, 0.0)

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        value: torch.Tensor,
        spatial_shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        """query (N, Lq, C); reference_points (N, Lq, Z, 2) normalised (u, v); value (N, S, C)."""
        N, Lq, _ = query.shape
        S = value.shape[1]
        M, L, P = self.n_heads, self.n_levels, self.n_points
        Z = reference_points.shape[2]
        v = self.value_proj(value).view(N, S, M, self.d_model // M)
        off = divide_by_level_size(self.sampling_offsets(query), spatial_shapes, P)
        aw = softmax_last(self.attention_weights(query).view(N, Lq, M, L * P)).view(N, Lq, M, L, P)
        off = off.view(N, Lq, M, L, P // Z, Z, 2)
        loc = reference_points[:, :, None, None, None, :, :] + off
        return ms_deform_attn_core(v, spatial_shapes, loc.view(N, Lq, M, L, P, 2), aw)


def divide_by_level_size(off: torch.Tensor, spatial_shapes: list[tuple[int, int]], n_points: int) -> torch.Tensor:
    """Raw offsets (..., M * L * P * 2) divided by each level's (W, H): (..., M, L * P * 2).

    Same quotients, bit for bit, as broadcasting a (L, 1, 2) divisor over (..., M, L, P, 2); the
    divisor is repeated over the points so the inner loop runs over L * P * 2 contiguous values
    instead of 2, and the division is done in place on ``off`` (the fresh output of the offset
    projection; autograd allows it). Out of place and broadcast over pairs it cost ~18 ms per
    lifting layer of ``tiny`` on one core, in place ~1 ms.
    """
    L = len(spatial_shapes)
    wh = torch.tensor([[w, h] for h, w in spatial_shapes], dtype=off.dtype, device=off.device)  # (L, 2)
    div = wh[:, None, :].expand(L, n_points, 2).reshape(L * n_points * 2)
    return off.view(*off.shape[:-1], -1, L * n_points * 2).div_(div)


def softmax_last(x: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim; spelled out for short rows (the L * P weights of one head).

    Why: ``Tensor.softmax`` over a last dim of 4 to 16 runs a scalar loop per row on the CPU
    (3-4x slower than max / exp / sum / divide here); for longer rows it is the faster one. Both
    compute exp(x - max) / sum, equal to float rounding.
    """
    if x.shape[-1] > 16 or x.device.type != "cpu":
        return x.softmax(-1)
    if x.dtype in (torch.bfloat16, torch.float16):
        x = x.float()  # as autocast runs softmax: in float32
    e = (x - x.amax(-1, keepdim=True)).exp()
    return e / e.sum(-1, keepdim=True)


def reset_deform_offsets(lin: nn.Linear, n_heads: int, n_levels: int, n_points: int) -> None:
    """Deformable-DETR offset init: head h points along angle 2*pi*h/heads, scaled by (p + 1)."""
    nn.init.constant_(lin.weight, 0.0)
    thetas = torch.arange(n_heads, dtype=torch.float32) * (2.0 * math.pi / n_heads)
    grid = torch.stack([thetas.cos(), thetas.sin()], -1)
    grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(n_heads, 1, 1, 2)
    grid = grid.repeat(1, n_levels, n_points, 1)
    for i in range(n_points):
        grid[:, :, i, :] *= i + 1
    with torch.no_grad():
        lin.bias.copy_(grid.view(-1))


def bev_reference_points(Z: int, X: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Reference points of every 200 x 200 BEV deformable attention, shape (1, Z*X, 1, 2).

    Official quirk kept on purpose: the code builds ((row + 0.5)/Z, (col + 0.5)/X) and passes it
    where (x, y) is expected, so query (row i, col j) attends around (row j, col i). Released
    checkpoints were trained with this transposition.
    """
    ref_r, ref_c = torch.meshgrid(
        torch.linspace(0.5, Z - 0.5, Z, dtype=dtype, device=device) / Z,
        torch.linspace(0.5, X - 0.5, X, dtype=dtype, device=device) / X,
        indexing="ij",
    )
    return torch.stack((ref_r.reshape(-1), ref_c.reshape(-1)), -1)[None, :, None, :]


def grid_reference_points(
    shapes: list[tuple[int, int]], device: torch.device, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Pixel-centre reference points (x, y) of the given grids, concatenated: (1, sum HW, 1, 2)."""
    refs = []
    for h, w in shapes:
        ry, rx = torch.meshgrid(
            torch.linspace(0.5, h - 0.5, h, dtype=dtype, device=device),
            torch.linspace(0.5, w - 0.5, w, dtype=dtype, device=device),
            indexing="ij",
        )
        refs.append(torch.stack((rx.reshape(-1)[None] / w, ry.reshape(-1)[None] / h), -1))
    return torch.cat(refs, 1)[:, :, None]
