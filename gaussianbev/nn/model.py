"""GaussianBeV: generator -> BeV rasterizer -> BeV backbone + heads (paper Fig. 2), plus early heads.

The generator runs once over all B*N images; each sample's gaussians are rasterized on their own.
The exporter wraps `model.generator` (see `generator.GeneratorExport`) and `model.bev_head` separately.
`ModelConfig.lift = "projection"` builds `ProjectionBeV` instead: the same image backbone, neck, BeV
head, early heads and losses around Simple-BEV's bilinear projection lift (projection_lift.py), a
baseline for training and torch evaluation only (it has no depth head and no export).
"""

from __future__ import annotations

import os

import torch
from torch import nn

from ..config import ModelConfig
from .backbones import build_backbone, load_backbone_weights
from .bev_head import BevHead, SimpleBevHeads
from .generator import GaussianGenerator
from .neck import SimpleBevNeck
from .precision import float32_region
from .projection_lift import ProjectionLift, height_levels
from .rasterizer import rasterize_bev


class GaussianBeV(nn.Module):
    def __init__(self, cfg: ModelConfig, rasterizer_backend: str = "auto") -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.bev
        self.generator = GaussianGenerator(cfg)
        self.bev_head = BevHead(cfg)
        # Early supervision (Sec. 3.4): the same Simple-BEV heads straight on the rasterizer output.
        self.early_heads = SimpleBevHeads(cfg.embed_dim, len(cfg.classes)) if cfg.early_supervision else None
        # How to composite, not what: "auto" (numba on CPU when installed), "torch" or "numba"; same maps.
        self.rasterizer_backend = rasterizer_backend

    def forward(self, images: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor,
                true_depth: torch.Tensor | None = None,
                keep_decoded_depth: bool = False) -> dict[str, torch.Tensor]:
        """images (B, N, 3, H, W) normalised, K (B, N, 3, 3) in input pixels, cam2ego (B, N, 4, 4);
        true_depth (B, N, H_F, W_F), 0 = unknown: the training probe that replaces the decoded depth;
        keep_decoded_depth: the same placement with the decoded depth kept for eq. 8 (depth teacher forcing)."""
        b, n = images.shape[:2]
        td = true_depth.flatten(0, 1) if true_depth is not None else None
        gaussians, depth = self.generator(images.flatten(0, 1), k.flatten(0, 1), cam2ego.flatten(0, 1), td,
                                          keep_decoded_depth)
        per_sample = gaussians.positions.shape[0] // b  # (camera, row, column) order keeps samples contiguous
        ctx, gaussians = float32_region(*gaussians)  # compositing stays float32 (precision.py)
        with ctx:
            bev = torch.stack([rasterize_bev(*(t[i * per_sample:(i + 1) * per_sample] for t in gaussians), self.grid,
                                             backend=self.rasterizer_backend)
                               for i in range(b)])
        seg, center, offset = self.bev_head(bev)
        out = {"seg": seg, "center": center, "offset": offset,
               "depth": depth.reshape(b, n, *depth.shape[-2:]), "bev": bev}
        if self.early_heads is not None:
            out["early_seg"], out["early_center"], out["early_offset"] = self.early_heads(bev)
        return out


class ProjectionBeV(nn.Module):
    """Simple-BEV-style baseline: backbone + neck -> projection lift -> the GaussianBeV BeV head.

    Outputs GaussianBeV's keys except "depth" (no depth head; `GaussianBeVLoss.from_config` turns the
    depth loss off for this lift). `rotation_head`, `offset_head` and `depth_supervision` do not apply.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.bev
        # The image encoder exactly as GaussianGenerator builds it (same modules, same weights loading).
        self.backbone = build_backbone(cfg.backbone)
        self.neck = SimpleBevNeck(self.backbone.channels_s8, self.backbone.channels_s16, cfg.neck_hidden,
                                  cfg.neck_channels)
        z = height_levels(cfg.lift_z_min, cfg.lift_z_max, cfg.lift_z_levels)
        self.lift = ProjectionLift(cfg.bev, z, cfg.neck_channels, cfg.embed_dim)
        self.bev_head = BevHead(cfg)
        self.early_heads = SimpleBevHeads(cfg.embed_dim, len(cfg.classes)) if cfg.early_supervision else None

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """F (N, C_F, H/8, W/8), as `GaussianGenerator.image_features`."""
        return self.neck(*self.backbone(images))

    def forward(self, images: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor) -> dict[str, torch.Tensor]:
        """images (B, N, 3, H, W) normalised, K (B, N, 3, 3) in input pixels, cam2ego (B, N, 4, 4)."""
        b, n = images.shape[:2]
        feats = self.image_features(images.flatten(0, 1))
        bev = self.lift(feats.reshape(b, n, *feats.shape[1:]), k, cam2ego, tuple(images.shape[-2:]))
        seg, center, offset = self.bev_head(bev)
        out = {"seg": seg, "center": center, "offset": offset, "bev": bev}
        if self.early_heads is not None:
            out["early_seg"], out["early_center"], out["early_offset"] = self.early_heads(bev)
        return out


def build_model(cfg: ModelConfig, backbone_weights: str | os.PathLike | None = None,
                rasterizer_backend: str = "auto") -> GaussianBeV | ProjectionBeV:
    """The model for `cfg` (GaussianBeV, or ProjectionBeV for `cfg.lift == "projection"`); optionally with
    the image backbone initialised from torchvision weights. `rasterizer_backend` (auto, torch, numba)
    is how GaussianBeV composites (the projection lift has no rasterizer)."""
    model = ProjectionBeV(cfg) if cfg.lift == "projection" else GaussianBeV(cfg, rasterizer_backend)
    if backbone_weights is not None:
        backbone = model.backbone if isinstance(model, ProjectionBeV) else model.generator.backbone
        load_backbone_weights(backbone, backbone_weights)
    return model
