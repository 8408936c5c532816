"""Image resize / crop / normalisation with the intrinsics updated exactly.

Training (with random scale and crop) and the runtime (deterministic) both go through
`plan_resize_crop` + `apply_resize_crop`, so the K a model sees always matches its pixels.
Pixel convention: pixel j spans [j, j+1); cv2.resize maps centres consistently with it, so a
resize scales K's rows by the actual size ratio and a crop subtracts its offset from (cx, cy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ResizeCrop:
    resized_w: int
    resized_h: int
    crop_left: int
    crop_top: int
    out_w: int
    out_h: int
    src_w: int
    src_h: int

    @property
    def scale_x(self) -> float:
        return self.resized_w / self.src_w

    @property
    def scale_y(self) -> float:
        return self.resized_h / self.src_h

    def adjust_k(self, k: np.ndarray) -> np.ndarray:
        k = np.array(k, dtype=np.float64)
        k[0] *= self.scale_x
        k[1] *= self.scale_y
        k[0, 2] -= self.crop_left
        k[1, 2] -= self.crop_top
        return k


def plan_resize_crop(
    src_wh: tuple[int, int],
    out_hw: tuple[int, int],
    scale: float = 1.0,
    crop_x: float = 0.5,
    crop_y: float = 1.0,
) -> ResizeCrop:
    """Resize so the output is covered (times `scale`), then crop.

    crop_x / crop_y in [0, 1] place the crop window: 0.5 centres horizontally, crop_y = 1 keeps
    the bottom rows (drops sky, the CVT / PointBeV rule: 400x225 -> 480x270 -> drop 46 top rows).
    """
    src_w, src_h = src_wh
    out_h, out_w = out_hw
    base = max(out_h / src_h, out_w / src_w) * scale
    rw, rh = max(1, int(round(src_w * base))), max(1, int(round(src_h * base)))
    left = int(round((rw - out_w) * crop_x))
    top = int(round((rh - out_h) * crop_y))
    return ResizeCrop(rw, rh, left, top, out_w, out_h, src_w, src_h)


def plan_camera(src_wh: tuple[int, int], cy: float, out_hw: tuple[int, int],
                principal_row: float | None = None) -> ResizeCrop:
    """The runtime's plan for one camera whose principal point is at row `cy` of its image.

    Without `principal_row`: `plan_resize_crop`'s defaults (cover, centre, keep the bottom rows). With it
    (a model dir's `input.principal_row`): the same resize, and the window placed vertically so the
    principal point lands on that row of the network input (rounded half up, kept inside the image). Why:
    on 4:3 sensors the bottom-rows crop put the horizon 22 rows from the top, against 38-56 in training,
    and lost 8.7 vehicle IoU; matched, 4.1, of which the rest is their resolution (docs/rigs.md). A camera
    of the training rig's shape, whose principal row that is, gets the bottom-rows crop exactly.
    """
    plan = plan_resize_crop(src_wh, out_hw)
    if principal_row is None:
        return plan
    top = math.floor(cy * plan.scale_y - principal_row + 0.5)
    return replace(plan, crop_top=min(max(top, 0), max(plan.resized_h - plan.out_h, 0)))


def apply_resize_crop(image: np.ndarray, k: np.ndarray, plan: ResizeCrop) -> tuple[np.ndarray, np.ndarray]:
    """Resized and cropped image (zero padding where the window leaves the image) and its K."""
    return resize_crop_image(image, plan), plan.adjust_k(k)


def resize_crop_image(image: np.ndarray, plan: ResizeCrop) -> np.ndarray:
    """The image half of `apply_resize_crop` (a rig's K is adjusted once per calibration: `rig.RigInput`)."""
    if image.shape[:2] != (plan.src_h, plan.src_w):
        raise ValueError(f"image {image.shape[:2]} does not match plan source {(plan.src_h, plan.src_w)}")
    if (plan.resized_w, plan.resized_h) != (plan.src_w, plan.src_h):
        image = cv2.resize(image, (plan.resized_w, plan.resized_h), interpolation=cv2.INTER_LINEAR)
    out = np.zeros((plan.out_h, plan.out_w) + image.shape[2:], dtype=image.dtype)
    x0, y0 = plan.crop_left, plan.crop_top
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + plan.out_w, plan.resized_w), min(y0 + plan.out_h, plan.resized_h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


def normalize_bgr(image: np.ndarray) -> np.ndarray:
    """BGR uint8 (H, W, 3) -> RGB float32 (3, H, W) with ImageNet mean/std."""
    rgb = image[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    rgb -= np.asarray(IMAGENET_MEAN_RGB, dtype=np.float32)
    rgb /= np.asarray(IMAGENET_STD_RGB, dtype=np.float32)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def prepare_frame(
    images: list[np.ndarray], intrinsics: np.ndarray, out_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic inference preprocessing of one rig frame -> (N, 3, H, W) float32 and (N, 3, 3) K."""
    batch = np.empty((len(images), 3) + tuple(out_hw), dtype=np.float32)
    ks = np.empty((len(images), 3, 3), dtype=np.float64)
    for i, (img, k) in enumerate(zip(images, intrinsics)):
        plan = plan_resize_crop((img.shape[1], img.shape[0]), out_hw)
        out, ks[i] = apply_resize_crop(img, k, plan)
        batch[i] = normalize_bgr(out)
    return batch, ks
