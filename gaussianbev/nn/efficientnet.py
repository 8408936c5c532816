"""EfficientNet-B0..B4 with torchvision's exact module tree, so its ImageNet state dicts load strictly.

Structure (torchvision.models.efficientnet): `features.0` stem Conv-BN-SiLU (stride 2),
`features.1..7` the seven MBConv stages (each `features.S.B.block` = [expand 1x1] + depthwise +
SqueezeExcitation(fc1, fc2) + project 1x1), `features.8` the 1x1 head conv, `classifier.1` Linear.
Conv-Norm-Activation blocks are Sequentials (`.0` conv, `.1` BN), as in torchvision.

Only what the neck needs runs: the stride-8 output (end of `features.3`) and the stride-16 output
(end of `features.5`). With `full=False` the later stages are not even built (fewer parameters in
checkpoints); `full=True` builds the whole classifier, used to check a weights file's key set.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .precision import float32_region

# (expand_ratio, kernel, stride, in_channels, out_channels, num_layers) of B0, scaled per variant.
_B0_STAGES = (
    (1, 3, 1, 32, 16, 1),
    (6, 3, 2, 16, 24, 2),
    (6, 5, 2, 24, 40, 2),
    (6, 3, 2, 40, 80, 3),
    (6, 5, 1, 80, 112, 3),
    (6, 5, 2, 112, 192, 4),
    (6, 3, 1, 192, 320, 1),
)
# variant -> (width_mult, depth_mult, dropout); torchvision's values (B0-B4 use default BatchNorm2d).
VARIANTS = {
    "efficientnet_b0": (1.0, 1.0, 0.2),
    "efficientnet_b1": (1.0, 1.1, 0.2),
    "efficientnet_b2": (1.1, 1.2, 0.3),
    "efficientnet_b3": (1.2, 1.4, 0.3),
    "efficientnet_b4": (1.4, 1.8, 0.4),
}
STAGE_S8, STAGE_S16 = 3, 5  # indices into `features` whose outputs the neck uses


def make_divisible(v: float, divisor: int = 8) -> int:
    """Round channels to a multiple of 8, never more than 10 % down (torchvision/TF rule)."""
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class DepthwiseConv2d(nn.Conv2d):
    """A grouped conv that stays float32 under autocast: oneDNN's bfloat16 backward of strided
    depthwise convs measured 4x slower than float32 here (121 vs 26-33 ms per step), and these convs
    are memory-bound, so bfloat16 saves nothing on them. Same parameters and state-dict keys."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ctx, (x,) = float32_region(x)
        with ctx:
            return super().forward(x)


def conv_bn_act(cin: int, cout: int, k: int, stride: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
    """torchvision's Conv2dNormActivation: conv (no bias) `.0`, BN `.1`, SiLU `.2`."""
    conv = DepthwiseConv2d if groups > 1 else nn.Conv2d
    layers: list[nn.Module] = [
        conv(cin, cout, k, stride, (k - 1) // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
    ]
    if act:
        layers.append(nn.SiLU(inplace=True))
    return nn.Sequential(*layers)


class SqueezeExcitation(nn.Module):
    def __init__(self, channels: int, squeeze: int) -> None:
        super().__init__()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(channels, squeeze, 1)
        self.fc2 = nn.Conv2d(squeeze, channels, 1)
        self.activation = nn.SiLU(inplace=True)
        self.scale_activation = nn.Sigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.scale_activation(self.fc2(self.activation(self.fc1(self.avgpool(x)))))
        return x * s


class StochasticDepth(nn.Module):
    """Drops the whole residual branch per sample while training ("row" mode); identity at eval."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.empty((x.shape[0],) + (1,) * (x.dim() - 1), dtype=x.dtype, device=x.device).bernoulli_(keep)
        return x * mask / keep


class MBConv(nn.Module):
    def __init__(self, expand: int, k: int, stride: int, cin: int, cout: int, sd_prob: float) -> None:
        super().__init__()
        self.use_res_connect = stride == 1 and cin == cout
        hidden = make_divisible(cin * expand)
        layers: list[nn.Module] = []
        if hidden != cin:
            layers.append(conv_bn_act(cin, hidden, 1))
        layers.append(conv_bn_act(hidden, hidden, k, stride, groups=hidden))
        layers.append(SqueezeExcitation(hidden, max(1, cin // 4)))
        layers.append(conv_bn_act(hidden, cout, 1, act=False))
        self.block = nn.Sequential(*layers)
        self.stochastic_depth = StochasticDepth(sd_prob)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        if self.use_res_connect:
            y = self.stochastic_depth(y) + x
        return y


class EfficientNet(nn.Module):
    """EfficientNet feature extractor returning (stride-8, stride-16) maps."""

    def __init__(self, variant: str = "efficientnet_b0", full: bool = False,
                 stochastic_depth_prob: float = 0.2) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown EfficientNet variant '{variant}' (choose from {', '.join(VARIANTS)})")
        self.variant = variant
        width, depth, dropout = VARIANTS[variant]
        stages = [
            (e, k, s, make_divisible(ci * width), make_divisible(co * width), math.ceil(n * depth))
            for e, k, s, ci, co, n in _B0_STAGES
        ]
        total_blocks = sum(st[-1] for st in stages)
        layers: list[nn.Module] = [conv_bn_act(3, stages[0][3], 3, stride=2)]
        block_id = 0
        n_stages = len(stages) if full else STAGE_S16
        for e, k, s, ci, co, n in stages[:n_stages]:
            blocks = []
            for i in range(n):
                sd = stochastic_depth_prob * block_id / total_blocks
                blocks.append(MBConv(e, k, s if i == 0 else 1, ci if i == 0 else co, co, sd))
                block_id += 1
            layers.append(nn.Sequential(*blocks))
        if full:
            last_in = stages[-1][4]
            layers.append(conv_bn_act(last_in, 4 * last_in, 1))
        self.features = nn.Sequential(*layers)
        if full:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.classifier = nn.Sequential(nn.Dropout(p=dropout, inplace=True), nn.Linear(4 * stages[-1][4], 1000))
        self.channels_s8 = stages[STAGE_S8 - 1][4]
        self.channels_s16 = stages[STAGE_S16 - 1][4]
        self._init_weights()

    def _init_weights(self) -> None:
        # torchvision's initialisation, for training from scratch.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                r = 1.0 / math.sqrt(m.out_features)
                nn.init.uniform_(m.weight, -r, r)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f8 = x
        for i in range(STAGE_S16 + 1):
            x = self.features[i](x)
            if i == STAGE_S8:
                f8 = x
        return f8, x
