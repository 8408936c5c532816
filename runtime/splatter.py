"""Torch-free BeV splatter: the rasterizer contract (`splat_constants`) in vectorized NumPy.

Same result as `gaussianbev.rasterizer.rasterize_bev` (to float32 rounding) on clean input, plus input
hygiene for the runtime: gaussians with a non-finite parameter, non-positive opacity or a degenerate
covariance are dropped and counted (never propagated), gaussians whose square covers no cell centre
are culled, and footprints are clipped to the grid so huge scales cost at most the grid.

Vectorized by tiles (no per-gaussian or per-pixel Python loop): gaussians sorted once by decreasing
height; per-tile candidate lists; tiles grouped into chunks of similar list length, each padded to its
own longest list; per chunk, alphas of all (pixel, candidate) pairs by broadcasting, transmittance by
cumprod along the list, and the features composited by one batched BLAS matmul.
`get_splatter` picks this backend or the compiled one in `splat_numba`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from .bev_grid import BevGrid
from .errors import UserError
from .splat_constants import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN

TILE = 16
CHUNK_ELEMS = 1 << 18  # (pixel, candidate) pairs per chunk: keeps the temporaries in cache
_COORD_CLAMP = 1e7


@dataclass
class SplatStats:
    n_input: int = 0
    n_dropped_nonfinite: int = 0  # a NaN/inf in any parameter
    n_dropped_degenerate: int = 0  # opacity <= 0 or a non-invertible 2D covariance
    n_culled_outside: int = 0  # square covers no cell centre of the grid
    pairs_composited: int = 0  # (pixel, gaussian) pairs that contributed (P of the bench bound)

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_nonfinite + self.n_dropped_degenerate

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Projected:
    """Footprints of the kept gaussians in compositing order (decreasing height), float32 + lists."""

    u: np.ndarray  # (G,) BeV column coordinate of the mean
    v: np.ndarray  # (G,) BeV row coordinate of the mean
    con_a: np.ndarray  # conic = Sigma2^-1 = [[A, B], [B, C]]
    con_b: np.ndarray
    con_c: np.ndarray
    radius: np.ndarray  # (G,) integer-valued float32, pixels
    opacity: np.ndarray  # (G,)
    features: np.ndarray  # (G, C) float32, C-contiguous
    tiles: np.ndarray  # (n_active,) tile ids, longest candidate list first
    counts: np.ndarray  # (n_active,) list lengths
    starts: np.ndarray  # (n_active,) offsets into `lists`
    lists: np.ndarray  # (sum counts,) int32 gaussian indices, per tile in compositing order
    ntx: int
    nty: int
    tile: int
    h: int
    w: int


def _as_inputs(positions, scales, rotations, opacities, features):
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    m = pos.shape[0]
    sca = np.asarray(scales, dtype=np.float64).reshape(m, 3)
    rot = np.asarray(rotations, dtype=np.float64).reshape(m, 4)
    opa = np.asarray(opacities, dtype=np.float64).reshape(m)
    fea = np.asarray(features, dtype=np.float32)
    if fea.ndim != 2 or fea.shape[0] != m:
        raise ValueError(f"features must be (M, C) with M = {m}, got {fea.shape}")
    return pos, sca, rot, opa, fea


def project(positions, scales, rotations, opacities, features, grid: BevGrid, tile: int = TILE,
            stats: SplatStats | None = None) -> Projected:
    """Drop bad gaussians, sort by height, compute footprints (float64, then float32) and tile lists."""
    pos, sca, rot, opa, fea = _as_inputs(positions, scales, rotations, opacities, features)
    stats = stats if stats is not None else SplatStats()
    stats.n_input = pos.shape[0]
    res = grid.resolution
    h, w = grid.shape
    with np.errstate(all="ignore"):
        finite = (np.isfinite(pos).all(1) & np.isfinite(sca).all(1) & np.isfinite(rot).all(1)
                  & np.isfinite(opa) & np.isfinite(fea).all(1))
        q = rot / np.linalg.norm(rot, axis=1, keepdims=True)
        qw, qx, qy, qz = q.T
        # First two rows of R(q): only Sigma3's x-y block reaches the BeV (3DGS covariance R S S^T R^T).
        r0 = np.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)], 1)
        r1 = np.stack([2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)], 1)
        s2 = sca * sca
        sxx, syy, sxy = (r0 * r0 * s2).sum(1), (r1 * r1 * s2).sum(1), (r0 * r1 * s2).sum(1)
        a = syy / (res * res) + LOWPASS  # J = [[0, -1/res], [-1/res, 0]]: u along -y, v along -x
        c = sxx / (res * res) + LOWPASS
        b = sxy / (res * res)
        det = a * c - b * b
        mid = 0.5 * (a + c)
        radius = np.ceil(RADIUS_SIGMAS * np.sqrt(mid + np.sqrt(np.maximum(mid * mid - det, EIG_FLOOR))))
        con = np.stack([c / det, -b / det, a / det], 1)
        u = (grid.y_max - pos[:, 1]) / res
        v = (grid.x_max - pos[:, 0]) / res
        good = finite & np.isfinite(con).all(1) & np.isfinite(radius)
        degenerate = finite & ~((opa > 0) & (det > 0) & good)
        keep = good & (opa > 0) & (det > 0)
        rr = np.minimum(radius, _COORD_CLAMP)
        uc, vc = np.clip(u, -_COORD_CLAMP, _COORD_CLAMP), np.clip(v, -_COORD_CLAMP, _COORD_CLAMP)
        # Exact column/row ranges of the cell centres within the square |d| <= radius.
        c0, c1 = np.ceil(uc - rr - 0.5), np.floor(uc + rr - 0.5)
        r0_, r1_ = np.ceil(vc - rr - 0.5), np.floor(vc + rr - 0.5)
        inside = (c1 >= 0) & (c0 <= w - 1) & (r1_ >= 0) & (r0_ <= h - 1) & (c0 <= c1) & (r0_ <= r1_)
    stats.n_dropped_nonfinite = int((~finite).sum())
    stats.n_dropped_degenerate = int(degenerate.sum())
    stats.n_culled_outside = int((keep & ~inside).sum())
    keep &= inside
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-pos[idx, 2], kind="stable")]  # decreasing height, ties by input index
    f32 = np.float32
    # One cell of slack around the exact ranges: the per-pair test in float32 decides, lists only
    # need to be a superset.
    cr0 = np.clip(c0[idx] - 1, 0, w - 1).astype(np.int64)
    cr1 = np.clip(c1[idx] + 1, 0, w - 1).astype(np.int64)
    rr0 = np.clip(r0_[idx] - 1, 0, h - 1).astype(np.int64)
    rr1 = np.clip(r1_[idx] + 1, 0, h - 1).astype(np.int64)
    tiles, counts, starts, lists, ntx, nty = tile_lists(cr0, cr1, rr0, rr1, h, w, tile)
    return Projected(
        u=u[idx].astype(f32), v=v[idx].astype(f32),
        con_a=con[idx, 0].astype(f32), con_b=con[idx, 1].astype(f32), con_c=con[idx, 2].astype(f32),
        radius=radius[idx].astype(f32), opacity=opa[idx].astype(f32),
        features=np.ascontiguousarray(fea[idx]),
        tiles=tiles, counts=counts, starts=starts, lists=lists, ntx=ntx, nty=nty, tile=tile, h=h, w=w,
    )


def tile_lists(c0, c1, r0, r1, h, w, tile):
    """Per-tile gaussian lists from inclusive pixel ranges, gaussians given in compositing order."""
    ntx, nty = -(-w // tile), -(-h // tile)
    tx0, tx1, ty0, ty1 = c0 // tile, c1 // tile, r0 // tile, r1 // tile
    nx = tx1 - tx0 + 1
    n = nx * (ty1 - ty0 + 1)
    g = np.repeat(np.arange(len(n), dtype=np.int64), n)
    local = np.arange(g.size, dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)
    tile_id = (ty0[g] + local // nx[g]) * ntx + tx0[g] + local % nx[g]
    order = np.argsort(tile_id, kind="stable")  # stable: keeps depth order within a tile
    lists = g[order].astype(np.int32)
    counts_all = np.bincount(tile_id, minlength=ntx * nty)
    starts_all = np.cumsum(counts_all) - counts_all
    tiles = np.argsort(-counts_all, kind="stable")
    tiles = tiles[counts_all[tiles] > 0]
    return tiles, counts_all[tiles], starts_all[tiles], lists, ntx, nty


def _composite_chunk(p: Projected, tiles, idx, valid) -> tuple[np.ndarray, int]:
    """Features (B, T*T, C) of B tiles with padded candidate lists idx (B, K); and pairs composited."""
    t = p.tile
    offs = np.arange(t, dtype=np.float32) + np.float32(0.5)
    cols = (tiles % p.ntx).astype(np.float32)[:, None] * t + offs  # (B, T) pixel-centre u
    rows = (tiles // p.ntx).astype(np.float32)[:, None] * t + offs  # (B, T) pixel-centre v
    dx = cols[:, :, None] - p.u[idx][:, None, :]  # (B, Tc, K) pixel centre - mean
    dy = rows[:, :, None] - p.v[idx][:, None, :]
    rad = np.where(valid, p.radius[idx], -1.0).astype(np.float32)[:, None, :]
    # power = -0.5 (A dx^2 + C dy^2) - B dx dy, separable; the square rule folded in as -inf.
    px = np.where(np.abs(dx) <= rad, np.float32(-0.5) * p.con_a[idx][:, None, :] * dx * dx, -np.inf)
    py = np.where(np.abs(dy) <= rad, np.float32(-0.5) * p.con_c[idx][:, None, :] * dy * dy, -np.inf)
    bdx = p.con_b[idx][:, None, :] * dx
    px, py, bdx = px.astype(np.float32), py.astype(np.float32), bdx.astype(np.float32)
    power = px[:, None, :, :] + py[:, :, None, :]
    power -= bdx[:, None, :, :] * dy[:, :, None, :]
    skip = power > 0
    with np.errstate(under="ignore"):
        alpha = np.exp(power)
    alpha *= p.opacity[idx][:, None, None, :]
    np.minimum(alpha, np.float32(ALPHA_MAX), out=alpha)
    skip |= alpha < np.float32(ALPHA_MIN)
    alpha[skip] = 0
    b, k = idx.shape
    alpha = alpha.reshape(b, t * t, k)
    t_incl = np.cumprod(1 - alpha, axis=-1)
    weight = alpha
    weight[..., 1:] *= t_incl[..., :-1]  # alpha * exclusive T
    weight[t_incl < np.float32(T_MIN)] = 0
    if rows[:, -1].max() > p.h or cols[:, -1].max() > p.w:  # edge tiles: cells past the grid
        inside = (rows < p.h)[:, :, None] & (cols < p.w)[:, None, :]
        weight *= inside.reshape(b, t * t, 1)
    pairs = int(np.count_nonzero(weight))
    return np.matmul(weight, p.features[idx]), pairs


def composite(p: Projected, grid: BevGrid, stats: SplatStats, chunk_elems: int = CHUNK_ELEMS) -> np.ndarray:
    h, w = grid.shape
    c = p.features.shape[1]
    t = p.tile
    canvas = np.zeros((p.nty * p.ntx, t * t, c), np.float32)
    i, n = 0, len(p.tiles)
    while i < n:
        k = int(p.counts[i])
        j = min(n, i + max(1, chunk_elems // (t * t * k)))
        ar = np.arange(k)
        valid = ar[None, :] < p.counts[i:j, None]
        idx = p.lists[np.minimum(p.starts[i:j, None] + ar[None, :], len(p.lists) - 1)]
        idx = np.where(valid, idx, 0)
        out, pairs = _composite_chunk(p, p.tiles[i:j], idx, valid)
        canvas[p.tiles[i:j]] = out
        stats.pairs_composited += pairs
        i = j
    img = canvas.reshape(p.nty, p.ntx, t, t, c).transpose(4, 0, 2, 1, 3).reshape(c, p.nty * t, p.ntx * t)
    return np.ascontiguousarray(img[:, :h, :w])


def splat_bev(positions, scales, rotations, opacities, features, grid: BevGrid) -> tuple[np.ndarray, SplatStats]:
    """BeV map (C, H, W) float32 of the gaussians (see `gaussianbev.rasterizer.rasterize_bev`) + stats."""
    stats = SplatStats()
    p = project(positions, scales, rotations, opacities, features, grid, stats=stats)
    return composite(p, grid, stats), stats


Splatter = Callable[..., "tuple[np.ndarray, SplatStats]"]


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def get_splatter(name: str = "auto") -> Splatter:
    """`numpy`, `numba` (compiled, `pip install gaussianbev[fast]`) or `auto` (numba when installed)."""
    if name == "auto":
        name = "numba" if numba_available() else "numpy"
    if name == "numpy":
        return splat_bev
    if name == "numba":
        if not numba_available():
            raise UserError("splatter backend 'numba' needs numba: install it with pip install 'gaussianbev[fast]'")
        from .splat_numba import splat_bev_numba

        return splat_bev_numba
    raise UserError(f"unknown splatter backend '{name}' (choose numpy, numba or auto)")
