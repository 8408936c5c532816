"""Torch-free BeV splatter: the rasterizer contract (`contract`) in vectorized NumPy.

Same result as `gaussianbev.nn.rasterizer.rasterize_bev` (to float32 rounding) on clean input, plus input
hygiene for the runtime: gaussians with a non-finite parameter, non-positive opacity or a degenerate
covariance are dropped and counted (never propagated), gaussians whose square covers no cell centre
are culled, and footprints are clipped to the grid so huge scales cost at most the grid.

Vectorized by tiles (no per-gaussian or per-pixel Python loop), in the rasterizer's three stages:
`project` (gaussians sorted once by decreasing height, footprints packed into the contract's record),
`bin_tiles` (per-tile candidate lists), `composite` (tiles grouped into chunks of similar list
length, each padded to its own longest list; per chunk, alphas of all (pixel, candidate) pairs by
broadcasting, transmittance by cumprod along the list, features by one batched BLAS matmul).
`get_splatter` (the package) picks this backend or the compiled one in `numba_backend`.
"""

from __future__ import annotations

import ctypes
import glob
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..geometry.bev_grid import BevGrid, ego_to_pixel
from .contract import (
    ALPHA_MAX,
    ALPHA_MIN,
    COL_CON_A,
    COL_CON_B,
    COL_CON_C,
    COL_OPACITY,
    COL_POWER_FLOOR,
    COL_RADIUS,
    COL_U,
    COL_V,
    EIG_FLOOR,
    EXP_LO,
    LOWPASS,
    RADIUS_SIGMAS,
    RECORD_COLS,
    T_MIN,
    SplatStats,
    as_inputs,
    output_buffer,
)

TILE = 8
CHUNK_ELEMS = 1 << 18  # (pixel, candidate) pairs per chunk: keeps the temporaries in cache
_COORD_CLAMP = 1e7


@dataclass
class Footprints:
    """What `project` hands on: the kept gaussians in compositing order (decreasing height)."""

    geom: np.ndarray  # (G, RECORD_COLS) float32, the contract's per-gaussian record (COL_*)
    features: np.ndarray  # (G, C) float32, C-contiguous
    listed: np.ndarray  # (L,) int64 rows of geom that can composite (float32 opacity >= ALPHA_MIN)
    ranges: np.ndarray  # (L, 4) int64 inclusive cells c0, c1, r0, r1 the listed ones may reach
    h: int
    w: int


@dataclass
class TileLists:
    """What `bin_tiles` hands on: per-tile lists of geom rows, longest list first."""

    tiles: np.ndarray  # (n_active,) tile ids
    counts: np.ndarray  # (n_active,) list lengths
    starts: np.ndarray  # (n_active,) offsets into `lists`
    lists: np.ndarray  # (sum counts,) int32 geom rows, per tile in compositing order
    ntx: int
    nty: int
    tile: int


