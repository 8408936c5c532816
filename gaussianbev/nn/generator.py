"""The 3D gaussian generator (paper Sec. 3.2): one gaussian per feature-map pixel of every camera.

Image backbone + Simple-BEV neck give F (N, C_F, H/8, W/8); six light heads (two Conv-BN-ReLU and an
output conv each) predict disparity, 3D offset, allocentric rotation, scale, opacity and embedding;
`decode_gaussians` turns them into ego-frame gaussians with each camera's K and cam2ego, which are
inputs (never baked in), so one exported generator serves any rig.

Conventions: K maps camera points onto the continuous pixel coordinates of the network input
(pixel j spans [j, j+1)); feature pixel (r, c) sits at input pixel (8c + 4, 8r + 4). The camera's
focal f_n in eq. 1 is the mean of fx and fy. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ModelConfig
from ..runtime.geometry.feature_grid import FEATURE_STRIDE, feature_centres
from .backbones import build_backbone
from .neck import SimpleBevNeck
from .precision import float32_region
from .quaternion import matrix_to_quat, quat_from_z_to, quat_multiply, quat_normalize


class Gaussians(NamedTuple):
    """M = N * K * H_F * W_F gaussians in (camera, k, row, column) order, ego frame (K gaussians per pixel)."""

    positions: torch.Tensor  # (M, 3) metres
    scales: torch.Tensor  # (M, 3) metres, along the gaussian's own axes
    rotations: torch.Tensor  # (M, 4) unit quaternions w, x, y, z (gaussian axes -> ego)
    opacities: torch.Tensor  # (M, 1) in (0, 1)
    features: torch.Tensor  # (M, C)


def inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) matrices by the adjugate: branch-free and exportable (no linalg op)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    adj = torch.stack(
        [
            e * i - f * h, c * h - b * i, b * f - c * e,
            f * g - d * i, a * i - c * g, c * d - a * f,
            d * h - e * g, b * g - a * h, a * e - b * d,
        ],
        dim=-1,
    ).reshape(m.shape)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return adj / det[..., None, None]


def pixel_rays(k: torch.Tensor, h_f: int, w_f: int, stride: int = FEATURE_STRIDE) -> torch.Tensor:
    """K^-1 [u, v, 1] (N, H_F, W_F, 3) at every feature pixel's centre in input-image coordinates."""
    dtype, device = k.dtype, k.device
    v = torch.as_tensor(feature_centres(h_f, stride), dtype=dtype, device=device)
    u = torch.as_tensor(feature_centres(w_f, stride), dtype=dtype, device=device)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    uv1 = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (H_F, W_F, 3)
    k_inv = inverse_3x3(k)  # (N, 3, 3)
    return torch.einsum("nij,hwj->nhwi", k_inv, uv1)


def ground_depth(k: torch.Tensor, cam2ego: torch.Tensor, h_f: int, w_f: int, z_max: float,
                 z_min: float = 0.5) -> torch.Tensor:
    """Camera depth (N, H_F, W_F) at which each feature pixel's ray meets the ego frame's ground plane z = 0.

    The flat-world prior of `ModelConfig.depth_init = "ground"`: free from the calibration, which is an input.
    Rays that point at or above the horizon, or meet the ground beyond z_max, take z_max.
    """
    rays = pixel_rays(k, h_f, w_f)  # camera frame, z component 1, so the ray parameter is the depth
    down = torch.einsum("nj,nhwj->nhw", cam2ego[:, 2, :3], rays)  # ego-frame z rate along the ray
    height = cam2ego[:, 2, 3][:, None, None]  # camera height above the ground
    steep = -1e-6
    hit = -height / torch.minimum(down, torch.full_like(down, steep))  # height + z * down = 0
    return torch.where(down < steep, hit, torch.full_like(hit, z_max)).clamp(z_min, z_max)


