"""Compiled CPU compositing for training (numba, the `fast` extra): `rasterizer.composite` as loops.

The torch compositing evaluates every (cell, candidate) pair of a chunk as dense temporaries, forward
and again in its backward; on a CPU that was a quarter of a training step. Here each tile walks its
candidate list cell by cell, front to back, stops at the 3DGS transmittance floor, and its backward
replays the same walk in reverse. Same rule and outputs as `rasterizer._CompositeTiles` (held to it
in tests/test_composite_kernel.py). One tile per thread, per-tile gradient rows summed per gaussian
in a fixed order: results do not depend on the thread count and runs repeat bit for bit.
"""

from __future__ import annotations

import contextlib
import math

import numba
import numpy as np
import torch
from numba import njit, prange

# Importing the runtime's numba backend points numba's compile cache at the user cache dir (its module
# docstring says why), whether numba was imported before it or not: this kernel shares that cache.
from ..runtime.splat import numba_backend  # noqa: F401
from ..runtime.splat.contract import ALPHA_MAX, ALPHA_MIN, T_MIN

# float32 constants keep the loops in float32, the torch path's arithmetic (numba freezes globals).
_F0, _F1, _HALF = np.float32(0.0), np.float32(1.0), np.float32(0.5)
_AMAX, _AMIN = np.float32(ALPHA_MAX), np.float32(ALPHA_MIN)


@njit(cache=numba_backend.CACHE, inline="always")
def _alpha(dx, dy, rad, a, b, c, opac):
    """(alpha, e, raw) of one candidate at one cell; alpha 0 where the contract skips it."""
    if abs(dx) > rad or abs(dy) > rad:  # the per-cell square rule
        return _F0, _F0, _F0
    power = -_HALF * (a * dx * dx + c * dy * dy) - b * dx * dy
    if power > _F0:
        return _F0, _F0, _F0
    e = math.exp(power)
    raw = opac * e
    alpha = min(raw, _AMAX)
    if alpha < _AMIN:
        return _F0, _F0, _F0
    return alpha, e, raw


@njit(cache=numba_backend.CACHE, inline="always")
def _walk(y, x, t, idx, counts, rad, u, v, ca, cb, cc, opac, ks, al, tx):
    """One cell's front-to-back walk of tile t's list: the composited candidates (positions in the
    list) in ks, their alphas in al and the transmittance in front of each in tx; returns how many."""
    n = 0
    trans = _F1
    for k in range(counts[t]):
        g = idx[t, k]
        alpha, _, _ = _alpha(x - u[g], y - v[g], rad[g], ca[g], cb[g], cc[g], opac[g])
        if alpha == _F0:
            continue
        nxt = trans * (_F1 - alpha)
        if nxt < T_MIN:  # the 3DGS stop: this one and all behind it are dropped
            break
        ks[n], al[n], tx[n] = k, alpha, trans
        n += 1
        trans = nxt
    return n


@njit(cache=numba_backend.CACHE, parallel=True)
def _forward(rows, cols, idx, counts, rad, u, v, ca, cb, cc, opac, feats, out):
    nb, tr = rows.shape
    tc = cols.shape[1]
    nc = feats.shape[1]
    kmax = idx.shape[1]
    for t in prange(nb):
        ks = np.empty(kmax, np.int64)
        al = np.empty(kmax, np.float32)
        tx = np.empty(kmax, np.float32)
        for r in range(tr):
            for q in range(tc):
                p = r * tc + q
                n = _walk(rows[t, r], cols[t, q], t, idx, counts, rad, u, v, ca, cb, cc, opac, ks, al, tx)
                for i in range(n):
                    g = idx[t, ks[i]]
                    w = al[i] * tx[i]
                    for ch in range(nc):
                        out[t, p, ch] += w * feats[g, ch]


