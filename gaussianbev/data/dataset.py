"""Training / evaluation samples from scene dirs: images, cameras and ground truth on the model grid.

Everything here is NumPy + OpenCV (torch only in `collate`), so DataLoader workers stay light and
the geometry is testable on its own. Augmentation (the paper's sec. 4: random scale, crop, flip of
the images and random translation / rotation of the BeV) is applied so that every camera pose,
intrinsic matrix, depth target and BeV raster of a sample describe the same, moved world:

- image resize + crop: each camera gets its own `plan_resize_crop`, K follows exactly;
- flip: mirrors the whole rig at once (images, K, cam2ego) and the BeV ground truth (y -> -y);
- BeV motion: a rigid ego-frame motion M left-multiplies every cam2ego and warps the ground truth;
- rig augmentation (off by default; `rig_augment.py`): cameras turned (images warped), moved (poses only),
  refocused (the resize / crop plan) and dropped (`collate`).
Randomness comes from one RNG per sample seeded with (seed, epoch, index): reproducible and
independent of worker count and order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

from ..runtime.errors import UserError
from ..runtime.geometry.bev_grid import BevGrid
from ..runtime.geometry.feature_grid import FEATURE_STRIDE, feature_cells, feature_centres, feature_size
from ..runtime.geometry.preprocess import ResizeCrop, apply_resize_crop, normalize_bgr, plan_resize_crop
from ..runtime.scene.frames import FrameSource, SceneFrames
from ..runtime.scene.gt_utils import (
    check_grid_compatible,
    ego_motion_2d,
    ego_motion_4x4,
    gt_grid,
    valid_mask,
    warp_gt,
)
from .rig_augment import CameraTurn, drop_cameras, jittered_poses

# Camera-frame mirror of x: with the image flipped horizontally the camera's x axis points left.
_FLIP_CAM_X = np.diag([-1.0, 1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Augmentation:
    """Ranges of the random augmentation (uniform); `none()` gives the deterministic validation path."""

    scale: tuple[float, float] = (0.9, 1.1)  # times the cover-resize factor
    crop_x: tuple[float, float] = (0.0, 1.0)  # horizontal crop placement (0.5 = centred)
    crop_y: tuple[float, float] = (0.5, 1.0)  # vertical placement (1 = keep the bottom rows)
    yaw_deg: float = 5.0  # BeV rotation in [-yaw, yaw]
    translate_m: float = 1.5  # BeV translation in [-t, t] along x and y
    flip_prob: float = 0.5  # mirror the rig and the BeV left <-> right
    # Rig augmentation (rig_augment.py: other rigs than the recorded one), off by default; per camera, uniform
    # in +-range:
    turn_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # yaw, pitch, roll; the image is warped (exact)
    shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, z (height) of the pose only (calibration noise)
    focal: float = 0.0  # focal length x (1 +- focal), on top of `scale`: the image is resized with it (exact)
    principal: float = 0.0  # principal point moved by +- this x the input size: the crop window moves (exact)
    min_cameras: int = 0  # camera dropout: each batch keeps a random count in [min_cameras, N]; 0 = all

    def __post_init__(self) -> None:
        for key in ("turn_deg", "shift_m"):  # JSON (checkpoints, config.json) gives lists
            value = tuple(float(v) for v in getattr(self, key))
            if len(value) != 3 or min(value) < 0:
                raise ValueError(f"Augmentation.{key} must be 3 non-negative ranges, got {getattr(self, key)}")
            object.__setattr__(self, key, value)
        if not 0 <= self.focal < 1 or not self.principal >= 0 or max(self.turn_deg) >= 45:
            raise ValueError(f"Augmentation: focal in [0, 1), principal >= 0 and turns below 45 deg, got "
                             f"focal {self.focal}, principal {self.principal}, turn_deg {self.turn_deg}")
        if not (isinstance(self.min_cameras, int) and self.min_cameras >= 0):
            raise ValueError(f"Augmentation.min_cameras must be an integer >= 0, got {self.min_cameras!r}")

    @classmethod
    def none(cls) -> Augmentation:
        return cls(scale=(1.0, 1.0), crop_x=(0.5, 0.5), crop_y=(1.0, 1.0), yaw_deg=0.0, translate_m=0.0, flip_prob=0.0)

    @property
    def is_identity(self) -> bool:
        return self == Augmentation.none()


@dataclass(frozen=True)
class RigAugment:
    """One sample's drawn augmentation: a resize/crop plan per camera, the flip and the BeV motion, and the
    rig augmentation's per-camera turns and shifts and camera dropout (None / 0 when off)."""

    plans: tuple[ResizeCrop, ...]
    flip: bool
    motion: np.ndarray  # 3x3 ego (x, y) -> augmented ego, including the flip's mirror
    turns_deg: np.ndarray | None = None  # (N, 3) yaw, pitch, roll per camera
    shifts_m: np.ndarray | None = None  # (N, 3) ego x, y, z per camera (the pose only)
    camera_order: np.ndarray | None = None  # (N,) a random order of the cameras ...
    camera_count: int = 0  # ... of which a batch keeps the first camera_count (its first sample's)

    def cam2ego(self, cam2ego: np.ndarray) -> np.ndarray:
        """Augmented poses (N, 4, 4): M c2e (F_cam when flipped); det stays +1 (two mirrors)."""
        out = ego_motion_4x4(self.motion)[None] @ cam2ego
        return out @ _FLIP_CAM_X if self.flip else out


