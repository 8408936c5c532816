"""What one rig calibration means for the network input, computed once per calibration.

As lift-splat-shoot builds its frustum once, the runtime plans each camera's resize/crop, adjusts
K and casts K and cam2ego to the graphs' float32 once per `Calib`; a frame then only decodes,
checks its image sizes and resizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..geometry.preprocess import ResizeCrop, normalize_bgr, plan_camera, resize_crop_image
from ..scene.scene_format import Calib


@dataclass(frozen=True)
class RigInput:
    """The deterministic runtime rule (`preprocess.plan_camera`: a model dir's `input.principal_row`, or the
    bottom-rows crop without one) applied to one calibration."""

    names: tuple[str, ...]
    sizes: tuple[tuple[int, int], ...]  # (width, height) of each camera's images
    plans: tuple[ResizeCrop, ...]
    k: np.ndarray  # (N, 3, 3) float32, K of the network input
    cam2ego: np.ndarray  # (N, 4, 4) float32
    input_hw: tuple[int, int]

    @classmethod
    def build(cls, calib: Calib, input_hw: tuple[int, int], principal_row: float | None = None) -> RigInput:
        sizes = tuple((c.width, c.height) for c in calib.cameras)
        plans = tuple(plan_camera(wh, float(c.K[1][2]), input_hw, principal_row)
                      for wh, c in zip(sizes, calib.cameras))
        k = np.stack([p.adjust_k(c.K) for p, c in zip(plans, calib.cameras)]).astype(np.float32)
        return cls(tuple(calib.names), sizes, plans, k, calib.cam2ego().astype(np.float32), tuple(input_hw))

    def check(self, images: list[np.ndarray]) -> None:
        """UserError naming the camera when an image is not what this calibration describes."""
        if len(images) != len(self.names):
            raise UserError(f"{len(images)} images for a rig of {len(self.names)} cameras ({', '.join(self.names)})")
        for img, name, (w, h) in zip(images, self.names, self.sizes):
            if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
                raise UserError(f"camera {name}: expected a BGR uint8 (H, W, 3) image, got {got}")
            if img.shape[:2] != (h, w):
                raise UserError(f"camera {name}: image is {img.shape[1]}x{img.shape[0]} but the calibration "
                                f"says {w}x{h}")

    def prepare(self, images: list[np.ndarray]) -> np.ndarray:
        """Network input (N, 3, H, W) float32 of one frame (ImageNet-normalised RGB)."""
        self.check(images)
        batch = np.empty((len(images), 3) + self.input_hw, dtype=np.float32)
        for i, (img, plan) in enumerate(zip(images, self.plans)):
            batch[i] = normalize_bgr(resize_crop_image(img, plan))
        return batch
