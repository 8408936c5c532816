"""A PNG a person can look at: a frame's six camera images beside its coloured BeV ground truth."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from gaussianbev.runtime.engine.visualize import CLASS_COLORS, camera_mosaic, colorize_bev, side_by_side
from gaussianbev.runtime.fileio import write_image
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.geometry.transforms import invert_pose, project_points
from gaussianbev.runtime.scene.scene_format import Camera, SceneDir, SceneFormatError

from .world import box_corners_3d

_BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def draw_boxes(image: np.ndarray, cam: Camera, boxes: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Wireframes of (K, 7) ego-frame boxes projected with the calibration (a geometry check by eye)."""
    out = image.copy()
    ego2cam = invert_pose(cam.cam2ego)
    for box, cls in zip(boxes, classes):
        corners = box_corners_3d(np.asarray(box, np.float64))
        uv, z = project_points(cam.K, ego2cam, corners)
        if np.any(z < 0.5):
            continue
        color = CLASS_COLORS["vehicle" if cls == 0 else "pedestrian"]
        for a, b in _BOX_EDGES:
            p, q = np.round((uv[[a, b]] - 0.5) * 16).astype(np.int32)  # cv2 pixel centres are integers
            cv2.line(out, tuple(p), tuple(q), color, 1, cv2.LINE_AA, 4)
    return out


def preview_frame(scene_dir: str | os.PathLike, frame_id: str | None = None, boxes: bool = False,
                  bev_scale: int = 2) -> np.ndarray:
    """Camera mosaic | BeV ground truth of one frame (the first one by default), BGR uint8."""
    scene = SceneDir(scene_dir)
    if not scene.frame_ids:
        raise SceneFormatError(f"{scene.root}: scene dir has no frames")
    frame_id = scene.frame_ids[0] if frame_id is None else frame_id
    images = scene.load_images(frame_id)
    panels, titles = [], []
    gt = scene.load_gt(frame_id) if scene.has_gt(frame_id) else None
    if gt is not None and boxes and "obj_box" in gt:
        images = [draw_boxes(img, cam, gt["obj_box"], gt["obj_class"]) for img, cam in zip(images, scene.cameras)]
    panels.append(camera_mosaic(images, scene.calib.names))
    titles.append(f"{scene.root.name} / {frame_id}")
    if gt is not None:
        grid = BevGrid.from_array(gt["grid"])
        panels.append(colorize_bev(gt["masks"], grid, scale=bev_scale))
        titles.append(f"BeV ground truth ({grid.x_max - grid.x_min:g} m, {grid.resolution:g} m cells)")
    return side_by_side(panels, titles)


def write_preview(scene_dir: str | os.PathLike, path: str | os.PathLike, frame_id: str | None = None,
                  boxes: bool = False) -> Path:
    path = Path(path)
    write_image(path, preview_frame(scene_dir, frame_id, boxes=boxes))
    return path