def draw_augment(rng: np.random.Generator, src_sizes: list[tuple[int, int]], out_hw: tuple[int, int],
                 aug: Augmentation) -> RigAugment:
    """Draw one sample's augmentation; src_sizes are the cameras' (width, height)."""
    def u(lo_hi):
        lo, hi = lo_hi
        return float(lo) if lo == hi else float(rng.uniform(lo, hi))

    def box(ranges) -> np.ndarray | None:  # (n, 3) uniform in +-ranges; no draw when all are 0
        return rng.uniform(-1.0, 1.0, (n, 3)) * np.asarray(ranges) if max(ranges) > 0 else None

    n = len(src_sizes)
    # drawn in the order of the recipe before rig augmentation existed, so its samples stay the same
    resize = [(u(aug.scale), u(aug.crop_x), u(aug.crop_y)) for _ in src_sizes]
    flip = bool(aug.flip_prob > 0 and rng.random() < aug.flip_prob)
    yaw = np.deg2rad(u((-aug.yaw_deg, aug.yaw_deg)))
    tx, ty = u((-aug.translate_m, aug.translate_m)), u((-aug.translate_m, aug.translate_m))
    turns, shifts = box(aug.turn_deg), box(aug.shift_m)
    focal = rng.uniform(1 - aug.focal, 1 + aug.focal, n) if aug.focal > 0 else np.ones(n)
    principal = rng.uniform(-aug.principal, aug.principal, (n, 2)) if aug.principal > 0 else np.zeros((n, 2))
    order, count = None, 0
    if aug.min_cameras:
        order, count = rng.permutation(n), int(rng.integers(min(aug.min_cameras, n), n + 1))
    plans = []
    for wh, (scale, crop_x, crop_y), f, (px, py) in zip(src_sizes, resize, focal, principal):
        plan = plan_resize_crop(wh, out_hw, scale=scale * f, crop_x=crop_x, crop_y=crop_y)
        if px or py:  # the crop window moves against the principal point
            plan = replace(plan, crop_left=plan.crop_left - int(round(px * out_hw[1])),
                           crop_top=plan.crop_top - int(round(py * out_hw[0])))
        plans.append(plan)
    return RigAugment(tuple(plans), flip, ego_motion_2d(yaw, tx, ty, flip_y=flip), turns, shifts, order, count)


def flip_image_k(image: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror an image left-right; K' describes the camera with its x axis mirrored (u' = W - u)."""
    w = image.shape[1]
    k = np.array(k, dtype=np.float64)
    k[0, 1] = -k[0, 1]
    k[0, 2] = w - k[0, 2]
    return np.ascontiguousarray(image[:, ::-1]), k


def feature_rays(plan: ResizeCrop, flip: bool, feature_hw: tuple[int, int],
                 stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Source-image coordinates (u (W_F,), v (H_F,)) of the ray each feature pixel sees: the input pixel
    centre (stride c + stride/2, stride r + stride/2) mapped back through the flip and the resize/crop."""
    hf, wf = feature_hw
    u_in, v_in = feature_centres(wf, stride), feature_centres(hf, stride)
    if flip:
        u_in = plan.out_w - u_in
    return (u_in + plan.crop_left) / plan.scale_x, (v_in + plan.crop_top) / plan.scale_y


