"""VoxelNet radar encoder (stacked VFE + 3-D conv middle layers), as the official BEVCar uses it.

Input: the voxel buffers built by ``bevcar.data.pipeline.voxelize_radar`` -- per voxel up to T = 10
points of 7 features [z_mem, y_mem, x_mem, rcs, vx, vy, 1]. Output: a (B, 2 * C_mid, Z, X) BEV
map with channel index 2 * c + y.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable


class FCN(nn.Module):
    """Linear -> BatchNorm1d over every (voxel, slot) position (padding included) -> ReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.linear = nn.Linear(cin, cout)
        self.bn = nn.BatchNorm1d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        y = self.linear(x.reshape(-1, x.shape[-1]))
        return torch.relu(self.bn(y)).view(*shape, -1)


class VFE(nn.Module):
    """Voxel feature encoding: pointwise FCN, max over slots, concat, then the point mask.

    Official quirk kept: the max over the T slots also sees empty slots (their FCN output is
    ReLU(BN(bias)), not zero); the mask is multiplied in only after the concatenation.
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.fcn = FCN(cin, cout // 2)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        pwf = self.fcn(x)  # (B, K, T, cout/2)
        laf = pwf.max(dim=2, keepdim=True)[0].expand_as(pwf)
        return torch.cat((pwf, laf), dim=-1) * mask[..., None]


class SVFE(nn.Module):
    """Stacked VFE: VFE(7->32), VFE(32->128), FCN(128->128), mask, max over slots."""

    def __init__(self, cin: int = 7, cout: int = 128) -> None:
        super().__init__()
        self.vfe_1 = VFE(cin, 32)
        self.vfe_2 = VFE(32, cout)
        self.fcn = FCN(cout, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, K, T, 7) -> (B, K, C)."""
        mask = (x.max(dim=-1)[0] != 0).to(x.dtype)  # (B, K, T): a point exists
        x = self.vfe_2(self.vfe_1(x, mask), mask)
        x = self.fcn(x) * mask[..., None]
        return x.max(dim=2)[0]


class Conv3dBN(nn.Module):
    """Conv3d (bias) -> BatchNorm3d -> ReLU."""

    def __init__(self, cin: int, cout: int, stride: tuple[int, int, int], padding: tuple[int, int, int]) -> None:
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, 3, stride=stride, padding=padding)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.bn(conv3d_fast(self.conv, x)))


