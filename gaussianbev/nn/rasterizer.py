"""Differentiable orthographic BeV rasterizer (GaussianBeV Sec. 3.3) in pure, device-agnostic torch.

3DGS's forward pass with a camera looking straight down, rendering C-dim features; the contract
(constants, per-pixel square rule, compositing order) is `gaussianbev.runtime.splat.contract` and
docs/rasterizer.md. Three stages, the reference the runtime splatters mirror under the same names:
`project` (per-gaussian footprints), `bin_tiles` (per-tile padded candidate lists, K = the actual
largest count in a chunk of similar tiles, no truncation) and `composite` (alphas for all (pixel,
candidate) pairs, transmittance by an exclusive cumprod, features by one batched matmul per chunk).
Each chunk is a custom autograd Function with the 3DGS backward written out (vectorized); it saves only
its inputs and recomputes the alphas, so memory stays at one chunk's temporaries. Autograd handles the
per-gaussian projection and the gathers.
"""

from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable

from ..runtime.geometry.bev_grid import BevGrid, ego_to_pixel
from ..runtime.splat import load_compiled
from ..runtime.splat.contract import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN

_COORD_CLAMP = 1e7  # pixel coordinates beyond this are far outside any grid; clamp before int casts


def project(positions, scales, rotations, grid: BevGrid):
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
    u, v = ego_to_pixel(positions[:, 0], positions[:, 1], *grid.pixel_map())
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


def bin_tiles(u, v, radius, valid, grid: BevGrid, tile: int):
    """Per-tile candidate lists in depth order: (tile ids sorted by count desc, padded index, counts, ntx)."""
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


def _tile_alphas(rows, cols, rad, u, v, con_a, con_b, con_c, opac):
    """Alphas (B, K, T*T) of B tiles' padded candidates (B, K) at their T x T cell centres.

    power = -0.5 (A dx^2 + C dy^2) - B dx dy is separable in rows and columns; the per-pixel square
    rule |du|, |dv| <= radius is folded in as -inf (alpha 0, skipped). Layout (B, K, rows, cols).
    """
    dx = cols[:, None, :] - u[:, :, None]  # (B, K, Tc) pixel centre - mean
    dy = rows[:, None, :] - v[:, :, None]  # (B, K, Tr)
    inx = dx.abs() <= rad[:, :, None]
    iny = dy.abs() <= rad[:, :, None]
    dx = torch.where(inx, dx, torch.zeros_like(dx))
    dy = torch.where(iny, dy, torch.zeros_like(dy))
    neg_inf = torch.full_like(dx, -math.inf)
    px = torch.where(inx, -0.5 * con_a[:, :, None] * dx * dx, neg_inf)
    py = torch.where(iny, -0.5 * con_c[:, :, None] * dy * dy, neg_inf[:, :, : dy.shape[2]])
    power = px[:, :, None, :] + py[:, :, :, None] - (con_b[:, :, None] * dx)[:, :, None, :] * dy[:, :, :, None]
    b, k = u.shape
    power = power.reshape(b, k, -1)
    e = torch.exp(power)
    raw = opac[:, :, None] * e
    alpha = torch.clamp(raw, max=ALPHA_MAX)
    keep = (alpha >= ALPHA_MIN) & (power <= 0)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    return dx, dy, e, raw, alpha, keep


def _transmittance(alpha):
    """Exclusive T, weights alpha T masked where the inclusive T < T_MIN (the 3DGS stop), mask."""
    t_incl = torch.cumprod(1 - alpha, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    comp = t_incl >= T_MIN
    weight = torch.where(comp, alpha * t_excl, torch.zeros_like(alpha))
    return t_excl, comp, weight


class _CompositeTiles(torch.autograd.Function):
    """Features (B, T*T, C) of B tiles from gathered candidate parameters (B, K) and features (B, K, C).

    Hand-written backward (the 3DGS gradient, vectorized): nothing but the inputs is saved, the
    alphas are recomputed, so memory stays at one chunk's temporaries.
    """

    @staticmethod
    def forward(ctx, rows, cols, rad, u, v, con_a, con_b, con_c, opac, feats):
        _, _, _, _, alpha, _ = _tile_alphas(rows, cols, rad, u, v, con_a, con_b, con_c, opac)
        _, _, weight = _transmittance(alpha)
        ctx.save_for_backward(rows, cols, rad, u, v, con_a, con_b, con_c, opac, feats)
        return torch.bmm(weight.transpose(1, 2), feats)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        rows, cols, rad, u, v, con_a, con_b, con_c, opac, feats = ctx.saved_tensors
        dx, dy, e, raw, alpha, keep = _tile_alphas(rows, cols, rad, u, v, con_a, con_b, con_c, opac)
        t_excl, comp, weight = _transmittance(alpha)
        d_feats = torch.bmm(weight, grad)  # (B, K, C)
        gw = torch.bmm(feats, grad.transpose(1, 2))  # dL/dweight (B, K, P)
        q = gw * weight
        behind = q.sum(1, keepdim=True) - torch.cumsum(q, dim=1)  # sum over later composited j > k
        # out = sum_k alpha_k T_k f_k with T_k = prod_{j<k} (1 - alpha_j):
        # dL/dalpha_k = T_k g.f_k - sum_{j>k} alpha_j T_j g.f_j / (1 - alpha_k)
        d_alpha = torch.where(comp, gw * t_excl - behind / (1 - alpha), torch.zeros_like(alpha))
        d_raw = torch.where(keep & (raw <= ALPHA_MAX), d_alpha, torch.zeros_like(alpha))
        d_opac = (d_raw * e).sum(2)
        b, k = u.shape
        tr, tc = rows.shape[1], cols.shape[1]
        d_pow = (d_raw * raw).reshape(b, k, tr, tc)
        col_sum = d_pow.sum(2)  # (B, K, Tc)
        col_dy = (d_pow * dy[:, :, :, None]).sum(2)  # (B, K, Tc)
        row_sum = d_pow.sum(3)  # (B, K, Tr)
        dx_rs = (dx * col_sum).sum(-1)
        d_a = -0.5 * (dx * dx * col_sum).sum(-1)
        d_c = -0.5 * (dy * dy * row_sum).sum(-1)
        d_b = -(dx * col_dy).sum(-1)
        d_u = con_a * dx_rs + con_b * col_dy.sum(-1)  # d power / d u = A dx + B dy
        d_v = con_c * (dy * row_sum).sum(-1) + con_b * dx_rs  # d power / d v = C dy + B dx
        return None, None, None, d_u, d_v, d_a, d_b, d_c, d_opac, d_feats


def _compiled_kernel(backend: str, feats: torch.Tensor):
    """The numba compositing Function for `backend` ("auto", "torch" or "numba"), or None for torch."""
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"rasterizer backend must be auto, torch or numba, got {backend!r}")
    if backend == "torch":
        return None
    usable = feats.device.type == "cpu" and feats.dtype == torch.float32
    if backend == "numba" and not usable:
        raise ValueError(f"the numba rasterizer needs float32 CPU tensors, got {feats.dtype} on {feats.device}")
    if not usable:
        return None
    return load_compiled(backend, _numba_kernel)  # the runtime splatters' rule: auto is numba when it imports


