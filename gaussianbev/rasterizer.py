"""Differentiable orthographic BeV rasterizer (GaussianBeV Sec. 3.3) in pure, device-agnostic torch.

3DGS's forward pass with a camera looking straight down, rendering C-dim features; the contract
(constants, per-pixel square rule, compositing order) is `gaussianbev.runtime.splat_constants` and
docs/rasterizer.md. Vectorized by tiles: gaussians sorted once by decreasing height, per-tile padded
candidate lists (K = the actual largest count in a chunk of similar tiles, no truncation), alphas for
all (pixel, candidate) pairs, transmittance by an exclusive cumprod, features composited by one
batched matmul per chunk. Autograd does the backward; with grad enabled each chunk is checkpointed
(recomputed in the backward) so memory stays at one chunk's intermediates.
"""

from __future__ import annotations

import math

import torch
from torch.utils.checkpoint import checkpoint

from .runtime.bev_grid import BevGrid
from .runtime.splat_constants import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN

_COORD_CLAMP = 1e7  # pixel coordinates beyond this are far outside any grid; clamp before int casts


def project_gaussians(positions, scales, rotations, grid: BevGrid):
    """Per-gaussian BeV footprint: mean (u, v), conic (A, B, C) of Sigma2^-1, integer radius, validity.

    Sigma2 = J Sigma3[:2,:2] J^T + LOWPASS I with J = [[0, -1/res], [-1/res, 0]] (Sec. 3.3: the 3DGS
    projection with an orthographic top-down camera). Radius and validity carry no gradient.
    """
    res = grid.resolution
    q = rotations / rotations.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    # First two rows of R(q); only the x-y block of Sigma3 = R S S^T R^T reaches the BeV.
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    s0, s1, s2 = (scales * scales).unbind(-1)
    sxx = r00 * r00 * s0 + r01 * r01 * s1 + r02 * r02 * s2
    syy = r10 * r10 * s0 + r11 * r11 * s1 + r12 * r12 * s2
    sxy = r00 * r10 * s0 + r01 * r11 * s1 + r02 * r12 * s2
    inv_r2 = 1.0 / (res * res)
    a = syy * inv_r2 + LOWPASS  # u runs along -y, v along -x
    c = sxx * inv_r2 + LOWPASS
    b = sxy * inv_r2
    det = a * c - b * b
    valid = det > 0
    safe_det = torch.where(valid, det, torch.ones_like(det))
    con_a, con_b, con_c = c / safe_det, -b / safe_det, a / safe_det
    u = (grid.y_max - positions[:, 1]) / res
    v = (grid.x_max - positions[:, 0]) / res
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=EIG_FLOOR))
        radius = torch.ceil(RADIUS_SIGMAS * torch.sqrt(lam))
        finite = torch.isfinite(torch.cat([positions, scales, rotations], dim=-1)).all(dim=-1)
        valid = valid & finite & torch.isfinite(radius) & torch.isfinite(con_a + con_b + con_c)
    return u, v, con_a, con_b, con_c, radius, valid


def _pixel_ranges(center, radius, size):
    """Inclusive pixel index range whose centres may lie within center +- radius (a safe superset)."""
    lo = torch.floor(torch.clamp(center - radius, -_COORD_CLAMP, _COORD_CLAMP) - 0.5) - 1
    hi = torch.ceil(torch.clamp(center + radius, -_COORD_CLAMP, _COORD_CLAMP) - 0.5) + 1
    return lo.clamp(0, size - 1).long(), hi.clamp(0, size - 1).long(), (hi >= 0) & (lo <= size - 1)


