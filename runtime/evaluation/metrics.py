"""BeV segmentation IoU, accumulated over a whole split (the PointBeV / Simple-BEV / CVT protocol).

Intersection and union are summed over every pixel of every frame before dividing, so large and
small frames weigh by their pixels, not per batch. Ignored pixels (low-visibility objects, cells
outside the ground truth) count neither as positives nor as negatives. NumPy only, so the torch
training evaluation and the torch-free runtime evaluation share this one implementation.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry.bev_grid import CLASSES, check_threshold


class IoUAccumulator:
    """Per-class intersection / union / counts summed over all updates."""

    def __init__(self, classes=CLASSES, threshold: float = 0.5):
        self.classes = tuple(classes)
        self.threshold = check_threshold(threshold)
        self.logit_threshold = math.log(threshold / (1.0 - threshold))
        n = len(self.classes)
        self.intersection = np.zeros(n, dtype=np.int64)
        self.union = np.zeros(n, dtype=np.int64)
        self.gt_pixels = np.zeros(n, dtype=np.int64)
        self.pred_pixels = np.zeros(n, dtype=np.int64)
        self.frames = 0

    def update(self, scores: np.ndarray, gt_masks: np.ndarray, valid: np.ndarray | None = None,
               logits: bool = False) -> None:
        """Add frames: scores (C,H,W) or (B,C,H,W) probabilities (or logits with logits=True).

        gt_masks has the same shape (any dtype, nonzero = positive); valid is (H,W), (C,H,W) or the
        batched forms, True (nonzero) where a pixel counts: the polarity of `gt_utils.valid_mask` and
        of the training batches' "valid", so no caller flips it.
        """
        scores = np.asarray(scores)
        gt = np.asarray(gt_masks)
        if scores.ndim == 3:
            scores, gt = scores[None], gt[None]
            if valid is not None:
                valid = np.asarray(valid)[None]
        if scores.ndim != 4 or scores.shape[1] != len(self.classes):
            raise ValueError(f"scores must be (B, {len(self.classes)}, H, W), got {scores.shape}")
        if gt.shape != scores.shape:
            raise ValueError(f"ground truth shape {gt.shape} does not match predictions {scores.shape}")
        pred = scores > (self.logit_threshold if logits else self.threshold)
        gt = gt > 0
        if valid is None:
            valid = np.ones_like(gt)
        else:
            valid = np.asarray(valid) != 0  # bool, or the training batches' float 0/1 ("valid")
            if valid.ndim == 3:  # (B, H, W): same pixels for every class
                valid = valid[:, None]
            valid = np.broadcast_to(valid, gt.shape)
        pred &= valid
        gt &= valid
        self.intersection += (pred & gt).sum(axis=(0, 2, 3))
        self.union += (pred | gt).sum(axis=(0, 2, 3))
        self.gt_pixels += gt.sum(axis=(0, 2, 3))
        self.pred_pixels += pred.sum(axis=(0, 2, 3))
        self.frames += scores.shape[0]

    def iou(self) -> dict[str, float]:
        """Class -> IoU in percent (NaN where a class never occurs in ground truth nor prediction)."""
        out = {}
        for c, name in enumerate(self.classes):
            u = int(self.union[c])
            out[name] = 100.0 * int(self.intersection[c]) / u if u else float("nan")
        return out

    def result(self) -> dict:
        """IoU per class (percent), their mean over defined classes, and the raw counts."""
        iou = self.iou()
        defined = [v for v in iou.values() if not math.isnan(v)]
        return {
            "iou": iou,
            "mean_iou": float(np.mean(defined)) if defined else float("nan"),
            "threshold": self.threshold,
            "frames": self.frames,
            "counts": {
                name: {
                    "intersection": int(self.intersection[c]),
                    "union": int(self.union[c]),
                    "gt_pixels": int(self.gt_pixels[c]),
                    "pred_pixels": int(self.pred_pixels[c]),
                }
                for c, name in enumerate(self.classes)
            },
        }

    def merge(self, other: IoUAccumulator) -> None:
        """Add another accumulator's counts (e.g. from another process of a distributed run)."""
        if other.classes != self.classes or other.threshold != self.threshold:
            raise ValueError("cannot merge IoU accumulators with different classes or thresholds")
        self.intersection += other.intersection
        self.union += other.union
        self.gt_pixels += other.gt_pixels
        self.pred_pixels += other.pred_pixels
        self.frames += other.frames

    def counts_array(self) -> np.ndarray:
        """(5, C) int64 counts (intersection, union, gt, pred, frames) for an all-reduce."""
        frames = np.full(len(self.classes), self.frames, dtype=np.int64)
        return np.stack([self.intersection, self.union, self.gt_pixels, self.pred_pixels, frames])

    def load_counts_array(self, a: np.ndarray) -> None:
        a = np.asarray(a, dtype=np.int64)
        self.intersection, self.union, self.gt_pixels, self.pred_pixels = (a[i].copy() for i in range(4))
        self.frames = int(a[4, 0])
