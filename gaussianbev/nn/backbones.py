"""Image backbones by name, and strict loading of local torchvision ImageNet weights.

A backbone maps normalised images (N, 3, H, W) to (stride-8, stride-16) feature maps and exposes
`channels_s8`, `channels_s16` and `variant`. Weight files are checked against the full torchvision
architecture (built on the meta device, so free), then the stages the model uses are loaded.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from ..runtime.errors import UserError
from .efficientnet import VARIANTS as EFFICIENTNETS
from .efficientnet import EfficientNet
from .resnet import VARIANTS as RESNETS
from .resnet import ResNet

BACKBONES = tuple(EFFICIENTNETS) + tuple(RESNETS)


def build_backbone(name: str, full: bool = False) -> nn.Module:
    if name in EFFICIENTNETS:
        return EfficientNet(name, full=full)
    if name in RESNETS:
        return ResNet(name, full=full)
    raise ValueError(f"unknown backbone '{name}' (choose from {', '.join(BACKBONES)})")


def _first(keys: list[str], n: int = 5) -> str:
    shown = ", ".join(keys[:n])
    return f"{shown}, ... ({len(keys)} in all)" if len(keys) > n else shown


def load_backbone_weights(backbone: nn.Module, path: str | os.PathLike) -> None:
    """Load a torchvision-format state dict into `backbone`; UserError naming the file on mismatch.

    The file must hold exactly the torchvision model's keys (classifier included, as torchvision
    ships them); `num_batches_tracked` may be absent, as in torchvision's older files.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: backbone weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt or foreign files
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"{path}: not a readable torch state dict ({first[:200]})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise UserError(f"{path}: not a state dict (expected a dict of tensors as torchvision saves)")

    with torch.device("meta"):
        reference = type(backbone)(backbone.variant, full=True).state_dict()
    missing = [k for k in reference if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in reference]
    wrong = [
        f"{k} {tuple(state[k].shape)} vs {tuple(reference[k].shape)}"
        for k in reference
        if k in state and state[k].shape != reference[k].shape
    ]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys: {_first(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_first(unexpected)}")
        if wrong:
            parts.append(f"shape mismatches: {_first(wrong, 3)}")
        raise UserError(f"{path}: not torchvision {backbone.variant} weights; " + "; ".join(parts))

    own = backbone.state_dict()
    subset = {k: state.get(k, torch.zeros_like(own[k])) for k in own}  # absent counters start at 0
    backbone.load_state_dict(subset, strict=True)
