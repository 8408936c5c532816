"""Ground truth on the model's BeV grid: exact crops and rigid ego-frame warps (NumPy + OpenCV).

The synthetic world writes ground truth on a large grid (+-50 m); a model may cover a smaller one
at the same resolution (the tiny preset: +-25 m). Evaluation crops exactly; training augmentation
warps with a rigid ego motion (rotation, translation, optional mirror of y). Both return the
arrays on the destination grid plus `inside`, the cells whose source lies inside the ground truth
(cells warped in from outside are unknown, to be ignored, not negatives).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import ParameterError, UserError
from ..geometry.bev_grid import CLASSES, OBJECT_CLASSES, BevGrid

# Arrays that live on the BeV grid, by how they are resampled.
_NEAREST_2D = ("visibility", "instance")


def visibility_valid_mask(visibility: np.ndarray, min_visibility: int, classes=CLASSES) -> np.ndarray:
    """(C, H, W) bool: True where a pixel counts for that class (False = ignored).

    `visibility` holds the nuScenes token (1..4, 0 = no object) of the object covering each cell;
    with min_visibility = 2 ("visibility > 40 %") cells of token-1 objects are ignored for the
    object classes (vehicle, pedestrian) only; map classes are never affected.
    """
    visibility = np.asarray(visibility)
    if visibility.ndim != 2:
        raise ValueError(f"visibility map must be (H, W), got shape {visibility.shape}")
    valid = np.ones((len(classes),) + visibility.shape, dtype=bool)
    if min_visibility > 1:
        low = (visibility >= 1) & (visibility < min_visibility)
        for c, name in enumerate(classes):
            if name in OBJECT_CLASSES:
                valid[c] = ~low
    return valid


def gt_grid(gt: dict[str, np.ndarray]) -> BevGrid:
    return BevGrid.from_array(gt["grid"])


def check_grid_compatible(src: BevGrid, dst: BevGrid, where: str = "ground truth") -> tuple[slice, slice]:
    """The rows/columns of `src` that `dst` covers; UserError unless `dst` is an exact crop of `src`."""
    crop = dst.crop_of(src)
    if crop is None:
        raise UserError(
            f"{where}: the model's BeV grid {dst.to_dict()} is not an exact crop of the ground-truth grid "
            f"{src.to_dict()} (same resolution, cell-aligned, inside it)"
        )
    return crop


def crop_gt(gt: dict[str, np.ndarray], dst: BevGrid, where: str = "ground truth") -> dict[str, np.ndarray]:
    """Grid arrays of `gt` cropped to `dst` (exactly, by slicing), with `inside` all True."""
    src = gt_grid(gt)
    rows, cols = check_grid_compatible(src, dst, where)
    out: dict[str, np.ndarray] = {"grid": dst.as_array(), "inside": np.ones(dst.shape, dtype=bool)}
    for key in ("masks", "offset"):
        if key in gt:
            out[key] = gt[key][:, rows, cols]
    for key in _NEAREST_2D + ("center",):
        if key in gt:
            out[key] = gt[key][rows, cols]
    return out


def valid_mask(gt_on_grid: dict[str, np.ndarray], min_visibility: int, where: str) -> np.ndarray:
    """(4, H, W) bool, True where a pixel counts: inside the ground truth and not a low-visibility object.

    The one definition training targets, torch evaluation and runtime evaluation share, so their IoU
    figures ignore the same pixels. `gt_on_grid` is the ground truth already on the model grid
    (`crop_gt` / `warp_gt`, with `inside`); `where` names it in the error when min_visibility > 1
    needs a 'visibility' map that is absent.
    """
    inside = np.asarray(gt_on_grid["inside"], dtype=bool)
    valid = np.broadcast_to(inside[None], (len(CLASSES),) + inside.shape).copy()
    if min_visibility > 1:
        if "visibility" not in gt_on_grid:
            raise ParameterError("min_visibility",
                                 f"{where}: no 'visibility' map, needed for {{name}} {min_visibility}")
        valid &= visibility_valid_mask(gt_on_grid["visibility"], min_visibility)
    return valid


def ego_motion_2d(yaw: float = 0.0, tx: float = 0.0, ty: float = 0.0, flip_y: bool = False) -> np.ndarray:
    """3x3 homogeneous map of ego (x, y) points to the augmented ego frame: p' = R (F p) + t.

    F mirrors y (left <-> right) when flip_y; R rotates by `yaw` about +z; t translates.
    """
    f = np.diag([1.0, -1.0 if flip_y else 1.0, 1.0])
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.array([[c, -s, tx], [s, c, ty], [0.0, 0.0, 1.0]])
    return m @ f


def ego_motion_4x4(m2: np.ndarray) -> np.ndarray:
    """The 3D ego-frame transform (z unchanged) of a 2D ego motion from `ego_motion_2d`."""
    t = np.eye(4)
    t[:2, :2] = m2[:2, :2]
    t[:2, 3] = m2[:2, 2]
    return t


def warp_gt(gt: dict[str, np.ndarray], dst: BevGrid, motion: np.ndarray | None = None,
            where: str = "ground truth") -> dict[str, np.ndarray]:
    """Grid arrays of `gt` expressed in the ego frame moved by `motion` (3x3, from `ego_motion_2d`).

    Each destination cell centre p' is pulled from the source at p = motion^-1 p'. Masks, visibility
    and instance ids use the nearest cell; the centre heatmap is bilinear; offset vectors (row, col)
    are taken from the nearest cell and turned by the motion's linear part (cells are square, and
    (row, col) displacements are (-x, -y) / res, so they transform exactly like ego (x, y)).
    """
    if motion is None or np.allclose(motion, np.eye(3)):
        return crop_gt(gt, dst, where)
    src = gt_grid(gt)
    if abs(src.resolution - dst.resolution) > 1e-9:
        raise UserError(f"{where}: ground-truth resolution {src.resolution} m differs from the model's "
                        f"{dst.resolution} m")
    xs, ys = dst.cell_centers()
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    inv = np.linalg.inv(motion)
    px = inv[0, 0] * xx + inv[0, 1] * yy + inv[0, 2]
    py = inv[1, 0] * xx + inv[1, 1] * yy + inv[1, 2]
    uv = src.to_pixels(np.stack([px, py], axis=-1))  # continuous (col, row) in the source grid
    col, row = np.floor(uv[..., 0]).astype(np.int64), np.floor(uv[..., 1]).astype(np.int64)
    inside = (row >= 0) & (row < src.height) & (col >= 0) & (col < src.width)
    r, c = np.clip(row, 0, src.height - 1), np.clip(col, 0, src.width - 1)
    out: dict[str, np.ndarray] = {"grid": dst.as_array(), "inside": inside}
    if "masks" in gt:
        out["masks"] = np.where(inside[None], gt["masks"][:, r, c], 0).astype(gt["masks"].dtype)
    for key in _NEAREST_2D:
        if key in gt:
            out[key] = np.where(inside, gt[key][r, c], 0).astype(gt[key].dtype)
    if "center" in gt:
        # cv2.remap puts pixel centres at integer coordinates: continuous (u, v) -> (u - 0.5, v - 0.5).
        mx = (uv[..., 0] - 0.5).astype(np.float32)
        my = (uv[..., 1] - 0.5).astype(np.float32)
        out["center"] = cv2.remap(gt["center"].astype(np.float32), mx, my, cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    if "offset" in gt:
        o = gt["offset"][:, r, c].astype(np.float64)
        lin = motion[:2, :2]
        rotated = np.einsum("ij,jhw->ihw", lin, o)
        out["offset"] = np.where(inside[None], rotated, 0.0).astype(np.float32)
    return out
