"""Training losses: L = L_sem + L_sem^early + lambda_depth L_depth (paper eq. 9).

L_sem (eq. 7) is Simple-BEV's / FIERY's: BCE on the segmentation logits (pos_weight 2.13, or one
per class: `ModelConfig.pos_weight`),
balanced MSE on sigmoid(centerness) and L1 on offsets over object pixels, balanced by learned
uncertainty weights (Kendall et al.) as in Simple-BEV:
  10 e^-w_seg L_bce + 0.5 w_seg + 0.5 e^-w_ctr L_ctr + 0.5 w_ctr + 0.5 e^-w_off L_off + 0.5 w_off.
The weights are parameters of this module: they go to the optimizer and into the checkpoint.
L_depth (eq. 8) = |log z - log z*| over feature pixels with known ground-truth depth.
Optionally (`ModelConfig.dice_weight`, not in the paper) a soft-Dice term per class: BCE scores each
cell alone, so under placement uncertainty a weighted 1-2 cell class is painted as a wide blob; Dice
scores the overlap of the whole mask, as IoU does. And optionally (`ModelConfig.depth_object_weight`)
a weight on eq. 8's pixels whose depth lands on a vehicle or a pedestrian: they are 13 % and 0.8 % of
the known pixels, and the plain mean let the depth head put a pedestrian's gaussians ~3.5 m behind it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

POS_WEIGHT = 2.13  # Simple-BEV's BCE positive weight
BCE_FACTOR = 10.0  # Simple-BEV scales the (uncertainty-weighted) segmentation loss by 10
MIN_DEPTH = 1e-3  # metres; predictions are clamped before the log


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over mask > 0 (weighted by mask); 0 (with a gradient path) when the mask is empty."""
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def bce_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
             pos_weight: float | tuple[float, ...] = POS_WEIGHT) -> torch.Tensor:
    """Per-pixel BCE over all classes, averaged over valid pixels (ignored pixels weigh 0).
    `pos_weight`: one for all classes, or one per class (channel)."""
    pw = torch.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
    if pw.ndim == 1:
        pw = pw.view(-1, 1, 1)
    per_pixel = F.binary_cross_entropy_with_logits(logits, target, reduction="none", pos_weight=pw)
    return masked_mean(per_pixel, valid)


def balanced_mse_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Simple-BEV's centerness loss: mean of the MSE over positives (> 0.5) and over negatives."""
    mse = (pred - target) ** 2
    pos = (target > 0.5).to(mse.dtype) * valid
    neg = (target < 0.5).to(mse.dtype) * valid
    return 0.5 * (masked_mean(mse, pos) + masked_mean(mse, neg))


def offset_loss(pred: torch.Tensor, target: torch.Tensor, object_mask: torch.Tensor) -> torch.Tensor:
    """L1 over the two offset components, averaged over object pixels."""
    return masked_mean((pred - target).abs().sum(dim=1, keepdim=True), object_mask)


def soft_dice_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Per class: 1 - (2 sum p g + eps) / (sum p + sum g + eps) over the batch's valid cells (B, K, H, W) -> (K,).
    Pooled over the batch so that frames without the class count as negatives, not as 0/0; eps = 1 cell."""
    p = torch.sigmoid(logits.float()) * valid
    g = target.float() * valid
    inter = (p * g).sum(dim=(0, 2, 3))
    return 1.0 - (2.0 * inter + eps) / (p.sum(dim=(0, 2, 3)) + g.sum(dim=(0, 2, 3)) + eps)


def depth_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 8: |log z - log z*| averaged over pixels whose ground-truth depth is known (> 0). `weight`
    (same shape, optional) scales each pixel's term; the mean stays over the known pixels, so a weight
    above 1 on a few pixels adds to their pull without taking from the others'."""
    known = target > 0
    diff = (torch.log(pred.clamp_min(MIN_DEPTH)) - torch.log(target.clamp_min(MIN_DEPTH))).abs()
    if weight is not None:
        diff = diff * weight.to(diff.dtype)
    return masked_mean(diff, known)


def depth_object_weights(depth_object: torch.Tensor, object_weight: tuple[float, ...]) -> torch.Tensor:
    """Per-pixel depth-loss weight: `object_weight[k]` where the ground-truth depth lands on a box of class k
    (`SceneDataset`'s depth_object), 1 elsewhere."""
    lut = torch.tensor((1.0, *object_weight), device=depth_object.device)  # index 0 = no object (-1)
    return lut[(depth_object.long() + 1).clamp(0, len(object_weight))]


