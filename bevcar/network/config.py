"""Model configurations: one frozen dataclass and named presets (no flag soup).

The three released BEVCar checkpoints map to ``bevcar-dinov2``, ``bevcar-resnet101`` and
``camera-only``; ``tiny`` is the same architecture family, small enough for CPU training and the
simulator loop.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

ImageEncoder = Literal["dinov2_vitb14", "resnet101", "resnet18"]


@dataclass(frozen=True)
class BEVCarConfig:
    """Architecture of one BEVCar variant.

    Attributes:
        name: preset name.
        image_encoder: "dinov2_vitb14" (ViT-B/14 + ViT-Adapter), "resnet101" or "resnet18"
            (the latter two use the official ResNet encoder layout, truncated after layer3).
        use_radar: VoxelNet radar encoder, radar-guided query init and the fusion transformer.
        image_hw: network input size (H, W); the official configs use 448 x 896.
        latent_dim: BEV token width C.
        num_layers: number of lifting blocks (and of fusion blocks).
        num_heads: heads of every BEV deformable attention.
        ffn_dim: hidden width of the BEV FFNs (the official code uses 1028, not 1024).
        cross_attn_points: sampling points of the lifting cross-attention (one per height anchor).
        self_attn_points: sampling points of BEV self / fusion / init attention.
        radar_feat_dim: VoxelNet output width per height slice (x 2 height slices = latent_dim).
        bev_encdec_channels: widths of the ResNet-18 BEV encoder-decoder stages.
        upsample_concat_dim: width of the ResNet encoder's "output" branch (UpsamplingConcat).
        dropout: dropout on the attention residuals.
        grid_zyx: output BEV grid (Z, Y, X); fixed by the data contract (100 m at 0.5 m cells).
        bev_downsample: the transformer and the BEV decoder run on a grid this many times coarser
            (same 100 m extent); the logits are upsampled bilinearly to ``grid_zyx`` so losses,
            metrics and the planner always see the contract grid. 1 for the released models; 2
            for ``tiny`` (a quarter of the BEV queries, which is what makes CPU training feasible).
    """

    name: str
    image_encoder: ImageEncoder
    use_radar: bool
    image_hw: tuple[int, int] = (448, 896)
    latent_dim: int = 128
    num_layers: int = 6
    num_heads: int = 8
    ffn_dim: int = 1028
    cross_attn_points: int = 8
    self_attn_points: int = 4
    bev_encdec_channels: tuple[int, int, int] = (64, 128, 256)
    upsample_concat_dim: int = 512
    dropout: float = 0.1
    grid_zyx: tuple[int, int, int] = (200, 8, 200)
    bev_downsample: int = 1

    def __post_init__(self) -> None:
        Z, _, X = self.grid_zyx
        if self.bev_downsample < 1 or Z % self.bev_downsample or X % self.bev_downsample:
            raise ValueError(
                f"bev_downsample={self.bev_downsample} must be >= 1 and divide the grid {self.grid_zyx}"
            )

    @property
    def network_grid_zyx(self) -> tuple[int, int, int]:
        """(Z, Y, X) of the grid the transformer and decoder run on."""
        Z, Y, X = self.grid_zyx
        return Z // self.bev_downsample, Y, X // self.bev_downsample

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (stored in the project's own checkpoints)."""
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> BEVCarConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error listing the valid ones."""
        valid = {f.name for f in dataclasses.fields(BEVCarConfig)}
        unknown = set(d) - valid
        if unknown:
            raise ValueError(f"unknown BEVCarConfig keys {sorted(unknown)}; valid keys: {sorted(valid)}")
        vals = dict(d)
        for key in ("image_hw", "bev_encdec_channels", "grid_zyx"):
            if key in vals:
                vals[key] = tuple(vals[key])
        return BEVCarConfig(**vals)


PRESETS: dict[str, BEVCarConfig] = {
    "bevcar-dinov2": BEVCarConfig(name="bevcar-dinov2", image_encoder="dinov2_vitb14", use_radar=True),
    "bevcar-resnet101": BEVCarConfig(name="bevcar-resnet101", image_encoder="resnet101", use_radar=True),
    "camera-only": BEVCarConfig(name="camera-only", image_encoder="dinov2_vitb14", use_radar=False),
}

# Same family at reduced size: 112 x 224 images, ResNet-18 image encoder, 32-wide BEV tokens,
# 2 lifting + 2 fusion blocks, a slimmer BEV encoder-decoder, and a 100 x 100 (1 m) network BEV
# grid whose logits are upsampled to the 200 x 200 contract grid.
PRESETS["tiny"] = BEVCarConfig(
    name="tiny",
    image_encoder="resnet18",
    use_radar=True,
    image_hw=(112, 224),
    latent_dim=32,
    num_layers=2,
    num_heads=4,
    ffn_dim=128,
    bev_encdec_channels=(16, 32, 64),
    upsample_concat_dim=64,
    bev_downsample=2,
)
PRESETS["tiny-camera-only"] = dataclasses.replace(PRESETS["tiny"], name="tiny-camera-only", use_radar=False)

#: Presets that correspond to the authors' released checkpoints.
RELEASED = ("bevcar-dinov2", "bevcar-resnet101", "camera-only")


def get_config(name: str) -> BEVCarConfig:
    """Return the preset ``name``; an unknown name is an error listing the presets."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown model config {name!r}; choose one of {sorted(PRESETS)}") from None
