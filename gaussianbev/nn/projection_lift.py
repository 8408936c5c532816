"""A Simple-BEV-style projection lift: the parameter-free bilinear baseline to GaussianBeV's gaussians.

Simple-BEV (Harley et al., "Simple-BEV: What Really Matters for Multi-Sensor BEV Perception?",
ICRA 2023, Sec. 3) lifts image features without any depth estimate: every voxel centre p of a 3D grid
over the BeV area is projected into every camera,
  p_cam = ego2cam p = cam2ego^-1 p,    (u, v, 1)^T ~ K p_cam,
the camera's feature map is sampled bilinearly at (u, v), and the samples are averaged over the
cameras that see the voxel (p_cam.z > eps and (u, v) inside the image); a voxel no camera sees is 0.
The (C, Z, H, W) volume is reshaped to (C * Z, H, W) and a learned conv collapses the height.

Here the voxel columns are exactly the model's BeV cells (`BevGrid.cell_centers`), so the lift's map
lines up with the rasterizer's and with the ground truth, and `lift_z_levels` slabs evenly split
[lift_z_min, lift_z_max] (ego frame, z up, ground at z = 0). Pixel conventions are generator.py's:
K maps camera points onto continuous input pixels (pixel j spans [j, j + 1)); feature pixel (r, c)
is centred on input pixel (8c + 4, 8r + 4), so feature coordinates are f = (p - 4) / 8.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn

from ..runtime.geometry.bev_grid import BevGrid
from ..runtime.geometry.feature_grid import feature_coords
from .precision import float32_region

MIN_DEPTH = 0.1  # metres along the camera's optical axis: nearer (or behind) a camera does not see a voxel


def height_levels(z_min: float, z_max: float, levels: int) -> np.ndarray:
    """Centres (levels,) of `levels` equal slabs of [z_min, z_max]: one voxel layer each."""
    if not (levels >= 1 and z_max > z_min):
        raise ValueError(f"projection lift heights: need lift_z_levels >= 1 and lift_z_max > lift_z_min, got "
                         f"{levels} levels over [{z_min}, {z_max}]")
    step = (z_max - z_min) / levels
    return z_min + (np.arange(levels) + 0.5) * step


def voxel_centers(grid: BevGrid, z_levels) -> torch.Tensor:
    """Ego-frame voxel centres (Z, H, W, 3): BeV cell (row, column) centres x the heights `z_levels`.

    Row 0 is the forward edge (+x), column 0 the left edge (+y), as in every BeV map of the project.
    """
    xs, ys = grid.cell_centers()
    z = np.asarray(z_levels, dtype=np.float64)
    zz, xx, yy = np.meshgrid(z, xs, ys, indexing="ij")
    return torch.from_numpy(np.stack([xx, yy, zz], axis=-1).astype(np.float32))


def project_points(points_ego: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor,
                   image_hw: tuple[int, int] | None = None,
                   min_depth: float = MIN_DEPTH) -> tuple[torch.Tensor, torch.Tensor]:
    """Input-pixel coordinates (N, P, 2) of ego points (P, 3) in N cameras, and which camera sees which (N, P).

    K (N, 3, 3), cam2ego (N, 4, 4). Seen = camera depth > min_depth and, with `image_hw`, the pixel
    inside the image [0, W) x [0, H). Coordinates of unseen points are finite but meaningless
    (the depth is clamped to min_depth before the division), so callers must mask them.
    """
    ego2cam = torch.linalg.inv(cam2ego)  # (N, 4, 4)
    p_cam = torch.einsum("nij,pj->npi", ego2cam[:, :3, :3], points_ego) + ego2cam[:, None, :3, 3]
    proj = torch.einsum("nij,npj->npi", k, p_cam)  # (N, P, 3): (z u, z v, z)
    depth = proj[..., 2]
    uv = proj[..., :2] / depth.clamp_min(min_depth)[..., None]
    visible = p_cam[..., 2] > min_depth
    if image_hw is not None:
        h, w = image_hw
        visible = visible & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    return uv, visible


def sampling_matrix(uv: torch.Tensor, visible: torch.Tensor, cameras: int, feat_hw: tuple[int, int]) -> torch.Tensor:
    """The lift as one sparse CSR matrix (B*P, B*N*H_F*W_F): row (b, p) holds the bilinear weights of voxel p's
    feature samples in sample b's N cameras, each divided by the number of cameras that see p.

    uv (B*N, P, 2) input pixels, visible (B*N, P). Bilinear as grid_sample(align_corners=True, padding
    "border"): feature coordinates f = (p - 4) / 8 clamped to the outermost feature centres, so the half
    feature pixel beyond them takes the edge feature and an image point is never blended with zeros. A
    voxel no camera sees has an empty row (0). One matrix product then samples and averages in a single
    pass, forward and backward; grid_sample's backward scatter over the (B*N, C, P) samples cost 3x more.
    """
    h_f, w_f = feat_hw
    bn, p = visible.shape
    b = bn // cameras
    f = feature_coords(uv)
    fx, fy = f[..., 0].clamp(0, w_f - 1), f[..., 1].clamp(0, h_f - 1)
    x0, y0 = fx.floor().clamp(max=max(w_f - 2, 0)), fy.floor().clamp(max=max(h_f - 2, 0))
    wx, wy = fx - x0, fy - y0
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=w_f - 1), (y0 + 1).clamp(max=h_f - 1)
    first = (torch.arange(bn, device=uv.device) * (h_f * w_f))[:, None]  # the camera's first column
    cols = torch.stack([first + y0 * w_f + x0, first + y0 * w_f + x1, first + y1 * w_f + x0,
                        first + y1 * w_f + x1], dim=-1)  # (B*N, P, 4)
    weights = torch.stack([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], dim=-1)
    seen = visible.reshape(b, cameras, p)
    weights = weights / seen.sum(1).clamp_min(1).repeat_interleave(cameras, 0)[..., None].to(weights.dtype)

    def order(t: torch.Tensor) -> torch.Tensor:  # rows in (b, p) order, entries in (camera, corner) order
        return t.reshape(b, cameras, p, 4).transpose(1, 2)

    keep = order(visible[..., None].expand(bn, p, 4))
    counts = keep.reshape(b * p, -1).sum(1)
    crow = torch.zeros(b * p + 1, dtype=torch.int64, device=uv.device)
    crow[1:] = torch.cumsum(counts, 0)
    with warnings.catch_warnings():  # torch calls its CSR layout beta; its matmul and backward are what is used
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(crow, order(cols)[keep], order(weights)[keep], (b * p, bn * h_f * w_f),
                                       check_invariants=False)


class ProjectionLift(nn.Module):
    """Image features (B, N, C_F, H_F, W_F) + calibration -> BeV map (B, C, H, W), Simple-BEV's way.

    Height collapse: one 1x1 conv (C_F * Z -> C) + BatchNorm + ReLU (Simple-BEV's compressor is a
    conv-norm-activation on the reshaped volume too). The geometry, the sampling and the camera
    average run in float32 under mixed precision (precision.py); the collapse conv runs in autocast.
    """

    def __init__(self, grid: BevGrid, z_levels, in_channels: int, out_channels: int,
                 min_depth: float = MIN_DEPTH) -> None:
        super().__init__()
        self.grid = grid
        self.min_depth = float(min_depth)
        centers = voxel_centers(grid, z_levels)
        self.z = centers.shape[0]
        # Not persistent: derived from the config, so checkpoints hold only learned weights.
        self.register_buffer("voxels", centers.reshape(-1, 3), persistent=False)
        self.collapse = nn.Sequential(nn.Conv2d(in_channels * self.z, out_channels, 1, bias=False),
                                      nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))

    def volume(self, feats: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor,
               image_hw: tuple[int, int]) -> torch.Tensor:
        """The camera-averaged voxel features (B, C_F, Z, H, W), float32."""
        b, n, c = feats.shape[:3]
        h, w = self.grid.shape
        ctx, (feats, k, cam2ego, voxels) = float32_region(feats, k, cam2ego, self.voxels)
        with ctx:
            with torch.no_grad():  # the calibration takes no gradient
                uv, visible = project_points(voxels, k.flatten(0, 1), cam2ego.flatten(0, 1), image_hw,
                                             self.min_depth)
                mat = sampling_matrix(uv, visible, n, feats.shape[-2:])
            pixels = feats.permute(0, 1, 3, 4, 2).reshape(-1, c)  # (B*N*H_F*W_F, C)
            return (mat @ pixels).reshape(b, self.z, h, w, c).permute(0, 4, 1, 2, 3)

    def forward(self, feats: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor,
                image_hw: tuple[int, int]) -> torch.Tensor:
        vol = self.volume(feats, k, cam2ego, image_hw)
        b, c, z, h, w = vol.shape
        return self.collapse(vol.reshape(b, c * z, h, w))