def conv3d_fast(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)``, on the CPU through oneDNN whatever the shape.

    Why: PyTorch picks oneDNN for a batch-1, 3x3x3, ungrouped conv only when N*C*D*H exceeds
    20480 (a rule written for 2-D maps), so the 16-channel, 4-deep radar maps of ``tiny`` fell to
    the im2col ``slow_conv3d`` path: ~45 ms instead of ~4 ms per conv on one core, with the
    same result to float rounding. Other devices and dtypes take the module's own path.
    """
    if x.device.type != "cpu" or x.dtype != torch.float32 or not torch.backends.mkldnn.is_available():
        return conv(x)
    # (B, C, D, H, W) channels-last-3d in and out: the layout oneDNN computes in.
    x = x.contiguous(memory_format=torch.channels_last_3d)
    padding, stride = list(conv.padding), list(conv.stride)
    plain = conv.groups == 1 and tuple(conv.dilation) == (1, 1, 1) and tuple(stride[1:]) == (1, 1)
    if torch.is_grad_enabled() and plain and conv.bias is not None:
        return _Conv3dDepthStacked.apply(x, conv.weight, conv.bias, padding, stride)
    return torch.mkldnn_convolution(x, conv.weight, conv.bias, padding, stride, list(conv.dilation), conv.groups)


class _Conv3dDepthStacked(torch.autograd.Function):
    """oneDNN 3-D convolution forward, with the backward as one 2-D convolution backward.

    Why: the backward of ``torch.mkldnn_convolution`` goes through ``convolution_backward``,
    which applies the same size rule and runs the thin radar maps on the slow 3-D path: ~16x the
    forward's time instead of ~2x (e.g. 130 ms against 8 ms for a 16 -> 16 channel, 2 x 100 x 100
    map on one core). The kernel's few depth taps over a shallow map are stacked into channels:
    output depth d of the 3-D convolution is a 2-D convolution over the KD input slices
    d * stride + k (k < KD) laid side by side as KD * C channels, with the weight (O, C, KD, KH,
    KW) read as (O, KD * C, KH, KW); the B * D_out output slices go in the batch. That 2-D
    backward runs on oneDNN. The forward is the oneDNN 3-D one, so outputs keep their bits.
    Needs groups 1, dilation 1 and stride 1 in height and width (the radar encoder's convs).
    """

    @staticmethod
    def forward(ctx, x, weight, bias, padding, stride):  # noqa: ANN001, ANN205, D102
        ctx.save_for_backward(x, weight)
        ctx.padding, ctx.stride = padding, stride
        return torch.mkldnn_convolution(x, weight, bias, padding, stride, [1, 1, 1], 1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # noqa: ANN001, ANN205, D102
        x, weight = ctx.saved_tensors
        (pd, ph, pw), sd = ctx.padding, ctx.stride[0]
        B, C, D, H, W = x.shape
        O, _, KD, KH, KW = weight.shape
        D_out = grad_out.shape[2]
        xp = F.pad(x, (0, 0, 0, 0, pd, pd))  # depth padding here, height / width in the 2-D conv
        taps = (torch.arange(D_out)[:, None] * sd + torch.arange(KD)[None]).reshape(-1)  # (D_out * KD,)
        # stacked[b * D_out + d, k * C + c] = xp[b, c, d * sd + k]
        stacked = xp[:, :, taps].view(B, C, D_out, KD, H, W).permute(0, 2, 3, 1, 4, 5).reshape(B * D_out, KD * C, H, W)
        w2 = weight.permute(0, 2, 1, 3, 4).reshape(O, KD * C, KH, KW)
        g2 = grad_out.permute(0, 2, 1, 3, 4).reshape(B * D_out, O, H, W)
        g_stacked, g_w2, g_bias = torch.ops.aten.convolution_backward(
            g2, stacked, w2, [O], [1, 1], [ph, pw], [1, 1], False, [0, 0], 1,
            [ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.needs_input_grad[2]],
        )  # fmt: skip
        g_x = None
        if g_stacked is not None:
            g_taps = g_stacked.view(B, D_out, KD, C, H, W).permute(0, 3, 1, 2, 4, 5).reshape(B, C, D_out * KD, H, W)
            g_xp = xp.new_zeros(xp.shape).index_add_(2, taps, g_taps)
            g_x = g_xp[:, :, pd : pd + D]
        g_w = g_w2.view(O, KD, C, KH, KW).permute(0, 2, 1, 3, 4) if g_w2 is not None else None
        return g_x, g_w, g_bias, None, None


class CML(nn.Module):
    """Convolutional middle layers: height 8 -> 4 -> 2 at full BEV resolution."""

    def __init__(self, cin: int = 128, cmid: int = 64) -> None:
        super().__init__()
        self.conv3d_1 = Conv3dBN(cin, cmid, (2, 1, 1), (1, 1, 1))
        self.conv3d_2 = Conv3dBN(cmid, cmid, (1, 1, 1), (0, 1, 1))
        self.conv3d_3 = Conv3dBN(cmid, cmid, (1, 1, 1), (1, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv3d_3(self.conv3d_2(self.conv3d_1(x)))


class VoxelNet(nn.Module):
    """Radar voxels -> BEV map (B, 2 * cmid, Z, X), channel = 2 * c + y."""

    def __init__(self, grid_zyx: tuple[int, int, int], svfe_dim: int = 128, cmid: int = 64) -> None:
        super().__init__()
        self.Z, self.Y, self.X = grid_zyx
        self.svfe = SVFE(7, svfe_dim)
        self.cml = CML(svfe_dim, cmid)

    def scatter(self, voxel_feats: torch.Tensor, voxel_coords: torch.Tensor) -> torch.Tensor:
        """Write (B, K, C) voxel features to a dense (B, C, Y, Z, X) grid at their (z, y, x) coords.

        Every unused slot has coords (0, 0, 0); that cell is cleared afterwards (official "singularity").
        The grid is stored (B, Y, Z, X, C), i.e. channels-last-3d, so the 3-D convolutions take
        oneDNN's fast path instead of the slow im2col one a permuted layout falls to.
        """
        B, K, C = voxel_feats.shape
        Z, Y, X = self.Z, self.Y, self.X
        c = voxel_coords.long()
        lin = c[..., 1] * (Z * X) + c[..., 0] * X + c[..., 2]  # (B, K) index into (Y, Z, X)
        dense = voxel_feats.new_zeros(B, Y * Z * X, C)
        dense.scatter_(1, lin[..., None].expand(B, K, C), voxel_feats)
        dense[:, 0] = 0
        return dense.view(B, Y, Z, X, C).permute(0, 4, 1, 2, 3)

    def forward(self, voxel_features: torch.Tensor, voxel_coords: torch.Tensor) -> torch.Tensor:
        """voxel_features (B, K, T, 7), voxel_coords (B, K, 3) -> (B, 2 * cmid, Z, X)."""
        x = self.scatter(self.svfe(voxel_features), voxel_coords)
        x = self.cml(x)  # (B, cmid, 2, Z, X)
        B, C, Yr, Z, X = x.shape
        return x.reshape(B, C * Yr, Z, X)
