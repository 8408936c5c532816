"""Sparse depth supervision: LIDAR_TOP points projected into each camera, nearest depth per pixel.

The chain is the devkit's `map_pointcloud_to_image`: lidar -> ego at the sweep's timestamp -> global
-> ego at the image's timestamp -> camera, so ego motion between the sweep and each exposure is
compensated. Pixels follow the project's convention (K with centres at +0.5: pixel j holds
u in [j, j+1)); where several points fall in one pixel the nearest wins (the visible surface).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.transforms import invert_pose

MIN_DEPTH = 1.0  # metres in front of the camera, as the devkit's map_pointcloud_to_image


def read_lidar_points(path: str | os.PathLike) -> np.ndarray:
    """(P, 5) float32 x, y, z, intensity, ring of a nuScenes `.pcd.bin` file (LIDAR_TOP frame)."""
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as e:
        raise UserError(f"{path}: cannot read LiDAR sweep ({e.strerror or e})") from None
    if raw.size % 5:
        raise UserError(f"{path}: {raw.size} floats is not a whole number of (x, y, z, intensity, ring) points")
    return raw.reshape(-1, 5)


@dataclass(frozen=True)
class DepthCamera:
    """What projecting into one camera needs: intrinsics (+0.5 convention), poses and image size."""

    K: np.ndarray
    cam2ego: np.ndarray
    ego_pose: np.ndarray  # ego -> global at the image's timestamp
    width: int
    height: int


def sparse_depth(points: np.ndarray, lidar2ego: np.ndarray, lidar_ego_pose: np.ndarray,
                 cameras: list[DepthCamera], min_depth: float = MIN_DEPTH) -> np.ndarray:
    """(N, h, w) float32 camera-z depth of the nearest LiDAR point in each pixel, 0 where none."""
    h, w = cameras[0].height, cameras[0].width
    if any((c.height, c.width) != (h, w) for c in cameras):
        raise ValueError("all cameras must have the same image size for one depth stack")
    out = np.zeros((len(cameras), h, w), np.float32)
    p = np.asarray(points, np.float64)[:, :3]
    to_global = lidar_ego_pose @ lidar2ego
    for n, cam in enumerate(cameras):
        t = invert_pose(cam.cam2ego) @ invert_pose(cam.ego_pose) @ to_global
        pc = p @ t[:3, :3].T + t[:3, 3]
        z = pc[:, 2]
        front = z > min_depth
        pc, z = pc[front], z[front]
        uvw = pc @ np.asarray(cam.K, np.float64).T
        col = np.floor(uvw[:, 0] / uvw[:, 2])
        row = np.floor(uvw[:, 1] / uvw[:, 2])
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        flat = row[ok].astype(np.int64) * w + col[ok].astype(np.int64)
        zs = z[ok]
        order = np.argsort(zs, kind="stable")  # nearest first: np.unique keeps each pixel's first
        flat, zs = flat[order], zs[order]
        pix, first = np.unique(flat, return_index=True)
        out[n].ravel()[pix] = zs[first]
    return out
