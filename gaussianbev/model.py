"""GaussianBeV: generator -> BeV rasterizer -> BeV backbone + heads (paper Fig. 2), plus early heads.

The generator runs once over all B*N images; each sample's gaussians are rasterized on their own.
The exporter wraps `model.generator` (see `generator.GeneratorExport`) and `model.bev_head` separately.
"""

from __future__ import annotations

import os

import torch
from torch import nn

from .backbones import load_backbone_weights
from .bev_head import BevHead, SimpleBevHeads
from .config import ModelConfig
from .generator import GaussianGenerator
from .rasterizer import rasterize_bev


class GaussianBeV(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.bev
        self.generator = GaussianGenerator(cfg)
        self.bev_head = BevHead(cfg)
        # Early supervision (Sec. 3.4): the same Simple-BEV heads straight on the rasterizer output.
        self.early_heads = SimpleBevHeads(cfg.embed_dim, len(cfg.classes)) if cfg.early_supervision else None

    def forward(self, images: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor) -> dict[str, torch.Tensor]:
        """images (B, N, 3, H, W) normalised, K (B, N, 3, 3) in input pixels, cam2ego (B, N, 4, 4)."""
        b, n = images.shape[:2]
        gaussians, depth = self.generator(images.flatten(0, 1), k.flatten(0, 1), cam2ego.flatten(0, 1))
        per_sample = gaussians.positions.shape[0] // b  # (camera, row, column) order keeps samples contiguous
        bev = torch.stack(
            [rasterize_bev(*(t[i * per_sample:(i + 1) * per_sample] for t in gaussians), self.grid) for i in range(b)]
        )
        seg, center, offset = self.bev_head(bev)
        out = {"seg": seg, "center": center, "offset": offset,
               "depth": depth.reshape(b, n, *depth.shape[-2:]), "bev": bev}
        if self.early_heads is not None:
            out["early_seg"], out["early_center"], out["early_offset"] = self.early_heads(bev)
        return out


def build_model(cfg: ModelConfig, backbone_weights: str | os.PathLike | None = None) -> GaussianBeV:
    """The model for `cfg`; optionally with the image backbone initialised from torchvision weights."""
    model = GaussianBeV(cfg)
    if backbone_weights is not None:
        load_backbone_weights(model.generator.backbone, backbone_weights)
    return model
