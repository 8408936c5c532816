"""Compiled BeV splatter (numba, `pip install gaussianbev[fast]`): the `splat_constants` contract as loops.

Same results and stats as `splatter.splat_bev`. Three kernels: per-gaussian hygiene + footprint
(parallel), a stable counting sort of the gaussians into 16x16 tile lists (serial, small), and the
compositing, parallel over tiles: each tile bins its list into per-row lists, then walks each row's
list front to back with the row's feature accumulators (TILE, C) in a private L1-sized buffer,
visits only the cells inside each gaussian's square and alpha ellipse, stops once every pixel of
the row is done, and writes the row into the (C, H, W) map. numba's compile cache goes to a user cache dir
(~/.cache/gaussianbev/numba or $XDG_CACHE_HOME/gaussianbev/numba), not the install dir, unless
NUMBA_CACHE_DIR is already set; OMP_WAIT_POLICY defaults to PASSIVE (see below).
"""

from __future__ import annotations

import math
import os


def _default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "gaussianbev", "numba")


os.environ.setdefault("NUMBA_CACHE_DIR", _default_cache_dir())
# numba's OpenMP workers (libgomp) otherwise spin after each parallel region and steal the cores
# from whatever runs next (the head's ONNX Runtime threads, BLAS); sleeping costs ~us per region.
# Takes effect only if this process has not started an OpenMP runtime yet; a user setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba
import numba.extending
import numpy as np
from numba import njit, prange

from .bev_grid import BevGrid
from .splat_constants import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN
from .splatter import SplatStats, _as_inputs, output_buffer

TILE = 16
_COORD_CLAMP = 1e7
OK, NONFINITE, DEGENERATE, OUTSIDE = 0, 1, 2, 3


@njit(parallel=True, cache=True)
def _footprints(pos, sca, rot, opa, fea, x_max, y_max, res, h, w):
    """Per gaussian: status, mean (u, v), conic, radius, inclusive cell ranges (float64 math as NumPy)."""
    m = pos.shape[0]
    status = np.zeros(m, np.int8)
    geo = np.zeros((m, 8), np.float64)  # u, v, A, B, C, radius, tau = ln(ALPHA_MIN / o), Sigma2_vv
    rng = np.zeros((m, 4), np.int64)  # c0, c1, r0, r1 (one cell of slack, clipped to the grid)
    for k in prange(m):
        finite = True
        for a in range(3):
            if not (math.isfinite(pos[k, a]) and math.isfinite(sca[k, a])):
                finite = False
        for a in range(4):
            if not math.isfinite(rot[k, a]):
                finite = False
        if not math.isfinite(opa[k]):
            finite = False
        for c in range(fea.shape[1]):
            if not math.isfinite(fea[k, c]):
                finite = False
        if not finite:
            status[k] = NONFINITE
            continue
        n = math.sqrt(rot[k, 0] ** 2 + rot[k, 1] ** 2 + rot[k, 2] ** 2 + rot[k, 3] ** 2)
        qw, qx, qy, qz = rot[k, 0] / n, rot[k, 1] / n, rot[k, 2] / n, rot[k, 3] / n
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        s0, s1, s2 = sca[k, 0] * sca[k, 0], sca[k, 1] * sca[k, 1], sca[k, 2] * sca[k, 2]
        sxx = r00 * r00 * s0 + r01 * r01 * s1 + r02 * r02 * s2
        syy = r10 * r10 * s0 + r11 * r11 * s1 + r12 * r12 * s2
        sxy = r00 * r10 * s0 + r01 * r11 * s1 + r02 * r12 * s2
        a_ = syy / (res * res) + LOWPASS
        c_ = sxx / (res * res) + LOWPASS
        b_ = sxy / (res * res)
        det = a_ * c_ - b_ * b_
        if not (opa[k] > 0 and det > 0):
            status[k] = DEGENERATE
            continue
        mid = 0.5 * (a_ + c_)
        radius = np.ceil(RADIUS_SIGMAS * math.sqrt(mid + math.sqrt(max(mid * mid - det, EIG_FLOOR))))
        ca, cb, cc = c_ / det, -b_ / det, a_ / det
        if not (math.isfinite(ca) and math.isfinite(cb) and math.isfinite(cc) and math.isfinite(radius)):
            status[k] = DEGENERATE
            continue
        u = (y_max - pos[k, 1]) / res
        v = (x_max - pos[k, 0]) / res
        rr = min(radius, _COORD_CLAMP)
        uc = min(max(u, -_COORD_CLAMP), _COORD_CLAMP)
        vc = min(max(v, -_COORD_CLAMP), _COORD_CLAMP)
        c0, c1 = np.ceil(uc - rr - 0.5), np.floor(uc + rr - 0.5)
        r0, r1 = np.ceil(vc - rr - 0.5), np.floor(vc + rr - 0.5)
        if c1 < 0 or c0 > w - 1 or r1 < 0 or r0 > h - 1 or c0 > c1 or r0 > r1:
            status[k] = OUTSIDE
            continue
        geo[k, 0], geo[k, 1], geo[k, 2], geo[k, 3], geo[k, 4], geo[k, 5] = u, v, ca, cb, cc, radius
        geo[k, 6], geo[k, 7] = math.log(ALPHA_MIN / opa[k]), c_
        rng[k, 0] = int(min(max(c0 - 1, 0), w - 1))
        rng[k, 1] = int(min(max(c1 + 1, 0), w - 1))
        rng[k, 2] = int(min(max(r0 - 1, 0), h - 1))
        rng[k, 3] = int(min(max(r1 + 1, 0), h - 1))
    return status, geo, rng