def _tile_lists(u, v, radius, valid, grid: BevGrid, tile: int):
    """Per-tile candidate lists in depth order: (tile ids sorted by count desc, padded index, counts)."""
    h, w = grid.shape
    ntx, nty = -(-w // tile), -(-h // tile)
    c0, c1, okc = _pixel_ranges(u, radius, w)
    r0, r1, okr = _pixel_ranges(v, radius, h)
    ok = valid & okc & okr
    g = torch.nonzero(ok).squeeze(1)
    tx0, tx1 = c0[g] // tile, c1[g] // tile
    ty0, ty1 = r0[g] // tile, r1[g] // tile
    nx = tx1 - tx0 + 1
    n = nx * (ty1 - ty0 + 1)
    pair_g = torch.repeat_interleave(g, n)
    first = torch.cumsum(n, 0) - n
    local = torch.arange(pair_g.numel(), device=u.device) - torch.repeat_interleave(first, n)
    nx_p = torch.repeat_interleave(nx, n)
    tile_id = (torch.repeat_interleave(ty0, n) + local // nx_p) * ntx + torch.repeat_interleave(tx0, n) + local % nx_p
    # Sort pairs by (tile, depth rank): gaussians are already in depth order, so g is the rank.
    m = u.numel()
    key, _ = torch.sort(tile_id * m + pair_g)
    tile_id, pair_g = key // m, key % m
    counts = torch.bincount(tile_id, minlength=ntx * nty)
    starts = torch.cumsum(counts, 0) - counts
    pos = torch.arange(pair_g.numel(), device=u.device) - starts[tile_id]
    order = torch.argsort(counts, descending=True, stable=True)
    slot = torch.empty_like(order)
    slot[order] = torch.arange(order.numel(), device=u.device)
    kmax = int(counts.max()) if counts.numel() else 0
    padded = torch.zeros((order.numel(), max(kmax, 1)), dtype=torch.long, device=u.device)
    padded[slot[tile_id], pos] = pair_g
    return order, padded, counts[order], ntx


def _composite_tiles(rows, cols, idx, valid, u, v, con_a, con_b, con_c, radius, opac, feats):
    """BeV features (B, T*T, C) of B tiles from their padded candidate lists idx (B, K)."""
    dx = cols[:, :, None] - u[idx][:, None, :]  # (B, Tc, K) pixel centre - mean
    dy = rows[:, :, None] - v[idx][:, None, :]  # (B, Tr, K)
    rad = torch.where(valid, radius[idx], torch.full_like(radius[idx], -1.0))[:, None, :]
    neg_inf = torch.tensor(-math.inf, dtype=dx.dtype, device=dx.device)
    # power = -0.5 (A dx^2 + C dy^2) - B dx dy, separable in rows and columns; the per-pixel square
    # rule |du|, |dv| <= radius is folded in as -inf (alpha 0, skipped).
    px = torch.where(dx.abs() <= rad, -0.5 * con_a[idx][:, None, :] * dx * dx, neg_inf)
    py = torch.where(dy.abs() <= rad, -0.5 * con_c[idx][:, None, :] * dy * dy, neg_inf)
    bdx = con_b[idx][:, None, :] * dx
    power = px[:, None, :, :] + py[:, :, None, :] - bdx[:, None, :, :] * dy[:, :, None, :]
    alpha = torch.clamp(opac[idx][:, None, None, :] * torch.exp(power), max=ALPHA_MAX)
    alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0), alpha, torch.zeros_like(alpha))
    b, tr, tc, k = alpha.shape
    alpha = alpha.reshape(b, tr * tc, k)
    t_incl = torch.cumprod(1 - alpha, dim=-1)
    t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
    weight = torch.where(t_incl >= T_MIN, alpha * t_excl, torch.zeros_like(alpha))
    return torch.bmm(weight, feats[idx])


def rasterize_bev(
    positions: torch.Tensor,
    scales: torch.Tensor,
    rotations: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: BevGrid,
    tile: int = 16,
    chunk_elems: int = 1 << 21,
) -> torch.Tensor:
    """Splat M gaussians (positions (M,3) ego metres, scales (M,3) metres, rotations (M,4) w,x,y,z,
    opacities (M,1) or (M,), features (M,C)) into the (C, H, W) BeV map of `grid`.

    Differentiable w.r.t. all five inputs (height only orders the gaussians). `tile` and `chunk_elems`
    (pixel-candidate pairs per chunk) only trade speed for memory; the result does not depend on them.
    """
    h, w = grid.shape
    c = features.shape[-1]
    dev, dt = features.device, features.dtype
    out = features.new_zeros((c, h, w))
    if positions.shape[0] == 0:
        return out
    order = torch.argsort(-positions[:, 2].detach(), stable=True)  # decreasing height, ties by index
    pos, sca, rot = positions[order], scales[order], rotations[order]
    opac, feats = opacities.reshape(-1)[order], features[order]
    u, v, con_a, con_b, con_c, radius, valid = project_gaussians(pos, sca, rot, grid)
    tiles, padded, counts, ntx = _tile_lists(u.detach(), v.detach(), radius, valid, grid, tile)
    n_active = int((counts > 0).sum())
    if n_active == 0:
        return out
    counts_cpu = counts[:n_active].tolist()
    nty = -(-h // tile)
    canvas = features.new_zeros((nty * ntx, tile * tile, c))
    offs = torch.arange(tile, device=dev, dtype=dt) + 0.5
    radius = radius.to(dt)
    i, results, ids = 0, [], []
    while i < n_active:
        k = counts_cpu[i]
        nb = max(1, chunk_elems // (tile * tile * k))
        j = min(n_active, i + nb)
        tid = tiles[i:j]
        idx = padded[i:j, :k]
        valid_k = torch.arange(k, device=dev)[None, :] < counts[i:j, None]
        rows = (tid // ntx).to(dt)[:, None] * tile + offs
        cols = (tid % ntx).to(dt)[:, None] * tile + offs
        args = (rows, cols, idx, valid_k, u, v, con_a, con_b, con_c, radius, opac, feats)
        if torch.is_grad_enabled():
            res = checkpoint(_composite_tiles, *args, use_reentrant=False)
        else:
            res = _composite_tiles(*args)
        results.append(res)
        ids.append(tid)
        i = j
    canvas = canvas.index_copy(0, torch.cat(ids), torch.cat(results))
    img = canvas.reshape(nty, ntx, tile, tile, c).permute(4, 0, 2, 1, 3).reshape(c, nty * tile, ntx * tile)
    return img[:, :h, :w]
