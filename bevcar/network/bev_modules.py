"""BEV-side blocks of BEVCar: deformable self / fusion attention, the lifting cross-attention, the
ResNet-18 BEV encoder-decoder and the shared segmentation decoder.

Tokens are (B, Z*X, C) with token n = z * X + x (row-major over the BEV grid).
"""

from __future__ import annotations

import torch
from timm.models.resnet import BasicBlock
from torch import nn

from bevcar.network.deform_attn import MSDeformAttn, MSDeformAttn3D, bev_reference_points


class VanillaSelfAttention(nn.Module):
    """q <- q + Dropout(MSDA(q, value=q)) over the 200 x 200 BEV (transposed references)."""

    def __init__(self, dim: int, n_heads: int, n_points: int, dropout: float, grid_zx: tuple[int, int]) -> None:
        super().__init__()
        self.grid_zx = grid_zx
        self.deformable_attention = MSDeformAttn(dim, 1, n_heads, n_points)
        self.dropout = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        Z, X = self.grid_zx
        ref = bev_reference_points(Z, X, query.device, query.dtype)
        out = self.deformable_attention(query, ref, query, [(Z, X)])
        return self.dropout(out) + query


class FusingCrossAttention(nn.Module):
    """q <- q + Dropout(MSDA(q, value)) where value is another BEV map (transposed references)."""

    def __init__(self, dim: int, n_heads: int, n_points: int, dropout: float, grid_zx: tuple[int, int]) -> None:
        super().__init__()
        self.grid_zx = grid_zx
        self.fusing_deformable_attention = MSDeformAttn(dim, 1, n_heads, n_points)
        self.dropout = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        Z, X = self.grid_zx
        ref = bev_reference_points(Z, X, query.device, query.dtype)
        out = self.fusing_deformable_attention(query, ref, value, [(Z, X)])
        return self.dropout(out) + query


class SpatialCrossAttention(nn.Module):
    """Lifting cross-attention: each BEV query samples the cameras that see its pillar.

    Queries are gathered per camera (those with any of the height anchors strictly inside the
    image, decided on batch element 0 as the official code does), attend with MSDeformAttn3D,
    are summed back camera by camera in model order, divided by the number of seeing cameras,
    then projected (output_proj), with dropout and the residual.
    """

    def __init__(self, dim: int, n_heads: int, n_levels: int, n_points: int, dropout: float) -> None:
        super().__init__()
        self.deformable_attention = MSDeformAttn3D(dim, n_levels, n_heads, n_points)
        self.output_proj = nn.Linear(dim, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(
        self,
        query: torch.Tensor,
        value: torch.Tensor,
        reference_points_cam: torch.Tensor,
        bev_mask: torch.Tensor,
        spatial_shapes: list[tuple[int, int]],
        cam_index: list[torch.Tensor],
    ) -> torch.Tensor:
        """Args:
        query: (B, Nq, C) BEV tokens.
        value: (S, L, B, C) per-camera flattened image features of all levels.
        reference_points_cam: (S, B, Nq, Zanchors, 2) normalised (u, v).
        bev_mask: (S, B, Nq, Zanchors) anchor strictly inside camera s.
        cam_index: per camera, the query indices it sees (from batch element 0).
        """
        # One attention per camera over exactly the queries it sees. The official code pads every
        # camera's list to the longest one and runs all cameras as one batch; the padded slots
        # never reach the output, and they are ~20 % of the work (tiny: 13848 slots for 11227
        # seen (camera, query) pairs), so they are skipped here. Sums stay in model camera order.
        v = value.permute(0, 2, 1, 3)  # (S, B, L, C)
        slots = torch.zeros_like(query)
        for s, idx in enumerate(cam_index):
            if idx.numel() == 0:
                continue
            slots[:, idx] += self.deformable_attention(
                query[:, idx], reference_points_cam[s][:, idx], v[s], spatial_shapes
            )  # (B, n_s, C)
        count = (bev_mask.sum(-1) > 0).permute(1, 2, 0).sum(-1).clamp(min=1.0)  # (B, Nq)
        slots = slots / count[..., None]
        return self.dropout(self.output_proj(slots)) + query


def ffn(dim: int, hidden: int) -> nn.Sequential:
    """Linear -> ReLU -> Linear, no dropout (keys .0 and .2 as in the official state dict)."""
    return nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim))