def project(positions, scales, rotations, opacities, features, grid: BevGrid,
            stats: SplatStats | None = None) -> Footprints:
    """NumPy twin of `gaussianbev.nn.rasterizer.project`: hygiene (counted in `stats`), footprints in
    float64 rounded once to float32, and the cells each gaussian's tile lists must cover."""
    pos, sca, rot, opa, fea = as_inputs(positions, scales, rotations, opacities, features)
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
        u, v = ego_to_pixel(pos[:, 0], pos[:, 1], *grid.pixel_map())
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
    # Tile lists only need to be a superset of the pairs the exact float32 tests accept, so they use
    # the smaller of the square and the bounding box of the alpha >= ALPHA_MIN ellipse,
    # d^T Sigma2^-1 d <= 2 ln(opacity / ALPHA_MIN), i.e. |du| <= sqrt(2 ln(o / ALPHA_MIN) Sigma_uu)
    # (float64, with slack in the threshold and 0.05 px, plus one cell around the ranges). A gaussian
    # with float32 opacity < ALPHA_MIN never composites (alpha <= opacity) and is listed nowhere.
    listed = np.flatnonzero(opa[idx].astype(f32) >= f32(ALPHA_MIN))  # rows of geom
    lidx = idx[listed]
    with np.errstate(all="ignore"):
        k = np.maximum(2.0 * np.log(opa[lidx] / ALPHA_MIN) + 2e-3, 0.0)
        eu = np.minimum(rr[lidx], np.sqrt(k * a[lidx]) + 0.05)
        ev = np.minimum(rr[lidx], np.sqrt(k * c[lidx]) + 0.05)
    ul, vl = uc[lidx], vc[lidx]
    ranges = np.empty((lidx.size, 4), np.int64)
    ranges[:, 0] = np.clip(np.ceil(ul - eu - 0.5) - 1, 0, w - 1)
    ranges[:, 1] = np.clip(np.floor(ul + eu - 0.5) + 1, 0, w - 1)
    ranges[:, 2] = np.clip(np.ceil(vl - ev - 0.5) - 1, 0, h - 1)
    ranges[:, 3] = np.clip(np.floor(vl + ev - 0.5) + 1, 0, h - 1)
    geom = np.empty((idx.size, RECORD_COLS), f32)
    oi = opa[idx]
    for j, col in ((COL_U, u[idx]), (COL_V, v[idx]), (COL_CON_A, con[idx, 0]), (COL_CON_B, con[idx, 1]),
                   (COL_CON_C, con[idx, 2]), (COL_RADIUS, radius[idx]), (COL_OPACITY, oi),
                   (COL_POWER_FLOOR, np.maximum(EXP_LO, np.log(ALPHA_MIN / oi) - 1.0))):
        geom[:, j] = col  # float64 -> float32, rounded as astype would
    return Footprints(geom=geom, features=np.ascontiguousarray(fea[idx]), listed=listed, ranges=ranges,
                      h=h, w=w)


