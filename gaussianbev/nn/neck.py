"""Simple-BEV's image neck: fuse the stride-16 and stride-8 backbone maps into one stride-8 map F.

As Simple-BEV's `UpsamplingConcat` + `depth_layer`: upsample stride 16 by 2 (bilinear, corners
aligned), concatenate with stride 8, two conv3x3-InstanceNorm-ReLU, then a 1x1 conv to C_F.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SimpleBevNeck(nn.Module):
    def __init__(self, c_s8: int, c_s16: int, hidden: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(c_s8 + c_s16, hidden, 3, padding=1, bias=False),
            nn.InstanceNorm2d(hidden),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1, bias=False),
            nn.InstanceNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(hidden, out_channels, 1)

    def forward(self, f8: torch.Tensor, f16: torch.Tensor) -> torch.Tensor:
        # Resize to f8's size (not a blind x2) so odd stride-8 sizes work, e.g. 14x30 -> 7x15 -> 14x30.
        up = F.interpolate(f16, size=f8.shape[-2:], mode="bilinear", align_corners=True)
        return self.out(self.conv(torch.cat([f8, up], dim=1)))