def disparity_logit(z: torch.Tensor, k: torch.Tensor, ref_focal: float) -> torch.Tensor:
    """The logit of eq. 1's disparity d at depth z: z = (f_n / f)(1/d - 1) gives logit(d) = log(f_n / (f z))."""
    f_n = 0.5 * (k[:, 0, 0] + k[:, 1, 1])
    return torch.log(f_n[:, None, None] / (ref_focal * z))


def decode_gaussians(
    disparity: torch.Tensor,
    offset: torch.Tensor | None,
    allo_rotation: torch.Tensor | None,
    scale: torch.Tensor,
    opacity: torch.Tensor,
    embedding: torch.Tensor,
    k: torch.Tensor,
    cam2ego: torch.Tensor,
    ref_focal: float,
    disparity_eps: float,
    pixel_scale: bool = False,
    true_depth: torch.Tensor | None = None,
    keep_decoded_depth: bool = False,
) -> tuple[Gaussians, torch.Tensor]:
    """Activated head outputs (N, *, H_F, W_F) + calibration -> (ego-frame Gaussians, depth (N, H_F, W_F)).

    disparity in (0, 1) (post-sigmoid), offset metres in the camera frame (None = zero), allocentric
    rotation (N, 4, ...) unit quaternions (None = identity), scale > 0, opacity in (0, 1). With
    pixel_scale, scale is in units of the feature pixel's footprint at the decoded depth, z * stride / f_n.
    true_depth (N, H_F, W_F) metres, 0 = unknown, replaces the decoded depth where known: a training
    probe of how much the lift's slow start owes to depth learning (docs/ablation.md), not a model.
    keep_decoded_depth returns the decoded depth all the same (eq. 8 keeps teaching the head where the
    gaussians sit at the true depth: depth teacher forcing, `TrainOptions.depth_teacher`).
    """
    n, _, h_f, w_f = disparity.shape
    d = disparity[:, 0].clamp(disparity_eps, 1.0 - disparity_eps)
    f_n = 0.5 * (k[:, 0, 0] + k[:, 1, 1])  # (N,)
    z_decoded = z = (f_n[:, None, None] / ref_focal) * (1.0 / d - 1.0)  # eq. 1
    if true_depth is not None:
        z = torch.where(true_depth > 0, true_depth.to(z.dtype), z)
    if pixel_scale:
        scale = scale * (z * FEATURE_STRIDE / f_n[:, None, None])[:, None]

    rays = pixel_rays(k, h_f, w_f)  # (N, H_F, W_F, 3)
    p_cam = z[..., None] * rays  # eq. 2: K^-1 [z u, z v, z]
    if offset is not None:
        p_cam = p_cam + offset.permute(0, 2, 3, 1)  # eq. 3
    rot, trans = cam2ego[:, :3, :3], cam2ego[:, :3, 3]
    p_ego = torch.einsum("nij,nhwj->nhwi", rot, p_cam) + trans[:, None, None, :]  # eq. 4

    q_ray = quat_from_z_to(rays)  # rotates [0, 0, 1] onto the pixel's optical ray
    if allo_rotation is not None:
        q_cam = quat_multiply(q_ray, allo_rotation.permute(0, 2, 3, 1))  # eq. 5: q_e = q_ray q_a
    else:
        q_cam = q_ray  # Table 4 ablation: identity allocentric rotation
    q_r = matrix_to_quat(rot)  # (N, 4) camera-to-ego rotation
    q_ego = quat_normalize(quat_multiply(q_r[:, None, None, :], q_cam))  # eq. 6: q_w = q_R q_e

    def flat(t: torch.Tensor) -> torch.Tensor:  # (N, H, W, k) -> (N*H*W, k) in camera, row, column order
        return t.reshape(n * h_f * w_f, t.shape[-1])

    def flat_chw(t: torch.Tensor) -> torch.Tensor:
        return flat(t.permute(0, 2, 3, 1))

    g = Gaussians(flat(p_ego), flat_chw(scale), flat(q_ego), flat_chw(opacity), flat_chw(embedding))
    return g, z_decoded if keep_decoded_depth else z