@njit(cache=True)
def _bin(order, rng, tile, ntx, nty):
    """Stable counting sort of the gaussians (given in compositing order) into per-tile lists."""
    counts = np.zeros(ntx * nty + 1, np.int64)
    for g in order:
        for ty in range(rng[g, 2] // tile, rng[g, 3] // tile + 1):
            for tx in range(rng[g, 0] // tile, rng[g, 1] // tile + 1):
                counts[ty * ntx + tx + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    lists = np.empty(starts[-1], np.int32)
    for g in order:
        for ty in range(rng[g, 2] // tile, rng[g, 3] // tile + 1):
            for tx in range(rng[g, 0] // tile, rng[g, 1] // tile + 1):
                t = ty * ntx + tx
                lists[fill[t]] = g
                fill[t] += 1
    return starts, lists


_SLACK = 0.05  # px, and a looser power threshold: the float64 ellipse bounds only prune,
_TAU_SLACK = 1e-3  # the exact float32 tests decide (float32 power errors are ~1e-5)

# float32 exp for the 16-lane row loop: libm's scalar expf would not vectorize. Cody-Waite reduction
# x = n ln2 + r, |r| <= ln2/2, then a degree-7 Taylor polynomial (error ~5e-9 relative, well under
# float32's half ulp, so results differ from NumPy's exp by at most an ulp) and 2^n by exponent bits.
_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_EXP_LO = np.float32(-87.0)  # exp below this is < 1e-38: treated as exp(-87), far below ALPHA_MIN
_C = (np.float32(1.0), np.float32(1.0), np.float32(1 / 2), np.float32(1 / 6), np.float32(1 / 24),
      np.float32(1 / 120), np.float32(1 / 720), np.float32(1 / 5040))


@numba.extending.intrinsic
def _as_f32(typingctx, x):
    """Reinterprets an int32's bits as a float32 (a bitcast LLVM keeps inside vectorized loops)."""
    sig = numba.types.float32(numba.types.int32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(numba.types.float32))

    return sig, codegen


@njit(cache=True)
def _clip(x):
    """Keeps a float pixel bound castable to int (huge footprints are clipped to the grid anyway)."""
    return min(max(x, -_COORD_CLAMP), _COORD_CLAMP)


@njit(fastmath=True, cache=True)
def _axpy(acc, p, a, fea, g):
    """acc[p] += a fea[g] over the C channels (fastmath lets LLVM vectorize; not the alpha math)."""
    for c in range(fea.shape[1]):
        acc[p, c] += a * fea[g, c]


@njit(cache=True)
def _row_out(acc, out, i, j0, tw):
    """One tile row's accumulators (TILE, C) into out[:, i, j0:j0 + tw] (the (C, H, W) layout)."""
    for c in range(acc.shape[1]):
        for lj in range(tw):
            out[c, i, j0 + lj] = acc[lj, c]


@njit(cache=True)
def _tile(t, acc, out, starts, lists, geo, opa32, fea, ntx, h, w):
    """Composite tile t row by row, each row front to back, into out; returns its pairs.

    Rows outermost: one row's accumulators (TILE, C) stay in L1 (the whole tile's would not), and a
    gaussian's feature row, read once per row, serves all its pixels there. A first pass bins the
    tile's list into per-row lists (rows whose centres can reach alpha >= ALPHA_MIN, bounded in
    float64 with slack, so it only prunes). Per gaussian and row, the powers, exps, alphas and the
    exact float32 tests of the NumPy splatter (square rule, power <= 0, alpha >= ALPHA_MIN) for all
    TILE columns are one branch-free (vectorized) loop, plain float32 math (no fastmath: the discrete
    choices stay those of NumPy); a short sequential loop then runs the transmittance test and the
    feature axpy (fastmath) over the columns inside the gaussian's alpha ellipse.
    """
    half, one, pt5 = np.float32(-0.5), np.float32(1.0), np.float32(0.5)
    amax, amin, tmin = np.float32(ALPHA_MAX), np.float32(ALPHA_MIN), np.float32(T_MIN)
    ty, tx = t // ntx, t % ntx
    i0, j0 = ty * TILE, tx * TILE
    th, tw = min(TILE, h - i0), min(TILE, w - j0)
    s0, s1 = starts[t], starts[t + 1]
    rows = np.empty((TILE, s1 - s0), np.int32)  # per-row lists (indices into `lists`), depth order kept
    rcnt = np.zeros(TILE, np.int64)
    for s in range(s0, s1):
        g = lists[s]
        tau = geo[g, 6] - _TAU_SLACK
        if tau >= 0:  # opacity clearly below ALPHA_MIN: never composited
            continue
        v64 = geo[g, 1]
        # rows whose centres can reach alpha >= ALPHA_MIN: dy^2 <= -2 tau Sigma_vv
        dy_max = min(math.sqrt(-2.0 * tau * geo[g, 7]), geo[g, 5]) + _SLACK
        li0 = max(0, math.ceil(_clip(v64 - dy_max - 0.5)) - i0)
        li1 = min(th - 1, math.floor(_clip(v64 + dy_max - 0.5)) - i0)
        for li in range(li0, li1 + 1):
            rows[li, rcnt[li]] = s
            rcnt[li] += 1
    trans = np.empty(TILE, np.float32)
    done = np.empty(TILE, np.bool_)
    colc = np.empty(TILE, np.float32)
    for lj in range(TILE):
        colc[lj] = np.float32(j0 + lj) + pt5
    aok = np.empty(TILE, np.float32)  # alpha where the exact float32 tests pass, else 0
    zero = np.float32(0.0)
    n_pairs = 0
    for li in range(th):
        acc[:tw] = 0
        trans[:] = one
        done[:] = False
        n_done = 0
        cy = np.float32(i0 + li) + pt5
        for r in range(rcnt[li]):
            if n_done == tw:
                break
            g = lists[rows[li, r]]
            tau = geo[g, 6] - _TAU_SLACK
            u64, a64, b64, c64 = geo[g, 0], geo[g, 2], geo[g, 3], geo[g, 4]
            v = np.float32(geo[g, 1])
            rad = np.float32(geo[g, 5])
            dy = cy - v
            if abs(dy) > rad:
                continue
            # columns with power >= tau: 0.5 A dx^2 + B dy dx + 0.5 C dy^2 + tau <= 0
            dy64 = float(dy)
            det = a64 * c64 - b64 * b64
            disc = max(-dy64 * dy64 * det - 2.0 * a64 * tau, 0.0)
            root = math.sqrt(disc) / a64 + _SLACK
            dxc = -b64 * dy64 / a64
            lj0 = max(0, math.ceil(_clip(u64 + dxc - root - 0.5)) - j0)
            lj1 = min(tw - 1, math.floor(_clip(u64 + dxc + root - 0.5)) - j0)
            if lj0 > lj1:
                continue
            u = np.float32(u64)
            ca, cb, cc = np.float32(a64), np.float32(b64), np.float32(c64)
            op = opa32[g]
            py = half * cc * dy * dy
            for lj in range(TILE):  # branch-free: vectorizes
                dx = colc[lj] - u
                power = half * ca * dx * dx + py
                power -= cb * dx * dy
                x = max(power, _EXP_LO)
                n = np.floor(x * _LOG2E + pt5)
                rr = (x - n * _LN2_HI) - n * _LN2_LO
                e = _C[0] + rr * (_C[1] + rr * (_C[2] + rr * (_C[3] + rr * (_C[4] + rr * (
                    _C[5] + rr * (_C[6] + rr * _C[7]))))))
                e *= _as_f32((np.int32(n) + np.int32(127)) << 23)
                alpha = min(op * e, amax)
                ok = (abs(dx) <= rad) & (power <= 0) & (alpha >= amin)
                aok[lj] = alpha if ok else zero
            for lj in range(lj0, lj1 + 1):
                alpha = aok[lj]
                if alpha == zero or done[lj]:
                    continue
                t_new = trans[lj] * (one - alpha)
                if t_new < tmin:
                    done[lj] = True
                    n_done += 1
                    continue
                _axpy(acc, lj, alpha * trans[lj], fea, g)
                trans[lj] = t_new
                n_pairs += 1
        _row_out(acc, out, i0 + li, j0, tw)
    return n_pairs


@njit(parallel=True, cache=True)
def _composite(starts, lists, geo, opa32, fea, order, ntx, h, w, out, accs):
    """Fill out (C, H, W); pairs per tile. Tiles go in `order` to whichever thread is free (the caller
    sets a parallel chunk size of one tile), each thread reusing its row accumulator accs[i]."""
    n_tiles = order.shape[0]
    pairs = np.zeros(n_tiles, np.int64)
    for s in prange(n_tiles):
        t = order[s]
        pairs[t] = _tile(t, accs[numba.get_thread_id()], out, starts, lists, geo, opa32, fea, ntx, h, w)
    return pairs


def splat_bev_numba(positions, scales, rotations, opacities, features, grid: BevGrid,
                    out: np.ndarray | None = None, threads: int | None = None):
    """Same contract and stats as `splatter.splat_bev`, compiled; `out` (C, H, W) float32 is reused.
    `threads`: numba threads for this call (default: numba's current setting)."""
    pos, sca, rot, opa, fea = _as_inputs(positions, scales, rotations, opacities, features)
    h, w = grid.shape
    stats = SplatStats(n_input=pos.shape[0])
    status, geo, rng = _footprints(pos, sca, rot, opa, fea, grid.x_max, grid.y_max, grid.resolution, h, w)
    stats.n_dropped_nonfinite = int((status == NONFINITE).sum())
    stats.n_dropped_degenerate = int((status == DEGENERATE).sum())
    stats.n_culled_outside = int((status == OUTSIDE).sum())
    keep = np.flatnonzero(status == OK)
    order = keep[np.argsort(-pos[keep, 2], kind="stable")]  # decreasing height, ties by index
    ntx, nty = -(-w // TILE), -(-h // TILE)
    starts, lists = _bin(order, rng, TILE, ntx, nty)
    fea = np.ascontiguousarray(fea, dtype=np.float32)
    bev = output_buffer(out, fea.shape[1], grid)
    # Tiles in raster order, handed out one at a time to whichever thread is free: neighbouring tiles
    # complete each other's output cache lines while those are still cached (3-4 ms better than
    # longest-list-first on one core here; the dynamic hand-out keeps the threads balanced).
    order = np.arange(ntx * nty)
    accs = np.empty((numba.config.NUMBA_NUM_THREADS, TILE, fea.shape[1]), np.float32)
    previous = numba.set_parallel_chunksize(1)
    previous_threads = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        pairs = _composite(starts, lists, geo, opa.astype(np.float32), fea, order, ntx, h, w, bev, accs)
    finally:
        numba.set_parallel_chunksize(previous)
        numba.set_num_threads(previous_threads)
    stats.pairs_composited = int(pairs.sum())
    return bev, stats


__all__ = ["splat_bev_numba"]
