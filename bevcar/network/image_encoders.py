"""Image encoders of BEVCar: DINOv2 ViT-B/14 + ViT-Adapter, and the truncated ResNet encoder.

Both return four 2-D feature levels at the latent width for the lifting cross-attention, plus the
1/8 map used for the ray-lifted query initialisation. Backbones come from timm, always built with
``pretrained=False``; released BEVCar checkpoints carry every backbone weight.
"""

from __future__ import annotations

import timm
import torch
import torch.nn.functional as F
from torch import nn

from bevcar.network.deform_attn import MSDeformAttn, grid_reference_points


class SpatialPriorModule(nn.Module):
    """ViT-Adapter's convolutional stem: /4, /8, /16, /32 maps projected to the ViT width."""

    def __init__(self, inplanes: int = 64, embed_dim: int = 768) -> None:
        super().__init__()

        def conv_bn(cin: int, cout: int, stride: int) -> list[nn.Module]:
            return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]

        self.stem = nn.Sequential(
            *conv_bn(3, inplanes, 2), *conv_bn(inplanes, inplanes, 1), *conv_bn(inplanes, inplanes, 1),
            nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
        )  # fmt: skip
        self.conv2 = nn.Sequential(*conv_bn(inplanes, 2 * inplanes, 2))
        self.conv3 = nn.Sequential(*conv_bn(2 * inplanes, 4 * inplanes, 2))
        self.conv4 = nn.Sequential(*conv_bn(4 * inplanes, 4 * inplanes, 2))
        self.fc1 = nn.Conv2d(inplanes, embed_dim, 1)
        self.fc2 = nn.Conv2d(2 * inplanes, embed_dim, 1)
        self.fc3 = nn.Conv2d(4 * inplanes, embed_dim, 1)
        self.fc4 = nn.Conv2d(4 * inplanes, embed_dim, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], list[tuple[int, int]]]:
        """x (N, 3, H, W) -> c1 map (N, D, H/4, W/4), [c2, c3, c4] tokens (N, hw, D), their (h, w)."""
        c1 = self.stem(x)
        c2 = self.conv2(c1)
        c3 = self.conv3(c2)
        c4 = self.conv4(c3)
        shapes = [tuple(c.shape[-2:]) for c in (c2, c3, c4)]
        tokens = [fc(c).flatten(2).transpose(1, 2) for fc, c in ((self.fc2, c2), (self.fc3, c3), (self.fc4, c4))]
        return self.fc1(c1), tokens, shapes  # type: ignore[return-value]


class DWConv(nn.Module):
    """Depthwise 3x3 conv applied to each SPM token group reshaped to its own grid (one shared conv)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 3, 1, 1, bias=True, groups=dim)

    def forward(self, x: torch.Tensor, shapes: list[tuple[int, int]]) -> torch.Tensor:
        N, _, C = x.shape
        parts = x.split([h * w for h, w in shapes], dim=1)
        out = [
            self.dwconv(p.transpose(1, 2).reshape(N, C, h, w).contiguous()).flatten(2).transpose(1, 2)
            for p, (h, w) in zip(parts, shapes)
        ]
        return torch.cat(out, dim=1)


class ConvFFN(nn.Module):
    """Linear -> depthwise conv -> GELU -> Linear (ViT-Adapter's convolutional FFN)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.dwconv = DWConv(hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor, shapes: list[tuple[int, int]]) -> torch.Tensor:
        return self.fc2(self.act(self.dwconv(self.fc1(x), shapes)))


class Injector(nn.Module):
    """ViT tokens attend into the SPM pyramid: x <- x + gamma * MSDA(LN(x), LN(c))."""

    def __init__(self, dim: int, n_heads: int, n_points: int, n_levels: int) -> None:
        super().__init__()
        self.query_norm = nn.LayerNorm(dim, eps=1e-6)
        self.feat_norm = nn.LayerNorm(dim, eps=1e-6)
        self.attn = MSDeformAttn(dim, n_levels, n_heads, n_points)
        self.gamma = nn.Parameter(torch.zeros(dim))

    def forward(self, query, reference_points, feat, shapes):  # noqa: D102
        attn = self.attn(self.query_norm(query), reference_points, self.feat_norm(feat), shapes)
        return query + self.gamma * attn


class Extractor(nn.Module):
    """SPM tokens attend into the ViT tokens, then a ConvFFN: c <- c + MSDA; c <- c + FFN(LN(c))."""

    def __init__(self, dim: int, n_heads: int, n_points: int, cffn_ratio: float = 0.25) -> None:
        super().__init__()
        self.query_norm = nn.LayerNorm(dim, eps=1e-6)
        self.feat_norm = nn.LayerNorm(dim, eps=1e-6)
        self.attn = MSDeformAttn(dim, 1, n_heads, n_points)
        self.ffn = ConvFFN(dim, int(dim * cffn_ratio))
        self.ffn_norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, query, reference_points, feat, vit_shape, spm_shapes):  # noqa: D102
        query = query + self.attn(self.query_norm(query), reference_points, self.feat_norm(feat), [vit_shape])
        return query + self.ffn(self.ffn_norm(query), spm_shapes)