def bin_tiles(fp: Footprints, tile: int = TILE) -> TileLists:
    """NumPy twin of `gaussianbev.nn.rasterizer.bin_tiles`: a stable sort of (gaussian, tile) pairs by
    tile, so each tile's list keeps the compositing order; tiles ordered longest list first."""
    h, w = fp.h, fp.w
    c0, c1, r0, r1 = fp.ranges.T
    ntx, nty = -(-w // tile), -(-h // tile)
    tx0, tx1, ty0, ty1 = c0 // tile, c1 // tile, r0 // tile, r1 // tile
    nx = tx1 - tx0 + 1
    n = nx * (ty1 - ty0 + 1)
    g = np.repeat(np.arange(len(n), dtype=np.int64), n)
    local = np.arange(g.size, dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)
    tile_id = (ty0[g] + local // nx[g]) * ntx + tx0[g] + local % nx[g]
    # stable: keeps depth order within a tile; on 16-bit keys NumPy's stable sort is a radix sort
    # (0.5 ms instead of 4 ms for the canonical workload's 76 K entries)
    key = tile_id.astype(np.uint16) if ntx * nty <= 1 << 16 else tile_id
    order = np.argsort(key, kind="stable")
    lists = fp.listed[g[order]].astype(np.int32)  # entries of `listed` -> rows of geom
    counts_all = np.bincount(tile_id, minlength=ntx * nty)
    starts_all = np.cumsum(counts_all) - counts_all
    tiles = np.argsort(-counts_all, kind="stable")
    tiles = tiles[counts_all[tiles] > 0]
    return TileLists(tiles=tiles, counts=counts_all[tiles], starts=starts_all[tiles], lists=lists,
                     ntx=ntx, nty=nty, tile=tile)


def _composite_chunk(fp: Footprints, bins: TileLists, tiles, idx, valid) -> tuple[np.ndarray, int]:
    """Features (B, C, T*T) of B tiles with padded candidate lists idx (B, K); and pairs composited.

    Layout (K, B, T*T): candidates outermost, so each step of the transmittance scan multiplies two
    contiguous (B, T*T) slabs (a Python loop over K; ~2x faster than `multiply.accumulate` along a
    middle axis, same products); BLAS takes the gathered features as a transposed operand and the
    weights as a strided one, and the result comes out channel-major, as the (C, H, W) map wants it.
    """
    t, ntx = bins.tile, bins.ntx
    f32 = np.float32
    offs = np.arange(t, dtype=f32) + f32(0.5)
    cols = (tiles % ntx).astype(f32)[:, None] * t + offs  # (B, T) pixel-centre u
    rows = (tiles // ntx).astype(f32)[:, None] * t + offs  # (B, T) pixel-centre v
    if rows[:, -1].max() > fp.h or cols[:, -1].max() > fp.w:  # edge tiles: no cell past the grid
        cols = np.where(cols < fp.w, cols, f32(np.inf))
        rows = np.where(rows < fp.h, rows, f32(np.inf))
    ik = idx.T
    g = fp.geom[ik]  # (K, B, RECORD_COLS): one gather of the per-gaussian records
    dx = cols - g[:, :, COL_U, None]  # (K, B, Tc) pixel centre - mean
    dy = rows - g[:, :, COL_V, None]  # (K, B, Tr)
    rad = np.where(valid.T, g[:, :, COL_RADIUS], f32(-1.0))[:, :, None]
    # power = -0.5 (A dx^2 + C dy^2) - B dx dy, separable; the square rule folded in as -inf.
    with np.errstate(invalid="ignore"):
        inx, iny = np.abs(dx) <= rad, np.abs(dy) <= rad
        px = np.where(inx, f32(-0.5) * g[:, :, COL_CON_A, None] * dx * dx, f32(-np.inf))
        py = np.where(iny, f32(-0.5) * g[:, :, COL_CON_C, None] * dy * dy, f32(-np.inf))
        bdx = np.where(inx, g[:, :, COL_CON_B, None] * dx, f32(0))
        dy = np.where(iny, dy, f32(0))
    k, b = ik.shape
    power = px[:, :, None, :] + py[:, :, :, None]  # (K, B, Tr, Tc)
    power -= bdx[:, :, None, :] * dy[:, :, :, None]
    with np.errstate(under="ignore"):
        alpha = np.exp(power)
    alpha *= g[:, :, COL_OPACITY, None, None]
    np.minimum(alpha, f32(ALPHA_MAX), out=alpha)
    alpha *= alpha >= f32(ALPHA_MIN)
    positive = power > 0  # float32 rounding can push the power of a near-degenerate footprint above 0
    if positive.any():
        alpha[positive] = 0
    alpha = alpha.reshape(k, b, t * t)
    t_incl = np.subtract(f32(1), alpha)
    for j in range(1, k):  # inclusive transmittance, front to back
        np.multiply(t_incl[j], t_incl[j - 1], out=t_incl[j])
    weight = alpha
    weight[1:] *= t_incl[:-1]  # alpha * exclusive T
    weight *= t_incl >= f32(T_MIN)
    pairs = int(np.count_nonzero(weight))
    return np.matmul(fp.features[idx].transpose(0, 2, 1), weight.transpose(1, 0, 2)), pairs


def _chunks(bins: TileLists, chunk_elems: int):
    """(tile slice, padded index (B, K), validity (B, K)) per chunk of tiles with similar list length."""
    t, i, n = bins.tile, 0, len(bins.tiles)
    while i < n:
        k = int(bins.counts[i])
        j = min(n, i + max(1, chunk_elems // (t * t * k)))
        ar = np.arange(k)
        valid = ar[None, :] < bins.counts[i:j, None]
        at = np.minimum(bins.starts[i:j, None] + ar[None, :], len(bins.lists) - 1)
        idx = np.where(valid, bins.lists[at], 0)
        yield slice(i, j), idx, valid
        i = j


def composite(fp: Footprints, bins: TileLists, grid: BevGrid, stats: SplatStats,
              chunk_elems: int = CHUNK_ELEMS, out: np.ndarray | None = None,
              threads: int | None = None) -> np.ndarray:
    """NumPy twin of `gaussianbev.nn.rasterizer.composite`: chunks of similar-length tiles into `out`.

    Chunks run on `threads` Python threads (NumPy and BLAS release the GIL) with BLAS itself
    single-threaded: its threads only add sync overhead on these small per-tile matmuls, and thrash
    badly when the cores are shared."""
    h, w = grid.shape
    c = fp.features.shape[1]
    out = output_buffer(out, c, grid)
    t, ntx, nty = bins.tile, bins.ntx, bins.nty
    direct = h == nty * t and w == ntx * t  # tiles cover the grid exactly: write into out
    if direct:
        out5 = out.reshape(c, nty, t, ntx, t)  # a view: (C, tile row, row, tile column, column)
        empty = np.setdiff1d(np.arange(nty * ntx), bins.tiles)
        out5[:, empty // ntx, :, empty % ntx, :] = 0
    else:
        canvas = np.zeros((nty * ntx, c, t * t), np.float32)

    def run(chunk) -> int:
        sl, idx, valid = chunk
        tiles = bins.tiles[sl]
        res, pairs = _composite_chunk(fp, bins, tiles, idx, valid)
        if direct:  # disjoint tiles per chunk: threads never write the same cells
            out5[:, tiles // ntx, :, tiles % ntx, :] = res.reshape(len(tiles), c, t, t)
        else:
            canvas[tiles] = res
        return pairs

    threads = threads or min(8, os.cpu_count() or 1)
    with single_threaded_blas():
        if threads > 1 and len(bins.tiles) > 1:
            with ThreadPoolExecutor(threads) as pool:
                stats.pairs_composited += sum(pool.map(run, _chunks(bins, chunk_elems)))
        else:
            stats.pairs_composited += sum(map(run, _chunks(bins, chunk_elems)))
    if not direct:
        img = canvas.reshape(nty, ntx, c, t, t).transpose(2, 0, 3, 1, 4).reshape(c, nty * t, ntx * t)
        out[...] = img[:, :h, :w]
    return out


@lru_cache(maxsize=1)
def _openblas_threads_api():
    """(get, set) of the OpenBLAS bundled with NumPy's wheels, or None (other BLAS: left alone)."""
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*"))
    for path in libs:
        try:
            dll = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix, suffix in (("scipy_openblas", "64_"), ("scipy_openblas", ""),
                               ("openblas", "64_"), ("openblas", "")):
            get = getattr(dll, f"{prefix}_get_num_threads{suffix}", None)
            set_ = getattr(dll, f"{prefix}_set_num_threads{suffix}", None)
            if get is not None and set_ is not None:
                return get, set_
    return None


_blas_lock = threading.RLock()  # re-entrant: a nested blas_threads block (e.g. a splat inside a measurement) works


@contextmanager
def blas_threads(n: int):
    """NumPy's bundled OpenBLAS set to `n` threads inside the block (restored after); yields the
    count in effect, or None when the BLAS is not that OpenBLAS (then it is left alone)."""
    api = _openblas_threads_api()
    if api is None:
        yield None
        return
    get, set_ = api
    with _blas_lock:
        before = get()
        set_(max(1, int(n)))
        try:
            yield int(get())
        finally:
            set_(before)


def single_threaded_blas():
    return blas_threads(1)


def splat_bev(positions, scales, rotations, opacities, features, grid: BevGrid,
              out: np.ndarray | None = None, threads: int | None = None) -> tuple[np.ndarray, SplatStats]:
    """BeV map (C, H, W) float32 of the gaussians (see `gaussianbev.nn.rasterizer.rasterize_bev`) + stats.

    `out`, a (C, H, W) float32 buffer, is filled and returned instead of a new array (saves the page
    faults of a fresh 20 MB map per frame). `threads`: chunks in flight (default min(8, cpu count)).
    """
    stats = SplatStats()
    fp = project(positions, scales, rotations, opacities, features, grid, stats=stats)
    return composite(fp, bin_tiles(fp), grid, stats, out=out, threads=threads), stats