@njit(cache=numba_backend.CACHE, parallel=True)
def _backward_tiles(rows, cols, idx, counts, rad, u, v, ca, cb, cc, opac, feats, grad, d_par, d_feats):
    """Per-(tile, candidate) gradients: d_par (B, K, 6) = u, v, A, B, C, opacity; d_feats (B, K, C)."""
    nb, tr = rows.shape
    tc = cols.shape[1]
    nc = feats.shape[1]
    kmax = idx.shape[1]
    for t in prange(nb):
        ks = np.empty(kmax, np.int64)  # the cell's composited candidates, front to back
        al = np.empty(kmax, np.float32)
        tx = np.empty(kmax, np.float32)  # transmittance in front of each
        for r in range(tr):
            for q in range(tc):
                p = r * tc + q
                n = _walk(rows[t, r], cols[t, q], t, idx, counts, rad, u, v, ca, cb, cc, opac, ks, al, tx)
                # out = sum_k alpha_k T_k f_k, T_k = prod_{j<k} (1 - alpha_j) (the 3DGS gradient):
                # dL/dalpha_k = T_k g.f_k - sum_{j>k} alpha_j T_j g.f_j / (1 - alpha_k)
                behind = _F0
                for i in range(n - 1, -1, -1):
                    k = ks[i]
                    g = idx[t, k]
                    alpha, trans = al[i], tx[i]
                    w = alpha * trans
                    gf = _F0
                    for ch in range(nc):
                        gf += grad[t, p, ch] * feats[g, ch]
                        d_feats[t, k, ch] += w * grad[t, p, ch]
                    d_alpha = gf * trans - behind / (_F1 - alpha)
                    behind += gf * w
                    dx, dy = cols[t, q] - u[g], rows[t, r] - v[g]
                    _, e, raw = _alpha(dx, dy, rad[g], ca[g], cb[g], cc[g], opac[g])
                    if raw > _AMAX:  # clamped: no gradient through the clamp
                        continue
                    d_pow = d_alpha * raw
                    d_par[t, k, 0] += d_pow * (ca[g] * dx + cb[g] * dy)  # d power / d u = A dx + B dy
                    d_par[t, k, 1] += d_pow * (cc[g] * dy + cb[g] * dx)  # d power / d v = C dy + B dx
                    d_par[t, k, 2] += -_HALF * dx * dx * d_pow
                    d_par[t, k, 3] += -dx * dy * d_pow
                    d_par[t, k, 4] += -_HALF * dy * dy * d_pow
                    d_par[t, k, 5] += d_alpha * e


@njit(cache=numba_backend.CACHE)
def _scatter(idx, counts, d_par, d_feats, g_par, g_feats):
    """Per-gaussian sums of the per-tile gradients, serially in tile order (deterministic)."""
    for t in range(idx.shape[0]):
        for k in range(counts[t]):
            g = idx[t, k]
            for j in range(d_par.shape[2]):
                g_par[g, j] += d_par[t, k, j]
            for ch in range(d_feats.shape[2]):
                g_feats[g, ch] += d_feats[t, k, ch]


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().contiguous().numpy()


@contextlib.contextmanager
def _torch_threads():
    """Run numba with torch's thread count, and keep torch's: torch's wheel ships the libgomp numba's
    OpenMP pool uses, and the pool's start sets OpenMP's count to all cores, which would silently
    change `--threads` (and, through oneDNN's work split, the numbers) for the rest of the run."""
    n = torch.get_num_threads()
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)


class CompositeTilesKernel(torch.autograd.Function):
    """`rasterizer._CompositeTiles` with the loops compiled: (B, T*T, C) features of B tiles.

    Takes the per-gaussian arrays (M,) / (M, C) and each tile's candidate list idx (B, K) with its
    length counts (B,), gathers inside, and returns per-gaussian gradients summed in a fixed order
    (torch's scatter-add behind a large gather is not deterministic on CPU). float32 CPU tensors.
    """

    @staticmethod
    def forward(ctx, rows, cols, idx, counts, radius, u, v, con_a, con_b, con_c, opac, feats):
        args = [_np(x) for x in (rows, cols, idx, counts, radius, u, v, con_a, con_b, con_c, opac, feats)]
        out = np.zeros((rows.shape[0], rows.shape[1] * cols.shape[1], feats.shape[1]), np.float32)
        with _torch_threads():
            _forward(*args, out)
        ctx.save_for_backward(rows, cols, idx, counts, radius, u, v, con_a, con_b, con_c, opac, feats)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad):
        args = [_np(x) for x in ctx.saved_tensors]
        idx, counts, feats = args[2], args[3], args[11]
        d_par = np.zeros(idx.shape + (6,), np.float32)
        d_feats = np.zeros(idx.shape + (feats.shape[1],), np.float32)
        with _torch_threads():
            _backward_tiles(*args, _np(grad.float()), d_par, d_feats)
        g_par = np.zeros((feats.shape[0], 6), np.float32)
        g_feats = np.zeros_like(feats)
        _scatter(idx, counts, d_par, d_feats, g_par, g_feats)
        g = torch.from_numpy(g_par)
        return (None, None, None, None, None, g[:, 0], g[:, 1], g[:, 2], g[:, 3], g[:, 4], g[:, 5],
                torch.from_numpy(g_feats))
