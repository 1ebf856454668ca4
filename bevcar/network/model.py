"""The BEVCar network (camera + radar BEV segmentation), re-implemented from the specification.

Data flow (B batch, S = 6 cameras in model order with the reference camera first):

    images (B, S, 3, H, W) in [-0.5, 0.5]
      -> encode_images: 4 feature levels (B*S, C, h_l, w_l) + the 1/8 map for query init
    radar voxels (B, K, T, 7), coords (B, K, 3)
      -> encode_radar: (B, C, Z, X)
      -> init_queries: ray-lift the 1/8 map, masked camera mean, 3x3 height compression,
         radar-guided deformable attention, + learned queries + positional embedding
      -> lift: L lifting blocks (self-attn, camera cross-attn, FFN; post-norm)
      -> fuse: L fusion blocks (radar queries attend into the lifted camera BEV)
      -> decode: ResNet-18 BEV encoder-decoder and the shared head -> logits (B, 8, Z, X)

The stage methods are public so evaluation can reuse image features when only the radar
changes. ``forward`` always returns logits; losses live in ``bevcar.network.losses``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from bevcar.network.bev_modules import (
    FeatureEncoderDecoder,
    FusingCrossAttention,
    SharedDecoder,
    SpatialCrossAttention,
    VanillaSelfAttention,
    ffn,
)
from bevcar.network.config import BEVCarConfig
from bevcontract import BEVGrid, OUTPUT_CHANNELS
from bevcar.network.geometry import (
    lifting_references,
    lifting_samples,
    safe_inverse,
    scale_intrinsics,
    voxel_centres_ref,
)
from bevcar.network.image_encoders import DinoV2Adapter, ResNetEncoder
from bevcar.network.radar_encoder import VoxelNet

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
NUM_CAMERAS = 6
PRIOR_PROB = 0.01


class ModelInputError(ValueError):
    """The network's inputs do not fit its configuration; the message says what and how to fix."""


@dataclass
class ImageFeatures:
    """Output of :meth:`BEVCar.encode_images` (cameras packed into the batch: B*S).

    Attributes:
        levels: 4 maps (B*S, C, h_l, w_l) for the lifting cross-attention.
        init_map: the 1/8 map (B*S, C, h, w) that is ray-lifted for the query initialisation.
        bev_tokens: the ray-lifted, compressed image BEV (B, Z*X, C); filled by the first
            ``forward_from_features`` and reused by later ones (it does not depend on radar).
    """

    levels: list[torch.Tensor]
    init_map: torch.Tensor
    bev_tokens: torch.Tensor | None = None