def _numba_kernel():
    from .composite_kernel import CompositeTilesKernel  # numba is the `fast` extra

    return CompositeTilesKernel


def composite(u, v, con_a, con_b, con_c, radius, opac, feats, bins, grid: BevGrid, tile: int,
              chunk_elems: int, backend: str = "auto") -> torch.Tensor:
    """The (C, H, W) map of projected gaussians (in compositing order) from their `bin_tiles` lists.

    torch: chunks of tiles with similar list lengths, each one `_CompositeTiles` call (autograd
    through the gathers), so memory stays at one chunk's temporaries. numba (float32 on CPU, the
    default there when numba is installed): all tiles in one compiled call (composite_kernel.py).
    """
    kernel = _compiled_kernel(backend, feats)
    tiles, padded, counts, ntx = bins
    h, w = grid.shape
    c = feats.shape[-1]
    dev, dt = feats.device, feats.dtype
    out = feats.new_zeros((c, h, w))
    n_active = int((counts > 0).sum())
    if n_active == 0:
        return out
    counts_cpu = counts[:n_active].tolist()
    nty = -(-h // tile)
    canvas = feats.new_zeros((nty * ntx, tile * tile, c))
    offs = torch.arange(tile, device=dev, dtype=dt) + 0.5
    radius = radius.to(dt)
    if kernel is not None:  # all tiles in one call; the kernel gathers and keeps no per-pair temporaries
        tid = tiles[:n_active]
        rows = (tid // ntx).to(dt)[:, None] * tile + offs
        cols = (tid % ntx).to(dt)[:, None] * tile + offs
        res = kernel.apply(rows, cols, padded[:n_active, : counts_cpu[0]], counts[:n_active], radius, u, v,
                           con_a, con_b, con_c, opac, feats)
        return _untile(canvas.index_copy(0, tid, res), grid, tile, ntx)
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
        rad = torch.where(valid_k, radius[idx], torch.full_like(radius[idx], -1.0))
        results.append(_CompositeTiles.apply(rows, cols, rad, u[idx], v[idx], con_a[idx], con_b[idx], con_c[idx],
                                             opac[idx], feats[idx]))
        ids.append(tid)
        i = j
    return _untile(canvas.index_copy(0, torch.cat(ids), torch.cat(results)), grid, tile, ntx)


def _untile(canvas, grid: BevGrid, tile: int, ntx: int) -> torch.Tensor:
    """(tiles, T*T, C) in row-major tile order -> the (C, H, W) map."""
    h, w = grid.shape
    nty, c = -(-h // tile), canvas.shape[-1]
    img = canvas.reshape(nty, ntx, tile, tile, c).permute(4, 0, 2, 1, 3).reshape(c, nty * tile, ntx * tile)
    return img[:, :h, :w]


def rasterize_bev(
    positions: torch.Tensor,
    scales: torch.Tensor,
    rotations: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: BevGrid,
    tile: int = 8,
    chunk_elems: int = 1 << 20,
    backend: str = "auto",
) -> torch.Tensor:
    """Splat M gaussians (positions (M,3) ego metres, scales (M,3) metres, rotations (M,4) w,x,y,z,
    opacities (M,1) or (M,), features (M,C)) into the (C, H, W) BeV map of `grid`.

    Differentiable w.r.t. all five inputs (height only orders the gaussians). `tile` and `chunk_elems`
    (pixel-candidate pairs per chunk) only trade speed for memory; the result does not depend on them.
    `backend`: "auto" composites with the compiled kernel for float32 CPU tensors when numba is
    installed (same results to float32 rounding), else in torch; "torch" or "numba" force one.
    """
    if positions.shape[0] == 0:
        return features.new_zeros((features.shape[-1],) + grid.shape)
    order = torch.argsort(-positions[:, 2].detach(), stable=True)  # decreasing height, ties by index
    pos, sca, rot = positions[order], scales[order], rotations[order]
    opac, feats = opacities.reshape(-1)[order], features[order]
    u, v, con_a, con_b, con_c, radius, valid = project(pos, sca, rot, grid)
    bins = bin_tiles(u.detach(), v.detach(), radius, valid, grid, tile)
    return composite(u, v, con_a, con_b, con_c, radius, opac, feats, bins, grid, tile, chunk_elems, backend)