class InteractionBlock(nn.Module):
    """Injector, three ViT blocks (owned by the ViT), extractor(s): ViT-Adapter with a cls token."""

    def __init__(self, dim: int, n_heads: int, n_points: int, extra_extractor: bool) -> None:
        super().__init__()
        self.injector = Injector(dim, n_heads, n_points, n_levels=3)
        self.extractor = Extractor(dim, n_heads, n_points)
        self.extra_extractors = (
            nn.Sequential(*[Extractor(dim, n_heads, n_points) for _ in range(2)]) if extra_extractor else None
        )


class DinoV2Adapter(nn.Module):
    """DINOv2 ViT-B/14 (timm, no registers) wrapped by a ViT-Adapter; returns f1..f4 at 768 channels.

    The ViT parameters sit directly on this module (``encoder.blocks.N...``) as in the official
    state dict. Official details kept: bicubic positional-embedding resize to exactly the patch
    grid (not DINOv2's +0.1 recipe), the final ViT norm is present but unused, outputs come only
    from the SPM branch, one BatchNorm per output level.
    """

    interaction_indexes = ((0, 2), (3, 5), (6, 8), (9, 11))

    def __init__(self, embed_dim: int = 768, n_heads: int = 6, n_points: int = 4) -> None:
        super().__init__()
        vit = timm.create_model("vit_base_patch14_dinov2", pretrained=False, num_classes=0, img_size=518)
        self.cls_token = vit.cls_token
        self.pos_embed = vit.pos_embed  # (1, 1 + 37 * 37, 768) at the 518 x 518 pretraining size
        self.patch_embed = vit.patch_embed
        self.blocks = vit.blocks
        self.norm = vit.norm  # kept for checkpoint compatibility; never applied
        self.patch_size = 14
        self.level_embed = nn.Parameter(torch.zeros(3, embed_dim))
        self.spm = SpatialPriorModule(64, embed_dim)
        self.interactions = nn.Sequential(
            *[InteractionBlock(embed_dim, n_heads, n_points, extra_extractor=(i == 3)) for i in range(4)]
        )
        self.up = nn.ConvTranspose2d(embed_dim, embed_dim, 2, 2)
        self.norm1 = nn.BatchNorm2d(embed_dim)
        self.norm2 = nn.BatchNorm2d(embed_dim)
        self.norm3 = nn.BatchNorm2d(embed_dim)
        self.norm4 = nn.BatchNorm2d(embed_dim)

    def load_dinov2_weights(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Load the released DINOv2 ViT-B/14 file (dinov2_vitb14_pretrain.pth) into the ViT part.

        The file's ``mask_token`` is dropped, as the official code does; every other key must match.
        """
        sd = {k: v for k, v in state_dict.items() if k != "mask_token"}
        vit_keys = {k for k in self.state_dict() if k.split(".")[0] in ("cls_token", "pos_embed", "patch_embed", "blocks", "norm")}
        missing = sorted(vit_keys - set(sd))
        unexpected = sorted(set(sd) - vit_keys)
        if missing or unexpected:
            raise ValueError(
                f"not a DINOv2 ViT-B/14 (no registers) weight file: missing {missing[:10]}, "
                f"unexpected {unexpected[:10]}"
            )
        self.load_state_dict(sd, strict=False)

    def _pos_embed(self, h: int, w: int) -> torch.Tensor:
        n = self.pos_embed.shape[1] - 1
        side = int(round(n**0.5))
        pe = self.pos_embed[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        pe = F.interpolate(pe, size=(h, w), mode="bicubic", align_corners=False)
        return pe.reshape(1, -1, h * w).permute(0, 2, 1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x (N, 3, H, W), ImageNet-normalised -> [f1 /4, f2 /8, f3 /16, f4 /32], each (N, 768, h, w)."""
        N, _, H, W = x.shape
        hp, wp = H // self.patch_size, W // self.patch_size
        c1, (c2, c3, c4), spm_shapes = self.spm(x)
        c = torch.cat([c2 + self.level_embed[0], c3 + self.level_embed[1], c4 + self.level_embed[2]], dim=1)
        ref_inj = grid_reference_points([(hp, wp)], x.device, x.dtype)
        ref_ext = grid_reference_points(spm_shapes, x.device, x.dtype)

        tok = self.patch_embed.proj(x).flatten(2).transpose(1, 2)  # (N, hp*wp, D)
        tok = tok + self._pos_embed(hp, wp)
        cls = self.cls_token.expand(N, -1, -1) + self.pos_embed[:, 0]
        for i, block in enumerate(self.interactions):
            first, last = self.interaction_indexes[i]
            tok = block.injector(tok, ref_inj, c, spm_shapes)
            t = torch.cat((cls, tok), dim=1)
            for blk in self.blocks[first : last + 1]:
                t = blk(t)
            cls, tok = t[:, :1], t[:, 1:]
            c = block.extractor(c, ref_ext, tok, (hp, wp), spm_shapes)
            if block.extra_extractors is not None:
                for ext in block.extra_extractors:
                    c = ext(c, ref_ext, tok, (hp, wp), spm_shapes)

        D = c.shape[-1]
        n2, n3, _ = (h * w for h, w in spm_shapes)
        maps = [
            part.transpose(1, 2).reshape(N, D, h, w)
            for part, (h, w) in zip(c.split([n2, n3, c.shape[1] - n2 - n3], dim=1), spm_shapes)
        ]
        f1 = self.up(maps[0]) + c1
        return [self.norm1(f1), self.norm2(maps[0]), self.norm3(maps[1]), self.norm4(maps[2])]


class UpsamplingConcat(nn.Module):
    """Upsample x2 (bilinear), concatenate [skip, upsampled], two conv3x3 + InstanceNorm + ReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.upsample = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.InstanceNorm2d(cout), nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.InstanceNorm2d(cout), nn.ReLU(inplace=True),
        )  # fmt: skip

    def forward(self, x_to_upsample: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([x, self.upsample(x_to_upsample)], dim=1))


class ResNetEncoder(nn.Module):
    """The official ResNet encoder: stem, layer1..3, 1x1 side heads and a fused /8 "output" map.

    The fourth attention level is the fused /8 "output" map, not a /32 map (official layout).
    """

    def __init__(self, arch: str, latent_dim: int, upsample_dim: int) -> None:
        super().__init__()
        net = timm.create_model(arch, pretrained=False)
        self.backbone = nn.Sequential(net.conv1, net.bn1, net.act1, net.maxpool)
        self.layer1, self.layer2, self.layer3 = net.layer1, net.layer2, net.layer3
        ch = [_out_channels(m) for m in (net.layer1, net.layer2, net.layer3)]
        self.h4_2_channels = nn.Conv2d(ch[0], latent_dim, 1)
        self.h8_2_channels = nn.Conv2d(ch[1], latent_dim, 1)
        self.h16_2_channels = nn.Conv2d(ch[2], latent_dim, 1)
        self.upsampling_layer = UpsamplingConcat(ch[1] + ch[2], upsample_dim)
        self.depth_layer = nn.Conv2d(upsample_dim, latent_dim, 1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x (N, 3, H, W) -> [feats_4, feats_8, feats_16, output /8], each (N, C, h, w).

        Runs channels-last (oneDNN's fast CPU layout, ~1.3x here); the maps come out channels-last,
        which is also the (N, h*w, C) token layout the attention flattens them into.
        """
        x = x.contiguous(memory_format=torch.channels_last)
        x1 = self.layer1(self.backbone(x))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        output = self.depth_layer(self.upsampling_layer(x3, x2))
        return [self.h4_2_channels(x1), self.h8_2_channels(x2), self.h16_2_channels(x3), output]


def _out_channels(layer: nn.Sequential) -> int:
    """Output channels of a ResNet stage (last block's final BatchNorm)."""
    block = layer[-1]
    bn = getattr(block, "bn3", None) or block.bn2
    return int(bn.num_features)