def per_gaussian(t: torch.Tensor | None, kk: int) -> torch.Tensor | None:
    """(N, K*c, H, W) head output -> (N*K, c, H, W): gaussian k of every pixel as a camera of its own."""
    if t is None:
        return None
    n, kc, h, w = t.shape
    return t.reshape(n * kk, kc // kk, h, w)


def repeat_cameras(t: torch.Tensor, kk: int) -> torch.Tensor:
    """(N, ...) -> (N*K, ...), each camera's row repeated K times in a row (export-friendly, no repeat_interleave)."""
    return t.unsqueeze(1).expand(t.shape[0], kk, *t.shape[1:]).reshape(t.shape[0] * kk, *t.shape[1:])


def _conv_bn_relu(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class GaussianHead(nn.Sequential):
    """Two Conv-BN-ReLU blocks and a 1x1 output conv (paper Sec. 4.1, "light" prediction heads)."""

    def __init__(self, cin: int, hidden: int, cout: int, bias: tuple[float, ...] | None = None,
                 weight_gain: float = 1.0) -> None:
        out = nn.Conv2d(hidden, cout, 1)
        super().__init__(*_conv_bn_relu(cin, hidden), *_conv_bn_relu(hidden, hidden), out)
        with torch.no_grad():
            out.weight.mul_(weight_gain)
            if bias is not None:
                out.bias.copy_(torch.tensor(bias, dtype=out.bias.dtype))


class GaussianGenerator(nn.Module):
    """images (N, 3, H, W) ImageNet-normalised, K (N, 3, 3), cam2ego (N, 4, 4) -> (Gaussians, depth)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.ref_focal = float(cfg.ref_focal)
        self.disparity_eps = float(cfg.disparity_eps)
        self.depth_init, self.scale_mode = cfg.depth_init, cfg.scale_mode
        self.scale_range = tuple(float(s) for s in cfg.scale_pixel_range)
        # the flat-world prior's far clamp: the BeV grid's farthest corner from the ego origin
        g = cfg.bev
        self.ground_depth_max = math.hypot(max(abs(g.x_min), abs(g.x_max)), max(abs(g.y_min), abs(g.y_max)))
        self.backbone = build_backbone(cfg.backbone)
        self.neck = SimpleBevNeck(self.backbone.channels_s8, self.backbone.channels_s16, cfg.neck_hidden,
                                  cfg.neck_channels)
        c_f, hid = cfg.neck_channels, cfg.head_hidden
        self.k_per_pixel = kk = int(cfg.gaussians_per_pixel)
        # K > 1: the k-th gaussian of a pixel starts exp(depth_spread * (k - (K-1)/2)) times as deep (eq. 1's
        # logit(d) = log(f_n / (f z)), so a shift of -s in the logit scales z by e^s)
        spread = tuple(-cfg.depth_spread * (j - (kk - 1) / 2) for j in range(kk))
        # Initial state: d = 0.5 (z = f_n / f, ~10 m for the presets' ref_focal), opacity 0.5,
        # scales ~ scale_init, identity allocentric rotation, ~zero offset (small output weights).
        # depth_init "ground": small output weights, so the start is the flat-world depth itself
        self.disparity_head = GaussianHead(c_f, hid, kk, bias=spread,
                                           weight_gain=0.1 if cfg.depth_init == "ground" else 1.0)
        self.offset_head = (
            GaussianHead(c_f, hid, 3 * kk, bias=(0.0,) * 3 * kk, weight_gain=0.1) if cfg.offset_head else None
        )
        self.rotation_head = (
            GaussianHead(c_f, hid, 4 * kk, bias=(1.0, 0.0, 0.0, 0.0) * kk, weight_gain=0.1)
            if cfg.rotation_head else None
        )
        if cfg.scale_mode == "pixel":  # start at one pixel footprint: lo + (hi - lo) sigmoid(b) = 1
            lo, hi = self.scale_range
            p = min(max((1.0 - lo) / (hi - lo), 1e-3), 1 - 1e-3)
            scale_bias = math.log(p / (1 - p))
        else:
            scale_bias = cfg.scale_init
        self.scale_head = GaussianHead(c_f, hid, 3 * kk, bias=(scale_bias,) * 3 * kk, weight_gain=0.1)
        self.opacity_head = GaussianHead(c_f, hid, kk, bias=(0.0,) * kk)
        self.embedding_head = GaussianHead(c_f, hid, cfg.embed_dim)

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """F (N, C_F, H/8, W/8)."""
        return self.neck(*self.backbone(images))

    def forward(self, images: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor,
                true_depth: torch.Tensor | None = None, keep_decoded_depth: bool = False,
                ) -> tuple[Gaussians, torch.Tensor]:
        """true_depth (N, H_F, W_F): the ground-truth depth probe of `decode_gaussians`; with keep_decoded_depth
        the returned depth (eq. 8's prediction) is the decoded one (depth teacher forcing). One gaussian per pixel."""
        if true_depth is not None and self.k_per_pixel > 1:
            raise ValueError("the true depth replaces one gaussian per pixel's (gaussians_per_pixel = 1)")
        feats = self.image_features(images)
        heads = (self.disparity_head(feats), self.offset_head(feats) if self.offset_head is not None else None,
                 self.rotation_head(feats) if self.rotation_head is not None else None, self.scale_head(feats),
                 self.opacity_head(feats), self.embedding_head(feats), k, cam2ego)
        # The decoding (eqs. 1-6) stays float32 under mixed-precision training (see precision.py).
        ctx, (disp, offset, rot, scale, opac, emb, k, cam2ego) = float32_region(*heads)
        with ctx:
            kk, n = self.k_per_pixel, disp.shape[0]
            if kk > 1:  # K gaussians per pixel: decode them as K copies of each camera, (camera, k) order
                disp, offset, rot, scale, opac = (per_gaussian(t, kk) for t in (disp, offset, rot, scale, opac))
                emb, k, cam2ego = (repeat_cameras(t, kk) for t in (emb, k, cam2ego))
            if self.depth_init == "ground":  # the head corrects the flat-world depth (ModelConfig.depth_init)
                z0 = ground_depth(k, cam2ego, disp.shape[-2], disp.shape[-1], self.ground_depth_max)
                disp = disp + disparity_logit(z0, k, self.ref_focal)[:, None]
            if self.scale_mode == "pixel":
                lo, hi = self.scale_range
                scale = lo + (hi - lo) * torch.sigmoid(scale)
            else:
                scale = scale.abs()
            gaussians, z = decode_gaussians(
                disparity=torch.sigmoid(disp),
                offset=offset,
                allo_rotation=F.normalize(rot, dim=1) if rot is not None else None,
                scale=scale,
                opacity=torch.sigmoid(opac),
                embedding=emb,
                k=k,
                cam2ego=cam2ego,
                ref_focal=self.ref_focal,
                disparity_eps=self.disparity_eps,
                pixel_scale=self.scale_mode == "pixel",
                true_depth=true_depth,
                keep_decoded_depth=keep_decoded_depth,
            )
            if kk > 1:  # the pixel's depth (eq. 8's prediction): the opacity-weighted geometric mean of its K
                w = gaussians.opacities.reshape(n, kk, *z.shape[-2:])
                z = torch.exp((w * torch.log(z.reshape(w.shape))).sum(1) / w.sum(1))
            return gaussians, z


class GeneratorExport(nn.Module):
    """Export face of the generator: returns exactly (positions, scales, rotations, opacities, features)."""

    def __init__(self, generator: GaussianGenerator) -> None:
        super().__init__()
        self.generator = generator

    def forward(self, images: torch.Tensor, k: torch.Tensor, cam2ego: torch.Tensor) -> tuple[torch.Tensor, ...]:
        gaussians, _ = self.generator(images, k, cam2ego)
        return tuple(gaussians)