def depth_objects(depth: np.ndarray, u_src: np.ndarray, v_src: np.ndarray, K: np.ndarray, cam2ego: np.ndarray,
                  boxes: np.ndarray, classes: np.ndarray, margin: float = 0.15) -> np.ndarray:
    """Object class (0 vehicle, 1 pedestrian; -1 none or unknown depth) of the surface each feature pixel's
    ground-truth depth lands on: the back-projected point z K^-1 (u, v, 1), in the ego frame, inside a
    ground-truth box grown by `margin` metres (the point lies on the box's surface). Lets the depth loss
    weigh the few pixels that place the small objects' gaussians (`ModelConfig.depth_object_weight`)."""
    out = np.full(depth.shape, -1, dtype=np.int8)
    known = depth > 0
    if not known.any() or len(boxes) == 0:
        return out
    r, c = np.nonzero(known)
    z = depth[r, c].astype(np.float64)
    rays = np.linalg.solve(K, np.stack([u_src[c], v_src[r], np.ones_like(z)]))
    pts = cam2ego[:3, :3] @ (rays * z) + cam2ego[:3, 3:4]
    for box, cls in zip(np.asarray(boxes, np.float64), classes):
        x, y, z0, length, width, height, yaw = box
        dx, dy = pts[0] - x, pts[1] - y
        cy, sy = np.cos(yaw), np.sin(yaw)
        inside = ((np.abs(cy * dx + sy * dy) <= length / 2 + margin)
                  & (np.abs(-sy * dx + cy * dy) <= width / 2 + margin)
                  & (pts[2] >= z0 - margin) & (pts[2] <= z0 + height + margin))
        out[r[inside], c[inside]] = int(cls)
    return out


def sample_depth(depth: np.ndarray, plan: ResizeCrop, flip: bool, feature_hw: tuple[int, int],
                 stride: int, turn: CameraTurn | None = None) -> np.ndarray:
    """Ground-truth depth (H_F, W_F) at each feature pixel, 0 where unknown.

    A feature pixel (r, c) sees the ray through input pixel centre (stride c + stride/2, stride r +
    stride/2); that point is mapped back through the flip and the resize/crop plan (and, for a camera
    the rig augmentation turned, through the turn's homography, the depth following the ray) into the
    depth map (nearest, so metric depth is never blended across edges). Sparse (LiDAR-like) maps rarely
    have a value exactly there, so feature pixels left empty take the nearest surface (minimum
    depth) among the known depth pixels that fall inside them, as BEVDepth pools LiDAR depth.
    """
    hf, wf = feature_hw
    dh, dw = depth.shape
    sx, sy = dw / plan.src_w, dh / plan.src_h  # depth-map pixels per source-image pixel
    u_src, v_src = feature_rays(plan, flip, feature_hw, stride)
    if turn is None:
        cols, rows = np.floor(u_src * sx).astype(np.int64), np.floor(v_src * sy).astype(np.int64)
        ok_c, ok_r = (cols >= 0) & (cols < dw), (rows >= 0) & (rows < dh)
        out = depth[np.clip(rows, 0, dh - 1)][:, np.clip(cols, 0, dw - 1)].astype(np.float32)
        out[~ok_r] = 0.0
        out[:, ~ok_c] = 0.0
    else:  # the turned camera's feature rays, looked up in the old camera's depth map
        u_old, v_old, factor = turn.to_old(*np.meshgrid(u_src, v_src))
        with np.errstate(invalid="ignore"):
            cols = np.floor(np.nan_to_num(u_old * sx, nan=-1.0)).astype(np.int64)
            rows = np.floor(np.nan_to_num(v_old * sy, nan=-1.0)).astype(np.int64)
        ok = (cols >= 0) & (cols < dw) & (rows >= 0) & (rows < dh) & np.isfinite(factor)
        out = depth[np.clip(rows, 0, dh - 1), np.clip(cols, 0, dw - 1)].astype(np.float32) * np.nan_to_num(factor)
        out = np.where(ok, out, 0.0).astype(np.float32)
    out[~np.isfinite(out) | (out < 0)] = 0.0
    known = depth > 0
    if known.mean() < 0.5:  # sparse: pool the known pixels into the feature cells
        r_d, c_d = np.nonzero(known)
        z = depth[r_d, c_d].astype(np.float32)
        u_img, v_img = (c_d + 0.5) / sx, (r_d + 0.5) / sy
        if turn is not None:
            u_img, v_img, z = turn.from_old(u_img, v_img, z.astype(np.float64))
            z = np.where(z > 0, z, np.nan).astype(np.float32)
        u = u_img * plan.scale_x - plan.crop_left
        v = v_img * plan.scale_y - plan.crop_top
        if flip:
            u = plan.out_w - u
        fc, fr = feature_cells(u, stride), feature_cells(v, stride)
        keep = (fc >= 0) & (fc < wf) & (fr >= 0) & (fr < hf) & np.isfinite(z)
        pooled = np.full(hf * wf, np.inf, dtype=np.float32)
        np.minimum.at(pooled, fr[keep] * wf + fc[keep], z[keep])
        pooled = pooled.reshape(hf, wf)
        fill = (out <= 0) & np.isfinite(pooled)
        out[fill] = pooled[fill]
    return out