class UncertaintyWeights(nn.Module):
    """Kendall et al.'s learned log-variances for one set of heads (seg, centerness, offset)."""

    def __init__(self) -> None:
        super().__init__()
        self.seg = nn.Parameter(torch.zeros(()))
        self.center = nn.Parameter(torch.zeros(()))
        self.offset = nn.Parameter(torch.zeros(()))

    def forward(self, l_bce: torch.Tensor, l_ctr: torch.Tensor, l_off: torch.Tensor) -> torch.Tensor:
        # Eq. 7 with lambda = the learned uncertainty factors (Simple-BEV's constants).
        return (BCE_FACTOR * torch.exp(-self.seg) * l_bce + 0.5 * self.seg
                + 0.5 * torch.exp(-self.center) * l_ctr + 0.5 * self.center
                + 0.5 * torch.exp(-self.offset) * l_off + 0.5 * self.offset)


class GaussianBeVLoss(nn.Module):
    """The training objective for a model output dict and a batch from `gaussianbev.data.dataset.collate`."""

    def __init__(self, early_supervision: bool = True, depth_supervision: bool = True, lambda_depth: float = 1.0,
                 object_channels: tuple[int, ...] = (0, 1), pos_weight: float | tuple[float, ...] = POS_WEIGHT,
                 dice_weight: tuple[float, ...] | None = None,
                 depth_object_weight: tuple[float, ...] | None = None) -> None:
        super().__init__()
        self.pos_weight = tuple(pos_weight) if isinstance(pos_weight, (tuple, list)) else float(pos_weight)
        self.dice_weight = tuple(float(w) for w in dice_weight) if dice_weight and any(dice_weight) else None
        ow = tuple(float(w) for w in depth_object_weight) if depth_object_weight else ()
        self.depth_object_weight = ow if any(w != 1.0 for w in ow) else None
        self.main = UncertaintyWeights()
        self.early = UncertaintyWeights() if early_supervision else None
        self.depth_supervision = depth_supervision
        self.lambda_depth = float(lambda_depth)
        self.object_channels = list(object_channels)

    @classmethod
    def from_config(cls, cfg) -> GaussianBeVLoss:
        """The loss of `cfg`. A projection lift (Simple-BEV baseline) has no depth head, so its depth term is off
        whatever `cfg.depth_supervision` says: `gbev train --lift projection` works with the presets as they are."""
        depth = cfg.depth_supervision and cfg.lift != "projection"
        return cls(cfg.early_supervision, depth, cfg.lambda_depth, pos_weight=tuple(cfg.pos_weight),
                   dice_weight=tuple(cfg.dice_weight), depth_object_weight=tuple(cfg.depth_object_weight))

    def semantic(self, seg, center, offset, batch, weights: UncertaintyWeights) -> tuple[torch.Tensor, dict]:
        """Eq. 7 for one set of heads; components returned detached for logging."""
        masks, valid = batch["masks"], batch["valid"]
        inst = batch["has_instance"].to(masks.dtype).view(-1, 1, 1, 1)
        valid_all = valid.amin(dim=1, keepdim=True)  # cells valid for every class
        objects = masks[:, self.object_channels].amax(dim=1, keepdim=True) * valid[:, self.object_channels].amin(
            dim=1, keepdim=True)
        l_bce = bce_loss(seg, masks, valid, self.pos_weight)
        l_ctr = balanced_mse_loss(torch.sigmoid(center), batch["center"], valid_all * inst)
        l_off = offset_loss(offset, batch["offset"], objects * inst)
        total = weights(l_bce, l_ctr, l_off)
        parts = {"bce": l_bce.detach(), "center": l_ctr.detach(), "offset": l_off.detach()}
        if self.dice_weight is not None:
            if len(self.dice_weight) != seg.shape[1]:
                raise ValueError(f"dice_weight has {len(self.dice_weight)} entries for {seg.shape[1]} classes")
            w = torch.tensor(self.dice_weight, device=seg.device)
            l_dice = (w * soft_dice_loss(seg, masks, valid)).sum()
            total = total + l_dice
            parts["dice"] = l_dice.detach()
        return total, parts

    def forward(self, out: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """(total loss, {component: float}) for logging."""
        total, parts = self.semantic(out["seg"], out["center"], out["offset"], batch, self.main)
        logs = {f"sem_{k}": v for k, v in parts.items()}
        logs["sem"] = total.detach()
        if self.early is not None:
            if "early_seg" not in out:
                raise ValueError("early supervision is enabled but the model returned no early_seg")
            early, parts = self.semantic(out["early_seg"], out["early_center"], out["early_offset"], batch, self.early)
            total = total + early
            logs.update({f"early_{k}": v for k, v in parts.items()})
            logs["early"] = early.detach()
        if self.depth_supervision:
            weight = None
            if self.depth_object_weight is not None:
                if "depth_object" not in batch:
                    raise ValueError("depth_object_weight is set but the batch has no depth_object map")
                weight = depth_object_weights(batch["depth_object"], self.depth_object_weight)
            l_depth = depth_loss(out["depth"], batch["depth"].to(out["depth"].dtype), weight)
            total = total + self.lambda_depth * l_depth  # eq. 9
            logs["depth"] = l_depth.detach()
        logs["total"] = total.detach()
        return total, {k: float(v) for k, v in logs.items()}