class BEVCar(nn.Module):
    """BEVCar: DINOv2-adapter or ResNet image encoder, VoxelNet radar, lifting + fusion transformers."""

    def __init__(self, config: BEVCarConfig) -> None:
        super().__init__()
        self.config = config
        cfg = config
        # self.grid: the network's voxel grid (radar voxelisation, lifting, BEV tokens);
        # self.output_grid: the contract grid of the logits (the same when bev_downsample == 1).
        Z, Y, X = cfg.network_grid_zyx
        self.grid = BEVGrid(Z=Z, Y=Y, X=X)
        self.output_grid = BEVGrid(Z=cfg.grid_zyx[0], Y=cfg.grid_zyx[1], X=cfg.grid_zyx[2])
        C = cfg.latent_dim
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        # Learned query and positional tensors (the state-dict order follows the official one).
        self.bev_queries = nn.Parameter(0.1 * torch.randn(C, Z, X))
        self.bev_queries_enc_pos = nn.Parameter(0.1 * torch.randn(C, Z, X))
        if cfg.use_radar:
            self.bev_fuse_queries = nn.Parameter(0.1 * torch.randn(C, Z, X))
            self.bev_queries_fuse_pos = nn.Parameter(0.1 * torch.randn(C, Z, X))
        # Learned task weights of the loss (no effect at inference).
        self.fc_map_weight = nn.Parameter(torch.tensor(0.0))
        self.ce_weight = nn.Parameter(torch.tensor(0.0))

        if cfg.image_encoder == "dinov2_vitb14":
            self.encoder: nn.Module = DinoV2Adapter()
            for lvl in (4, 8, 16, 32):
                setattr(self, f"img_feats_compr_{lvl}", _compressor(768, C))
        else:
            self.encoder = ResNetEncoder(cfg.image_encoder, C, cfg.upsample_concat_dim)

        if cfg.use_radar:
            self.radar_encoder = VoxelNet(cfg.network_grid_zyx, svfe_dim=C, cmid=C // 2)
        self.imgs_bev_compressor = nn.Sequential(
            nn.Conv2d(C * Y, C, 3, padding=1, bias=False), nn.InstanceNorm2d(C), nn.GELU()
        )
        zx = (Z, X)
        heads, p_self = cfg.num_heads, cfg.self_attn_points
        if cfg.use_radar:
            self.image_based_query_attention = FusingCrossAttention(C, heads, p_self, cfg.dropout, zx)
        L = cfg.num_layers
        self.self_attn_layers_encoder = nn.ModuleList(
            [VanillaSelfAttention(C, heads, p_self, cfg.dropout, zx) for _ in range(L)]
        )
        self.norm1_layers_encoder = nn.ModuleList([nn.LayerNorm(C) for _ in range(L)])
        self.cross_attn_layers_encoder = nn.ModuleList(
            [SpatialCrossAttention(C, heads, 4, cfg.cross_attn_points, cfg.dropout) for _ in range(L)]
        )
        self.norm2_layers_encoder = nn.ModuleList([nn.LayerNorm(C) for _ in range(L)])
        self.ffn_layers_encoder = nn.ModuleList([ffn(C, cfg.ffn_dim) for _ in range(L)])
        self.norm3_layers_encoder = nn.ModuleList([nn.LayerNorm(C) for _ in range(L)])
        if cfg.use_radar:
            self.self_attn_layers_fuser = nn.ModuleList(
                [VanillaSelfAttention(C, heads, p_self, cfg.dropout, zx) for _ in range(L)]
            )
            self.norm1_layers_fuser = nn.ModuleList([nn.LayerNorm(C) for _ in range(L)])
            self.fusing_attn_layers_fuser = nn.ModuleList(
                [FusingCrossAttention(C, heads, p_self, cfg.dropout, zx) for _ in range(L)]
            )
            self.norm2_layers_fuser = nn.ModuleList([nn.LayerNorm(C) for _ in range(L)])
            self.ffn_layers_fuser = nn.ModuleList([ffn(C, cfg.ffn_dim) for _ in range(L)])
            self.norm3_layers_fuser = nn.ModuleList([nn.LayerNorm(C) for _ in range(L)])
        self.feat_enc_dec = FeatureEncoderDecoder(C, cfg.bev_encdec_channels)
        self.shared_decoder = SharedDecoder(C, len(OUTPUT_CHANNELS))
        # Prior-probability init of the output bias (RetinaNet's pi = 0.01): every class starts
        # near "absent" instead of p = 0.5. With Adam each bias moves ~lr per step, so from a zero
        # bias a sparse class (vehicles cover ~0.3 % of the sim grid) spends hundreds of steps
        # only lowering its background level. Loading a checkpoint overwrites it.
        nn.init.constant_(self.shared_decoder.segmentation_head[-1].bias, -math.log((1 - PRIOR_PROB) / PRIOR_PROB))

    # ------------------------------------------------------------------ input checks

    def check_inputs(
        self,
        rgb_camXs: torch.Tensor,
        pix_T_cams: torch.Tensor,
        cam0_T_camXs: torch.Tensor,
        radar: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
    ) -> None:
        """Raise ModelInputError for inputs that do not fit this model (at the boundary)."""
        H, W = self.config.image_hw
        if rgb_camXs.ndim != 5 or rgb_camXs.shape[1:] != (NUM_CAMERAS, 3, H, W):
            raise ModelInputError(
                f"config {self.config.name!r} expects images (B, {NUM_CAMERAS}, 3, {H}, {W}), got "
                f"{tuple(rgb_camXs.shape)}; resize with bevcar.data.pipeline.collate(..., image_hw=({H}, {W}))"
            )
        B = rgb_camXs.shape[0]
        for name, t in (("pix_T_cams", pix_T_cams), ("cam0_T_camXs", cam0_T_camXs)):
            if t.shape != (B, NUM_CAMERAS, 4, 4):
                raise ModelInputError(f"{name} must be (B, {NUM_CAMERAS}, 4, 4), got {tuple(t.shape)}")
        tensors = [("images", rgb_camXs), ("pix_T_cams", pix_T_cams), ("cam0_T_camXs", cam0_T_camXs)]
        if self.config.use_radar:
            if radar is None:
                raise ModelInputError(
                    f"config {self.config.name!r} fuses radar: pass the voxel buffers "
                    "(features, coords, num_voxels) from bevcar.data.pipeline.collate"
                )
            feats, coords, _ = radar
            if feats.ndim != 4 or feats.shape[0] != B or feats.shape[-1] != 7 or coords.shape[:2] != feats.shape[:2]:
                raise ModelInputError(
                    f"radar voxel features must be (B, K, T, 7) with coords (B, K, 3); got "
                    f"{tuple(feats.shape)} and {tuple(coords.shape)}"
                )
            gz, gy, gx = self.grid.Z, self.grid.Y, self.grid.X
            if coords.numel() and (
                (coords < 0).any() or (coords[..., 0] >= gz).any() or (coords[..., 1] >= gy).any() or (coords[..., 2] >= gx).any()
            ):
                raise ModelInputError(
                    f"radar voxel coords fall outside this model's {gz}x{gy}x{gx} network grid; voxelise with "
                    "bevcar.data.pipeline.collate(frames, image_hw, model.grid)"
                )
            tensors.append(("radar voxel features", feats))
        for name, t in tensors:
            if not torch.isfinite(t).all():
                raise ModelInputError(f"{name} contain NaN or inf; clean the input frame first")

    # ------------------------------------------------------------------ stages

    def encode_images(self, rgb_camXs: torch.Tensor) -> ImageFeatures:
        """(B, S, 3, H, W) in [-0.5, 0.5] -> per-camera feature levels (cameras packed in batch)."""
        x = rgb_camXs.flatten(0, 1) + 0.5
        x = (x - self.mean) / self.std
        feats = self.encoder(x)
        if self.config.image_encoder == "dinov2_vitb14":
            levels = [
                getattr(self, f"img_feats_compr_{lvl}")(f) for lvl, f in zip((4, 8, 16, 32), feats)
            ]
            return ImageFeatures(levels=levels, init_map=levels[1])
        return ImageFeatures(levels=feats, init_map=feats[3])

    def encode_radar(self, voxel_features: torch.Tensor, voxel_coords: torch.Tensor) -> torch.Tensor:
        """Radar voxel buffers -> radar BEV (B, C, Z, X)."""
        return self.radar_encoder(voxel_features, voxel_coords)

    def _cached(self, kind: str, key_tensors: tuple[torch.Tensor, ...], extra: tuple, build):
        """Geometry depends only on the calibration: cache it per unique rig (small LRU)."""
        key = (kind, extra, str(key_tensors[0].device), *(t.detach().cpu().numpy().tobytes() for t in key_tensors))
        cache = self.__dict__.setdefault("_geometry_cache", {})
        if key not in cache:
            if len(cache) >= 16:
                cache.pop(next(iter(cache)))
            with torch.no_grad():
                cache[key] = build()
        return cache[key]

    def lift_image_bev(
        self, init_map: torch.Tensor, pix_T_cams: torch.Tensor, cam0_T_camXs: torch.Tensor
    ) -> torch.Tensor:
        """Ray-lift the 1/8 map into every voxel, masked mean over cameras, height into channels.

        Returns (B, C * Y, Z, X) with channel index Y * c + y (the official 8 c + y order).
        Only the voxels a camera sees are sampled, and the per-element masked mean of the official
        code is accumulated camera by camera in model order: numerator = sum of samples (masked
        entries are zero anyway), denominator = number of non-zero samples, so a sample that is
        exactly 0.0 counts as "not seen", as officially.
        """
        B, S = pix_T_cams.shape[:2]
        Z, Y, X = self.grid.Z, self.grid.Y, self.grid.X
        _, C, Hf, Wf = init_map.shape
        H, W = self.config.image_hw

        def build() -> list[tuple[torch.Tensor, torch.Tensor]]:
            featpix_T_cams = scale_intrinsics(pix_T_cams.flatten(0, 1), Wf / float(W), Hf / float(H))
            camXs_T_cam0 = safe_inverse(cam0_T_camXs.flatten(0, 1))
            featpix_T_cam0 = torch.matmul(featpix_T_cams, camXs_T_cam0)
            xyz = voxel_centres_ref(self.grid, init_map.device)
            samples = [lifting_samples(featpix_T_cam0[i], camXs_T_cam0[i], xyz, (Hf, Wf)) for i in range(B * S)]
            # Voxel z*Y*X + y*X + x -> slot y*Z*X + z*X + x: accumulating straight into the
            # (C, Y, Z, X) order of the output saves a permuting copy per forward.
            zyx = torch.arange(Z * Y * X, device=init_map.device)
            slot = (zyx // X % Y) * (Z * X) + (zyx // (Y * X)) * X + zyx % X
            return [(slot[idx], g) for idx, g in samples]

        samples = self._cached("lift-yzx", (pix_T_cams, cam0_T_camXs), (Hf, Wf, H, W), build)
        feats = init_map.view(B, S, C, Hf, Wf)
        # Accumulate in at least float32: under autocast the map is bf16 but grid_sample runs fp32.
        acc_dtype = torch.promote_types(init_map.dtype, torch.float32)
        numer = init_map.new_zeros(B, C, Y * Z * X, dtype=acc_dtype)
        denom = init_map.new_zeros(B, C, Y * Z * X, dtype=acc_dtype)
        for b in range(B):
            for s in range(S):
                idx, g = samples[b * S + s]
                if idx.numel() == 0:
                    continue
                v = F.grid_sample(feats[b, s][None], g.view(1, 1, -1, 2), align_corners=False)[0, :, 0]
                v = v.to(acc_dtype)
                numer[b].index_add_(1, idx, v)
                denom[b].index_add_(1, idx, (v != 0).to(acc_dtype))
        # numer / (1e-6 + denom), in place: the same quotients without two more full-grid tensors.
        return numer.div_(denom.add_(1e-6)).view(B, C * Y, Z, X)

    def image_bev_tokens(self, img_bev_hc: torch.Tensor) -> torch.Tensor:
        """3x3 height compression of the lifted image BEV -> tokens (B, Z*X, C)."""
        return self.imgs_bev_compressor(img_bev_hc).flatten(2).permute(0, 2, 1)

    def init_queries(self, img_tokens: torch.Tensor, radar_bev: torch.Tensor | None) -> torch.Tensor:
        """Initial lifting queries (B, Z*X, C): radar-guided attention into the image BEV tokens
        (camera-only: the tokens themselves) plus the learned queries and positional embedding."""
        if radar_bev is not None:
            rad_tokens = radar_bev.flatten(2).permute(0, 2, 1)
            q = self.image_based_query_attention(rad_tokens, img_tokens)
        else:
            q = img_tokens
        B = q.shape[0]
        learned = self.bev_queries.flatten(1).t()[None].expand(B, -1, -1)
        pos = self.bev_queries_enc_pos.flatten(1).t()[None].expand(B, -1, -1)
        return q + learned + pos

    def lift(
        self,
        queries: torch.Tensor,
        feats: ImageFeatures,
        pix_T_cams: torch.Tensor,
        cam0_T_camXs: torch.Tensor,
    ) -> torch.Tensor:
        """Lifting transformer: (B, Z*X, C) queries attend into the camera feature levels."""
        B, S = pix_T_cams.shape[:2]

        def build() -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
            camXs_T_cam0 = safe_inverse(cam0_T_camXs.flatten(0, 1))
            xyz = voxel_centres_ref(self.grid, queries.device)
            ref, mask = lifting_references(xyz, camXs_T_cam0, pix_T_cams.flatten(0, 1), self.grid, self.config.image_hw)
            Nq, Ya = ref.shape[1], ref.shape[2]
            ref = ref.view(B, S, Nq, Ya, 2).transpose(0, 1).contiguous()  # (S, B, Nq, Y, 2)
            mask = mask.view(B, S, Nq, Ya).transpose(0, 1).contiguous()
            # Camera assignment uses batch element 0 for the whole batch, as the official code.
            cam_index = [mask[s, 0].any(-1).nonzero().squeeze(-1) for s in range(S)]
            return ref, mask, cam_index

        ref, mask, cam_index = self._cached("cross", (pix_T_cams, cam0_T_camXs), self.config.image_hw, build)
        shapes = [tuple(f.shape[-2:]) for f in feats.levels]
        C = queries.shape[-1]
        # (B*S, C, h, w) per level -> (S, sum hw, B, C)
        value = torch.cat([f.flatten(2).transpose(1, 2) for f in feats.levels], dim=1)
        value = value.view(B, S, -1, C).permute(1, 2, 0, 3)
        q = queries
        for i in range(self.config.num_layers):
            q = self.norm1_layers_encoder[i](self.self_attn_layers_encoder[i](q))
            q = self.norm2_layers_encoder[i](
                self.cross_attn_layers_encoder[i](q, value, ref, mask, shapes, cam_index)  # type: ignore[arg-type]
            )
            q = self.norm3_layers_encoder[i](q + self.ffn_layers_encoder[i](q))
        return q

    def fuse(self, cam_bev: torch.Tensor, radar_bev: torch.Tensor) -> torch.Tensor:
        """Fusion transformer: radar queries attend into the lifted camera BEV (B, Z*X, C)."""
        B = cam_bev.shape[0]
        q = radar_bev.flatten(2).permute(0, 2, 1)
        q = q + self.bev_fuse_queries.flatten(1).t()[None].expand(B, -1, -1)
        q = q + self.bev_queries_fuse_pos.flatten(1).t()[None].expand(B, -1, -1)
        for i in range(self.config.num_layers):
            q = self.norm1_layers_fuser[i](self.self_attn_layers_fuser[i](q))
            q = self.norm2_layers_fuser[i](self.fusing_attn_layers_fuser[i](q, cam_bev))
            q = self.norm3_layers_fuser[i](q + self.ffn_layers_fuser[i](q))
        return q

    def decode(self, bev_tokens: torch.Tensor) -> torch.Tensor:
        """(B, Z*X, C) on the network grid -> logits (B, 8, Z, X) on the output grid, OUTPUT_CHANNELS order."""
        B, _, C = bev_tokens.shape
        bev = bev_tokens.permute(0, 2, 1).reshape(B, C, self.grid.Z, self.grid.X)
        logits = self.shared_decoder(self.feat_enc_dec(bev))
        if self.config.bev_downsample > 1:
            logits = F.interpolate(
                logits, size=(self.output_grid.Z, self.output_grid.X), mode="bilinear", align_corners=False
            )
        return logits

    def forward_from_features(
        self,
        feats: ImageFeatures,
        pix_T_cams: torch.Tensor,
        cam0_T_camXs: torch.Tensor,
        radar: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Everything after the image encoder (reuse ``feats`` when only the radar changes, with
        the same calibration: the lifted image BEV is cached in ``feats``)."""
        radar_bev = self.encode_radar(radar[0], radar[1]) if self.config.use_radar and radar else None
        if feats.bev_tokens is None:
            feats.bev_tokens = self.image_bev_tokens(self.lift_image_bev(feats.init_map, pix_T_cams, cam0_T_camXs))
        queries = self.init_queries(feats.bev_tokens, radar_bev)
        bev = self.lift(queries, feats, pix_T_cams, cam0_T_camXs)
        if radar_bev is not None:
            bev = self.fuse(bev, radar_bev)
        return self.decode(bev)

    def forward(
        self,
        rgb_camXs: torch.Tensor,
        pix_T_cams: torch.Tensor,
        cam0_T_camXs: torch.Tensor,
        radar: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Logits (B, 8, Z, X).

        Args:
            rgb_camXs: (B, 6, 3, H, W) float in [-0.5, 0.5], model camera order (reference first).
            pix_T_cams: (B, 6, 4, 4) intrinsics at (H, W).
            cam0_T_camXs: (B, 6, 4, 4) camera -> reference-camera transforms.
            radar: (voxel_features (B, K, T, 7), voxel_coords (B, K, 3), num_voxels (B,)) or None.
        """
        self.check_inputs(rgb_camXs, pix_T_cams, cam0_T_camXs, radar)
        feats = self.encode_images(rgb_camXs)
        return self.forward_from_features(feats, pix_T_cams, cam0_T_camXs, radar)


def _compressor(cin: int, cout: int) -> nn.Sequential:
    """Conv1x1 (bias) -> InstanceNorm -> GELU: adapter output to the latent width."""
    return nn.Sequential(nn.Conv2d(cin, cout, 1), nn.InstanceNorm2d(cout), nn.GELU())