class UpsamplingAdd(nn.Module):
    """Bilinear x2 -> Conv1x1 (no bias) -> InstanceNorm, plus the skip."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.upsample_layer = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
            nn.Conv2d(cin, cout, 1, bias=False),
            nn.InstanceNorm2d(cout),
        )

    def forward(self, x: torch.Tensor, x_skip: torch.Tensor) -> torch.Tensor:
        return self.upsample_layer(x) + x_skip


def resnet_stage(cin: int, cout: int, stride: int, blocks: int = 2) -> nn.Sequential:
    """A ResNet-18 stage of timm BasicBlocks (same keys as resnet18.layerN at the official widths).

    Built block by block so the BEV encoder-decoder can run at reduced widths (the tiny config);
    the last BatchNorm of each block starts at zero (zero_init_residual, as officially).
    """
    layers = []
    for i in range(blocks):
        s = stride if i == 0 else 1
        c_in = cin if i == 0 else cout
        down = None
        if s != 1 or c_in != cout:
            down = nn.Sequential(nn.Conv2d(c_in, cout, 1, stride=s, bias=False), nn.BatchNorm2d(cout))
        block = BasicBlock(c_in, cout, stride=s, downsample=down)
        block.zero_init_last()
        layers.append(block)
    return nn.Sequential(*layers)


class FeatureEncoderDecoder(nn.Module):
    """ResNet-18 BEV encoder-decoder: 5x5 stem, layer1 (stride 1), layer2, layer3 (50 x 50), two
    upsampling skips and a 1x1 skip from the input. No final activation."""

    def __init__(self, cin: int, channels: tuple[int, int, int]) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.first_conv = nn.Conv2d(cin, c1, 5, padding=2, bias=False)
        self.bn1 = nn.BatchNorm2d(c1)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = resnet_stage(c1, c1, stride=1)
        self.layer2 = resnet_stage(c1, c2, stride=2)
        self.layer3 = resnet_stage(c2, c3, stride=2)
        self.up3_skip = UpsamplingAdd(c3, c2)
        self.up2_skip = UpsamplingAdd(c2, c1)
        self.skip_conv1 = nn.Sequential(nn.Conv2d(c1, cin, 1, bias=False), nn.InstanceNorm2d(cin))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip_x = x
        x = self.relu(self.bn1(self.first_conv(x)))
        x1 = self.layer1(x)
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x = self.up2_skip(self.up3_skip(x3, x2), x1)
        return self.skip_conv1(x) + skip_x


class SharedDecoder(nn.Module):
    """Three residual conv blocks (the last without a closing ReLU) and the segmentation head.

    Two modules are registered under two names each, exactly as the official state dict has them
    (``upsample_conv_layer`` = ``first_conv_block.0``, ``upsample_skip_layer`` = ``skip_conv1_1``).
    """

    def __init__(self, dim: int, n_classes: int) -> None:
        super().__init__()

        def conv_in(bias: bool) -> list[nn.Module]:
            return [nn.Conv2d(dim, dim, 3, padding=1, bias=bias), nn.InstanceNorm2d(dim)]

        self.upsample_conv_layer = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1, bias=False))
        self.upsample_skip_layer = nn.Sequential(nn.Conv2d(dim, dim, 1, bias=False))
        self.first_conv_block = nn.Sequential(
            self.upsample_conv_layer, nn.InstanceNorm2d(dim), nn.ReLU(inplace=True), *conv_in(True)
        )
        self.skip_conv1_1 = self.upsample_skip_layer
        self.second_conv_block = nn.Sequential(*conv_in(True), nn.ReLU(inplace=True), *conv_in(True))
        self.skip_conv2_1 = nn.Conv2d(dim, dim, 1)
        self.third_conv_block = nn.Sequential(*conv_in(True), nn.ReLU(inplace=True), *conv_in(True))
        self.skip_conv3_1 = nn.Conv2d(dim, dim, 1)
        self.segmentation_head = nn.Sequential(
            *conv_in(False), nn.ReLU(inplace=True), *conv_in(False), nn.ReLU(inplace=True),
            nn.Conv2d(dim, n_classes, 1),
        )  # fmt: skip

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, Z, X) -> (B, C, Z, X) before the head (where training undoes the BEV flips)."""
        x = torch.relu(self.first_conv_block(x) + self.upsample_skip_layer(x))
        x = torch.relu(self.second_conv_block(x) + self.skip_conv2_1(x))
        return self.third_conv_block(x) + self.skip_conv3_1(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.segmentation_head(self.trunk(x))