def open_frames(path: str | os.PathLike, grid: BevGrid, nuscenes_version: str = "v1.0-trainval",
                nuscenes_split: str | None = None) -> FrameSource:
    """Frames with ground truth: scene dirs (named `<scene>/<frame>` even for a single scene dir, the
    names training has always logged), or `nuscenes:/root` through the devkit (ground truth drawn
    directly on `grid`)."""
    from .nuscenes.adapter import is_nuscenes_spec

    if is_nuscenes_spec(path):
        from .nuscenes.adapter import NuScenesFrames

        return NuScenesFrames(path, version=nuscenes_version, split=nuscenes_split, grid=grid)
    return SceneFrames(path, require_gt=True, qualified=True)


class SceneDataset:
    """Frames with ground truth from scene dirs (or nuScenes, see `open_frames`), as NumPy sample dicts.

    Sample keys: images (N,3,H,W) float32 normalised; intrinsics (N,3,3) and cam2ego (N,4,4) float32;
    masks and valid (4,Hb,Wb) float32 (valid = 0 where a pixel is ignored: outside the ground truth,
    or a low-visibility object under `min_visibility`); center (1,Hb,Wb); offset (2,Hb,Wb);
    has_instance (scalar: centre / offset targets exist); depth (N,H_F,W_F) metres, 0 = unknown;
    depth_object (N,H_F,W_F) int8, the class of the box that depth lands on (0 vehicle, 1 pedestrian,
    -1 none); index (the frame's position in the dataset).
    """

    def __init__(self, path: str | os.PathLike, input_hw: tuple[int, int], grid: BevGrid,
                 augment: Augmentation | None = None, min_visibility: int = 0, seed: int = 0,
                 stride: int = FEATURE_STRIDE,
                 nuscenes_version: str = "v1.0-trainval", nuscenes_split: str | None = None,
                 frame_cache: str | os.PathLike | None = None):
        self.input_hw = (int(input_hw[0]), int(input_hw[1]))
        self.grid = grid
        self.augment = augment or Augmentation.none()
        self.min_visibility = int(min_visibility)
        self.seed = int(seed)
        self.epoch = 0
        self.stride = int(stride)
        if self.input_hw[0] % stride or self.input_hw[1] % stride:
            raise UserError(f"input size {self.input_hw} is not a multiple of the feature stride {stride}")
        self.feature_hw = (feature_size(self.input_hw[0], stride), feature_size(self.input_hw[1], stride))
        self.source = open_frames(path, grid, nuscenes_version, nuscenes_split)
        if len(self.source) == 0:
            raise UserError(f"{path}: no frames with ground truth (gt/<frame>.npz)")
        if frame_cache is not None:  # decoded images from a shared memmap after their first decode
            from .frame_cache import CachedFrames

            self.source = CachedFrames(self.source, frame_cache)
        # Every frame's calibration, deduplicated by identity: sources hand out one cached Calib per
        # scene (or per nuScenes sensor set), so this costs a lookup per frame, not a read.
        calibs = {id(c): c for c in map(self.source.calib, range(len(self.source)))}
        n_cams = {len(c.cameras) for c in calibs.values()}
        if len(n_cams) > 1:
            raise UserError(f"{path}: scene dirs have different camera counts {sorted(n_cams)}; they cannot be batched")
        self.num_cameras = n_cams.pop()
        if self.augment.min_cameras > self.num_cameras:
            raise UserError(f"{path}: camera dropout keeps at least {self.augment.min_cameras} cameras, "
                            f"but the frames have {self.num_cameras}")

    def __len__(self) -> int:
        return len(self.source)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def frame_name(self, index: int) -> str:
        return self.source.frame_ids[index]

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        calib = self.source.calib(index)
        gt_file = self.source.gt_where(index)
        gt = self.source.load_gt(index)
        images = self.source.load_images(index)
        cams = calib.cameras
        aug = draw_augment(self.rng(index), [(c.width, c.height) for c in cams], self.input_hw, self.augment)

        turns, true_c2e, told_c2e = jittered_poses(cams, aug.turns_deg, aug.shifts_m)
        out_imgs = np.empty((len(cams), 3) + self.input_hw, dtype=np.float32)
        ks = np.empty((len(cams), 3, 3), dtype=np.float64)
        for n, (img, cam, plan) in enumerate(zip(images, cams, aug.plans)):
            if turns[n] is not None:
                img = turns[n].warp(img)
            img, k = apply_resize_crop(img, cam.K, plan)
            if aug.flip:
                img, k = flip_image_k(img, k)
            out_imgs[n], ks[n] = normalize_bgr(img), k
        cam2ego = aug.cam2ego(told_c2e)

        depth = np.zeros((len(cams),) + self.feature_hw, dtype=np.float32)
        depth_obj = np.full(depth.shape, -1, dtype=np.int8)
        if "depth" in gt:
            if gt["depth"].ndim != 3 or gt["depth"].shape[0] != len(cams):
                raise UserError(f"{gt_file}: depth has shape {gt['depth'].shape}, expected ({len(cams)}, h, w)")
            boxes = gt.get("obj_box", np.zeros((0, 7)))
            classes = gt.get("obj_class", np.zeros(0, np.int8))
            for n, plan in enumerate(aug.plans):
                depth[n] = sample_depth(gt["depth"][n], plan, aug.flip, self.feature_hw, self.stride, turns[n])
                u_src, v_src = feature_rays(plan, aug.flip, self.feature_hw, self.stride)
                # source geometry (calibration K, the true - turned, not shifted - cam2ego): the boxes are
                # in the un-augmented ego frame
                depth_obj[n] = depth_objects(depth[n], u_src, v_src, cams[n].K, true_c2e[n], boxes, classes)

        bev = warp_gt(gt, self.grid, aug.motion, where=gt_file)
        hb, wb = self.grid.shape
        valid = valid_mask(bev, self.min_visibility, gt_file)
        has_instance = "center" in bev and "offset" in bev
        dropout = {} if aug.camera_order is None else {"camera_order": aug.camera_order.astype(np.int64),
                                                         "camera_count": np.int64(aug.camera_count)}
        return dropout | {
            "images": out_imgs,
            "intrinsics": ks.astype(np.float32),
            "cam2ego": cam2ego.astype(np.float32),
            "masks": (bev["masks"] > 0).astype(np.float32),
            "valid": valid.astype(np.float32),
            "center": (bev["center"][None] if has_instance else np.zeros((1, hb, wb))).astype(np.float32),
            "offset": (bev["offset"] if has_instance else np.zeros((2, hb, wb))).astype(np.float32),
            "has_instance": np.float32(has_instance),
            "depth": depth,
            "depth_object": depth_obj,
            "index": np.int64(index),
        }

    def check_grid(self) -> None:
        """Fail early (naming the file) if the first frame's ground truth cannot feed the model grid."""
        check_grid_compatible(gt_grid(self.source.load_gt(0)), self.grid, self.source.gt_where(0))


def collate(samples: list[dict[str, np.ndarray]]) -> dict:
    """Stack sample dicts into a batch of torch tensors (after camera dropout, when the samples drew one)."""
    import torch

    samples = drop_cameras(samples)
    return {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}
