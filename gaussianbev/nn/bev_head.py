"""BeV backbone (LSS's BevEncode) and Simple-BEV's segmentation / centerness / offset heads.

BeV map (B, C, H_B, W_B) -> segmentation logits (B, n_classes, H_B, W_B), centerness logits
(B, 1, ...), offsets (B, 2, ...). Any H_B, W_B works: upsampling goes to the skip's exact size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ModelConfig
from .resnet import BasicBlock, make_layer


def _conv_bn_relu(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class BevEncode(nn.Module):
    """LSS BevEncode with width w (LSS: w = 64): 7x7/2 stem, ResNet-18 layer1-3 (w, 2w, 4w), up x4 +
    concat layer1 -> 2 x conv3x3-BN-ReLU (4w), up x2 -> conv3x3-BN-ReLU (2w). Output: 2w channels.

    `fine_skip` adds conv3x3-BN-ReLU-conv1x1 of the input itself (full resolution) to the output; the 1x1
    starts at zero so the encoder starts as LSS's (ModelConfig.bev_fine_skip)."""

    def __init__(self, cin: int, w: int = 64, fine_skip: bool = False) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = make_layer(BasicBlock, w, w, 2, 1)
        self.layer2 = make_layer(BasicBlock, w, 2 * w, 2, 2)
        self.layer3 = make_layer(BasicBlock, 2 * w, 4 * w, 2, 2)
        self.up1 = nn.Sequential(*_conv_bn_relu(4 * w + w, 4 * w), *_conv_bn_relu(4 * w, 4 * w))
        self.up2 = nn.Sequential(*_conv_bn_relu(4 * w, 2 * w))
        self.out_channels = 2 * w
        self.fine = None
        if fine_skip:
            self.fine = nn.Sequential(*_conv_bn_relu(cin, 2 * w), nn.Conv2d(2 * w, 2 * w, 1))
            nn.init.zeros_(self.fine[-1].weight)
            nn.init.zeros_(self.fine[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        fine = self.fine(x) if self.fine is not None else None
        x1 = self.layer1(self.relu(self.bn1(self.conv1(x))))
        x = self.layer3(self.layer2(x1))
        x = F.interpolate(x, size=x1.shape[-2:], mode="bilinear", align_corners=True)  # LSS: x4
        x = self.up1(torch.cat([x1, x], dim=1))
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)  # LSS: x2
        x = self.up2(x)
        return x if fine is None else x + fine


def zero_started(model: nn.Module) -> tuple[str, ...]:
    """State-dict prefixes of the branches that start at zero (BevEncode's fine skip): a fine-tune may add
    them to a checkpoint that lacks them (`checkpoint.load_weights`'s new_modules)."""
    return tuple(f"{name}.fine." for name, m in model.named_modules()
                 if isinstance(m, BevEncode) and m.fine is not None)


def _simple_bev_head(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cin, 3, padding=1, bias=False),
        nn.InstanceNorm2d(cin),
        nn.ReLU(inplace=True),
        nn.Conv2d(cin, cout, 1),
    )


class SimpleBevHeads(nn.Module):
    """Simple-BEV's three heads, each conv3x3-InstanceNorm-ReLU-conv1x1; all outputs are raw logits."""

    def __init__(self, cin: int, n_classes: int) -> None:
        super().__init__()
        self.segmentation = _simple_bev_head(cin, n_classes)
        self.center = _simple_bev_head(cin, 1)
        self.offset = _simple_bev_head(cin, 2)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.segmentation(x), self.center(x), self.offset(x)


class BevHead(nn.Module):
    """BevEncode + heads; with `cfg.bev_backbone=False` (Table 4) the heads sit on the BeV map itself."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = BevEncode(cfg.embed_dim, cfg.bev_width, cfg.bev_fine_skip) if cfg.bev_backbone else None
        cin = self.encoder.out_channels if self.encoder is not None else cfg.embed_dim
        self.heads = SimpleBevHeads(cin, len(cfg.classes))

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.encoder(bev) if self.encoder is not None else bev
        return self.heads(x)
