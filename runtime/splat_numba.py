"""Compiled BeV splatter (numba, `pip install gaussianbev[fast]`): the `splat_constants` contract as loops.

Same results and stats as `splatter.splat_bev`. Three kernels: per-gaussian hygiene + footprint
(parallel), a stable counting sort of the gaussians into 16x16 tile lists (serial, small), and the
compositing, parallel over tiles: each tile keeps its pixels' feature accumulators and transmittances
in a private buffer, walks its list front to back, visits only the cells inside each gaussian's
square, and stops once every pixel is done. numba's compile cache goes to a user cache dir
(~/.cache/gaussianbev/numba or $XDG_CACHE_HOME/gaussianbev/numba), not the install dir, unless
NUMBA_CACHE_DIR is already set.
"""

from __future__ import annotations

import math
import os


def _default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "gaussianbev", "numba")


os.environ.setdefault("NUMBA_CACHE_DIR", _default_cache_dir())

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

from .bev_grid import BevGrid  # noqa: E402
from .splat_constants import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN  # noqa: E402
from .splatter import SplatStats, _as_inputs  # noqa: E402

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


@njit(parallel=True, cache=True)
def _composite(starts, lists, geo, opa32, fea, tile, ntx, nty, h, w):
    """Front-to-back compositing, parallel over tiles; returns the (C, H, W) map and pairs per tile.

    A gaussian can reach ALPHA_MIN only inside its ellipse power >= tau = ln(ALPHA_MIN / o): rows
    and, per row, columns outside it (plus a slack) are skipped without evaluating exp. Every visited
    pair is then tested exactly as in the NumPy splatter, in float32 with the same operation order.
    """
    c_dim = fea.shape[1]
    out = np.empty((c_dim, h, w), np.float32)
    n_tiles = ntx * nty
    pairs = np.zeros(n_tiles, np.int64)
    half = np.float32(-0.5)
    one = np.float32(1.0)
    amax, amin, tmin = np.float32(ALPHA_MAX), np.float32(ALPHA_MIN), np.float32(T_MIN)
    for t in prange(n_tiles):
        ty, tx = t // ntx, t % ntx
        i0, j0 = ty * tile, tx * tile
        th, tw = min(tile, h - i0), min(tile, w - j0)
        acc = np.zeros((th * tw, c_dim), np.float32)
        trans = np.ones(th * tw, np.float32)
        done = np.zeros(th * tw, np.bool_)
        n_done = 0
        n_pairs = 0
        for s in range(starts[t], starts[t + 1]):
            if n_done == th * tw:
                break
            g = lists[s]
            if geo[g, 6] >= 0:  # opacity below ALPHA_MIN: never composited
                continue
            tau = geo[g, 6] - _TAU_SLACK
            u64, v64, a64, b64, c64 = geo[g, 0], geo[g, 1], geo[g, 2], geo[g, 3], geo[g, 4]
            # rows whose centres can reach alpha >= ALPHA_MIN: dy^2 <= -2 tau Sigma_vv
            dy_max = min(math.sqrt(-2.0 * tau * geo[g, 7]), geo[g, 5]) + _SLACK
            li0 = max(0, int(math.ceil(v64 - dy_max - 0.5)) - i0)
            li1 = min(th - 1, int(math.floor(v64 + dy_max - 0.5)) - i0)
            if li0 > li1:
                continue
            det = a64 * c64 - b64 * b64
            u, v = np.float32(u64), np.float32(v64)
            ca, cb, cc, rad = np.float32(a64), np.float32(b64), np.float32(c64), np.float32(geo[g, 5])
            op = opa32[g]
            for li in range(li0, li1 + 1):
                dy = np.float32(i0 + li) + np.float32(0.5) - v
                if abs(dy) > rad:
                    continue
                # columns with power >= tau: 0.5 A dx^2 + B dy dx + 0.5 C dy^2 + tau <= 0
                dy64 = float(dy)
                disc = -dy64 * dy64 * det - 2.0 * a64 * tau
                if disc < 0:
                    disc = 0.0
                root = math.sqrt(disc) / a64 + _SLACK
                dxc = -b64 * dy64 / a64
                lj0 = max(0, int(math.ceil(u64 + dxc - root - 0.5)) - j0)
                lj1 = min(tw - 1, int(math.floor(u64 + dxc + root - 0.5)) - j0)
                py = half * cc * dy * dy
                for lj in range(lj0, lj1 + 1):
                    p = li * tw + lj
                    if done[p]:
                        continue
                    dx = np.float32(j0 + lj) + np.float32(0.5) - u
                    if abs(dx) > rad:
                        continue
                    power = half * ca * dx * dx + py
                    power -= cb * dx * dy
                    if power > 0:
                        continue
                    alpha = min(op * np.float32(math.exp(power)), amax)
                    if alpha < amin:
                        continue
                    t_new = trans[p] * (one - alpha)
                    if t_new < tmin:
                        done[p] = True
                        n_done += 1
                        continue
                    wgt = alpha * trans[p]
                    for c in range(c_dim):
                        acc[p, c] += wgt * fea[g, c]
                    trans[p] = t_new
                    n_pairs += 1
        pairs[t] = n_pairs
        for c in range(c_dim):
            for li in range(th):
                for lj in range(tw):
                    out[c, i0 + li, j0 + lj] = acc[li * tw + lj, c]
    return out, pairs


def splat_bev_numba(positions, scales, rotations, opacities, features, grid: BevGrid, tile: int = TILE):
    """Same contract and stats as `splatter.splat_bev`, compiled."""
    pos, sca, rot, opa, fea = _as_inputs(positions, scales, rotations, opacities, features)
    h, w = grid.shape
    stats = SplatStats(n_input=pos.shape[0])
    status, geo, rng = _footprints(pos, sca, rot, opa, fea, grid.x_max, grid.y_max, grid.resolution, h, w)
    stats.n_dropped_nonfinite = int((status == NONFINITE).sum())
    stats.n_dropped_degenerate = int((status == DEGENERATE).sum())
    stats.n_culled_outside = int((status == OUTSIDE).sum())
    keep = np.flatnonzero(status == OK)
    order = keep[np.argsort(-pos[keep, 2], kind="stable")]  # decreasing height, ties by index
    ntx, nty = -(-w // tile), -(-h // tile)
    starts, lists = _bin(order, rng, tile, ntx, nty)
    fea = np.ascontiguousarray(fea, dtype=np.float32)
    bev, pairs = _composite(starts, lists, geo, opa.astype(np.float32), fea, tile, ntx, nty, h, w)
    stats.pairs_composited = int(pairs.sum())
    return bev, stats


__all__ = ["splat_bev_numba", "numba"]
