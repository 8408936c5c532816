"""Compiled BeV splatter (numba, the `fast` extra): the `contract` as loops.

Same results and stats as `numpy_backend.splat_bev`, in the same three stages: `project` (per-gaussian
hygiene + footprint, parallel), `bin_tiles` (a stable counting sort of the gaussians into 16x16 tile
lists, serial, small) and `composite`, parallel over tiles: each tile bins its list into per-row lists,
then walks each row's list front to back, one gaussian on all 16 cells of the row at a time (`_visit`),
keeps the gaussians with a non-zero weight, and composites their features (`_accumulate`), straight
into the (C, H, W) map.

The compositing has two builds with bit-identical results. The fast one (`composite_ir`) writes the
three per-row steps numba's loop vectorizer gets wrong (it unrolls 16-lane loops into scalar code)
as LLVM vector IR through `numba.extending.intrinsic`, with llvmlite's typed pointers, which a numba /
llvmlite upgrade may drop; a machine without 512-bit vectors splits the vectors (same results). The
plain one (`composite`) is ordinary numba code, the same operations in the same order (~5x slower
splat, docs/performance.md). The first splat of a process builds the fast one and checks it against the plain one
on a small scene (`_select_composite`); on any failure it runs the plain one and warns once.
GAUSSIANBEV_SPLAT_PLAIN=1 asks for the plain one.

numba's compile cache goes to a user cache dir
(~/.cache/gaussianbev/numba or $XDG_CACHE_HOME/gaussianbev/numba), not the install dir, unless
NUMBA_CACHE_DIR is already set. Where that dir cannot be written (a read-only or full cache, a file in
its place) it goes to a private temp dir (`$TMPDIR/gaussianbev-numba-<uid>`, mode 0700, ours), and
where none can be written the functions run uncached: never into the package's __pycache__, which numba
itself falls back to (`CACHE_DIR`, `CACHE`). OMP_WAIT_POLICY defaults to PASSIVE (see below).
"""

from __future__ import annotations

import math
import os
import stat
import tempfile

import numpy as np

from ..errors import warn
from ..geometry.bev_grid import BevGrid, ego_to_pixel
from ..user_cache import user_cache_dir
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


def _default_cache_dir() -> str:
    return str(user_cache_dir("numba"))


def _writable_dir(path: str) -> bool:
    """numba's own test of a cache dir (make it, write a temp file in it)."""
    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
        return True
    except OSError:
        return False


def _private_temp_dir() -> str | None:
    """A temp dir only this user owns and can write (numba's cache files are pickles: no other user's dir)."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    path = os.path.join(tempfile.gettempdir(), f"gaussianbev-numba-{uid}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or (hasattr(os, "getuid") and st.st_uid != uid) or st.st_mode & 0o022:
        return None
    return path if _writable_dir(path) else None


def _cache_dir() -> str | None:
    """Where the compiled splatter is cached: NUMBA_CACHE_DIR or the user cache, else a private temp dir,
    else None (uncached)."""
    first = os.environ.get("NUMBA_CACHE_DIR") or _default_cache_dir()
    return first if _writable_dir(first) else _private_temp_dir()


CACHE_DIR = _cache_dir()
CACHE = CACHE_DIR is not None  # the `cache=` of every njit below
if CACHE:
    os.environ["NUMBA_CACHE_DIR"] = CACHE_DIR
# numba's OpenMP workers (libgomp) otherwise spin after each parallel region and steal the cores
# from whatever runs next (the head's ONNX Runtime threads, BLAS); sleeping costs ~us per region.
# Takes effect only if this process has not started an OpenMP runtime yet; a user setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# NUMBA_CACHE_DIR and OMP_WAIT_POLICY must be set before numba is imported: so numba is imported
# only here, below the code that sets them (E402 on these two lines).
import numba  # noqa: E402
from numba import njit, prange  # noqa: E402

if CACHE and numba.config.CACHE_DIR != CACHE_DIR:  # numba was imported before this module (or with an unusable
    numba.config.CACHE_DIR = CACHE_DIR  # NUMBA_CACHE_DIR): it reads the setting per function, at decoration


TILE = 16  # tile side in cells; a tile row is one vector of LANES cells
LANES = TILE
PREFETCH_AHEAD = 8  # visits: how far ahead `_accumulate` requests feature rows
_COORD_CLAMP = 1e7
OK, NONFINITE, DEGENERATE, OUTSIDE = 0, 1, 2, 3
_SLACK = 0.05  # px, and a looser power threshold: the float64 ellipse bounds only prune,
_TAU_SLACK = 1e-3  # the exact float32 tests decide (float32 power errors are ~1e-5)
# The shared pixel map, compiled (inlined into `project`). numba's cache does not notice edits to
# bev_grid.py: clear $NUMBA_CACHE_DIR after changing `ego_to_pixel`.
_ego_to_pixel = njit(inline="always")(ego_to_pixel)


@njit(cache=CACHE)
def _clip(x):
    """Keeps a float pixel bound castable to int (huge footprints are clipped to the grid anyway)."""
    return min(max(x, -_COORD_CLAMP), _COORD_CLAMP)


@njit(parallel=True, cache=CACHE)
def project(pos, sca, rot, opa, fea, u0, v0, res, h, w):
    """numba twin of `numpy_backend.project`: per gaussian (input order) its status, its record (float64
    math as NumPy's), its inclusive tile-list cell range and the rows its alpha can reach.

    (u0, v0, res) is `BevGrid.pixel_map()`; the rows are bounded here, once per gaussian, so
    `composite` never visits a row the alpha >= ALPHA_MIN ellipse misses."""
    m = pos.shape[0]
    status = np.zeros(m, np.int8)
    geo = np.zeros((m, RECORD_COLS), np.float64)  # the contract's record (COL_*)
    rows = np.zeros((m, 2), np.int64)  # rows whose centres can reach alpha >= ALPHA_MIN (may be empty)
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
        u, v = _ego_to_pixel(pos[k, 0], pos[k, 1], u0, v0, res)
        rr = min(radius, _COORD_CLAMP)
        uc = min(max(u, -_COORD_CLAMP), _COORD_CLAMP)
        vc = min(max(v, -_COORD_CLAMP), _COORD_CLAMP)
        c0, c1 = np.ceil(uc - rr - 0.5), np.floor(uc + rr - 0.5)
        r0, r1 = np.ceil(vc - rr - 0.5), np.floor(vc + rr - 0.5)
        if c1 < 0 or c0 > w - 1 or r1 < 0 or r0 > h - 1 or c0 > c1 or r0 > r1:
            status[k] = OUTSIDE
            continue
        geo[k, COL_U], geo[k, COL_V], geo[k, COL_RADIUS], geo[k, COL_OPACITY] = u, v, radius, opa[k]
        geo[k, COL_CON_A], geo[k, COL_CON_B], geo[k, COL_CON_C] = ca, cb, cc
        tau = math.log(ALPHA_MIN / opa[k])
        geo[k, COL_POWER_FLOOR] = max(EXP_LO, tau - 1.0)  # where `_visit` clamps the power
        # dv^2 <= -2 tau Sigma_vv, bounded in float64 with slack (it only prunes: the exact float32
        # tests decide); tau >= 0 (opacity clearly below ALPHA_MIN): never composited, no rows
        tau -= _TAU_SLACK
        if tau < 0:
            dv_reach = min(math.sqrt(-2.0 * tau * c_), radius) + _SLACK
            rows[k, 0] = math.ceil(_clip(v - dv_reach - 0.5))
            rows[k, 1] = math.floor(_clip(v + dv_reach - 0.5))
        else:
            rows[k, 0], rows[k, 1] = 1, 0
        rng[k, 0] = int(min(max(c0 - 1, 0), w - 1))
        rng[k, 1] = int(min(max(c1 + 1, 0), w - 1))
        rng[k, 2] = int(min(max(r0 - 1, 0), h - 1))
        rng[k, 3] = int(min(max(r1 + 1, 0), h - 1))
    return status, geo, rng, rows


@njit(cache=CACHE)
def bin_tiles(order, rng, tile, ntx, nty):
    """numba twin of `numpy_backend.bin_tiles`: a stable counting sort of the gaussians (given in
    compositing order) into per-tile lists, all tiles in raster order (CSR `starts`, `lists`)."""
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


# float32 exp for `_visit`: Cody-Waite reduction x = n ln2 + r, |r| <= ln2/2, then a degree-7 Taylor
# polynomial (error ~5e-9 relative, well under float32's half ulp, so results differ from NumPy's exp
# by at most an ulp) and 2^n by exponent bits (libm's scalar expf would not vectorize).
_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_C = (np.float32(1.0), np.float32(1.0), np.float32(1 / 2), np.float32(1 / 6), np.float32(1 / 24),
      np.float32(1 / 120), np.float32(1 / 720), np.float32(1 / 5040))
# float32 constants keep the plain kernels' arithmetic in float32 (numba freezes globals)
_F0, _F1, _HALF, _MHALF = np.float32(0.0), np.float32(1.0), np.float32(0.5), np.float32(-0.5)
_AMAX, _AMIN, _TMIN = np.float32(ALPHA_MAX), np.float32(ALPHA_MIN), np.float32(T_MIN)


# ---- the plain build: ordinary numba code ----

@njit(cache=CACHE, inline="always")
def _visit(colc, trans, wgt, k, u, dy, py, ca, cb, rad, op, x_lo):
    """One gaussian on one tile row, lane by lane: the NumPy splatter's float32 alpha with its exact
    tests (square rule, power <= 0, alpha >= ALPHA_MIN; same operation order, no fused or reassociated
    math, so the discrete choices stay NumPy's), then the front-to-back step T' = T (1 - alpha): where
    T' < T_MIN the gaussian is not composited and the pixel stops (T' = 0, so every later weight there
    is 0). Writes wgt[k] = alpha T where composited, updates trans; returns (pairs composited, pixels
    live). `_visit_ir` is the same, operation for operation, as vector IR."""
    pairs = 0
    live = 0
    hca = _MHALF * ca
    for lj in range(LANES):
        dx = colc[lj] - u
        power = hca * dx * dx + py  # ((-0.5 A) dx) dx + py
        power = power - cb * dx * dy  # - (B dx) dy
        x = x_lo if x_lo > power else power  # Python max(power, x_lo)
        n = np.floor(x * _LOG2E + _HALF)
        r = (x - n * _LN2_HI) - n * _LN2_LO
        e = _C[7]
        for i in range(6, -1, -1):  # Horner, innermost first: C0 + r (C1 + r (... + r C7))
            e = _C[i] + r * e
        two_n = np.int32((np.int32(n) + 127) << 23).view(np.float32)  # 2^n by exponent bits
        raw = op * (e * two_n)
        alpha = _AMAX if _AMAX < raw else raw  # Python min(raw, ALPHA_MAX)
        a = alpha if (abs(dx) <= rad) & (power <= _F0) & (alpha >= _AMIN) else _F0
        tr = trans[lj]
        t_new = tr * (_F1 - a)
        go = t_new >= _TMIN
        w = a * tr if go else _F0
        tr2 = t_new if go else _F0
        trans[lj] = tr2
        wgt[k, lj] = w
        pairs += w != _F0
        live += tr2 != _F0
    return pairs, live


@njit(cache=CACHE, fastmath={"contract"})
def _accumulate(wgt, fea, gid, n, acc):
    """acc (C, LANES) = sum over k < n of fea[gid[k], :, None] * wgt[k, None, :], C a multiple of LANES.

    Accumulated in acc, visit by visit, each step a multiply-add that may fuse (`contract`, as the
    IR's `llvm.fmuladd`: fused where the machine has FMA), so the sums are `_accumulate_ir`'s bit for
    bit. Not inlined: numba's inlining would drop the fastmath flag."""
    for b in range(fea.shape[1] // LANES):
        c0 = b * LANES
        for j in range(LANES):
            for lj in range(LANES):
                acc[c0 + j, lj] = _F0
        for k in range(n):
            g = gid[k]
            for j in range(LANES):
                f = fea[g, c0 + j]
                for lj in range(LANES):
                    acc[c0 + j, lj] = f * wgt[k, lj] + acc[c0 + j, lj]


@njit(cache=CACHE)
def _row_out(acc, out, i, j0, tw):
    """acc (C', TILE) into out[:, i, j0:j0 + tw]; padded channels (see splat_bev_numba) dropped."""
    for ch in range(out.shape[0]):
        for lj in range(tw):
            out[ch, i, j0 + lj] = acc[ch, lj]


@njit(cache=CACHE, inline="always")
def _row_lists(t, starts, lists, row_rng, i0, th):
    """Tile t's list binned into per-row lists (the rows `project` bounded), depth order kept."""
    s0, s1 = starts[t], starts[t + 1]
    rows = np.empty((TILE, s1 - s0), np.int32)
    rcnt = np.zeros(TILE, np.int64)
    for s in range(s0, s1):
        g = lists[s]
        li0 = max(0, row_rng[g, 0] - i0)
        li1 = min(th - 1, row_rng[g, 1] - i0)
        for li in range(li0, li1 + 1):
            rows[li, rcnt[li]] = g
            rcnt[li] += 1
    return rows, rcnt


@njit(inline="always")
def _no_prefetch(out, i, j0, tw):
    """The plain build's `_prefetch_row`: requests nothing (prefetching needs the IR)."""


@njit(inline="always")
def _walk_tile(visit, accumulate, prefetch_row, t, out, starts, lists, geo, row_rng, fea, ntx, h, w):
    """Composite tile t row by row, each row front to back, into out; returns its pairs. The body of
    both builds: `_tile` and `_tile_ir` pass their kernels, and numba inlines this walk into each, so
    every call below is to a known function, as if written there.

    Per row, `prefetch_row` requests the row's output lines, `visit` takes each listed gaussian on all
    TILE cells (alphas, exact tests, transmittance, weights), the gaussians that composited anything
    are kept with their weight vectors, `accumulate` composites their features and `_row_out` writes
    the row.
    """
    half, one, pt5, zero = np.float32(-0.5), np.float32(1.0), np.float32(0.5), np.float32(0.0)
    ty, tx = t // ntx, t % ntx
    i0, j0 = ty * TILE, tx * TILE
    th, tw = min(TILE, h - i0), min(TILE, w - j0)
    rows, rcnt = _row_lists(t, starts, lists, row_rng, i0, th)
    n_list = starts[t + 1] - starts[t]
    wgt = np.empty((max(1, n_list), TILE), np.float32)  # the row's kept weight vectors
    gid = np.zeros(max(1, n_list) + PREFETCH_AHEAD, np.int32)  # padded: `_accumulate_ir` reads ahead
    acc = np.empty((fea.shape[1], TILE), np.float32)
    trans = np.empty(TILE, np.float32)
    colc = np.empty(TILE, np.float32)
    for lj in range(TILE):
        colc[lj] = np.float32(j0 + lj) + pt5
    n_pairs = 0
    for li in range(th):
        prefetch_row(out, i0 + li, j0, tw)
        for lj in range(TILE):
            trans[lj] = one if lj < tw else zero  # columns past the grid never composite
        cy = np.float32(i0 + li) + pt5
        n_kept = 0
        for r in range(rcnt[li]):
            g = rows[li, r]
            v = np.float32(geo[g, COL_V])
            rad = np.float32(geo[g, COL_RADIUS])
            dy = cy - v
            if abs(dy) > rad:
                continue
            u = np.float32(geo[g, COL_U])
            ca, cb = np.float32(geo[g, COL_CON_A]), np.float32(geo[g, COL_CON_B])
            cc = np.float32(geo[g, COL_CON_C])
            op = np.float32(geo[g, COL_OPACITY])
            x_lo = np.float32(geo[g, COL_POWER_FLOOR])
            py = half * cc * dy * dy
            cnt, live = visit(colc, trans, wgt, n_kept, u, dy, py, ca, cb, rad, op, x_lo)
            # kept iff cnt > 0, without a branch: cnt resolves at the end of the visit's long dependency
            # chain, and a mispredicted branch on it (~30 % of visits keep nothing) would throw away
            # the overlapped work of the following visits
            gid[n_kept] = g
            n_kept += min(cnt, 1)
            n_pairs += cnt
            if live == 0:  # every pixel of the row has stopped
                break
        accumulate(wgt, fea, gid, n_kept, acc)
        _row_out(acc, out, i0 + li, j0, tw)
    return n_pairs


@njit(cache=CACHE)
def _tile(t, out, starts, lists, geo, row_rng, fea, ntx, h, w):
    """`_walk_tile` with the plain kernels (`_visit`, `_accumulate`, no prefetch)."""
    return _walk_tile(_visit, _accumulate, _no_prefetch, t, out, starts, lists, geo, row_rng, fea, ntx, h, w)


@njit(parallel=True, cache=CACHE)
def composite(starts, lists, geo, row_rng, fea, order, ntx, h, w, out):
    """numba twin of `numpy_backend.composite`: fills out (C, H, W), tile by tile (`_tile`); pairs per
    tile. Tiles go in `order` to whichever thread is free (the caller sets a parallel chunk size of one
    tile). `composite_ir` is the same with the IR kernels."""
    n_tiles = order.shape[0]
    pairs = np.zeros(n_tiles, np.int64)
    for s in prange(n_tiles):
        t = order[s]
        pairs[t] = _tile(t, out, starts, lists, geo, row_rng, fea, ntx, h, w)
    return pairs


# ---- the fast build: the three per-row steps as LLVM vector IR (llvmlite, typed pointers) ----
# Guarded: an llvmlite without these APIs fails here or when `composite_ir` compiles, and
# `_select_composite` then runs the plain build.

try:
    import numba.extending
    from llvmlite import ir
    from numba.core import cgutils

    _F32, _I32, _I64, _I8P = ir.FloatType(), ir.IntType(32), ir.IntType(64), ir.IntType(8).as_pointer()
    _VEC = ir.VectorType(_F32, LANES)


    def _llvm_fn(builder, name, ret, args):
        """An LLVM intrinsic (or other function) declared once per module."""
        return cgutils.get_or_insert_function(builder.module, ir.FunctionType(ret, args), name)


    def _vec_at(builder, base, index):
        """Pointer to the LANES floats at base[index] (a float* plus an element offset)."""
        return builder.bitcast(builder.gep(base, [index]), _VEC.as_pointer())


    def _splat(builder, x):
        """A scalar broadcast to all LANES lanes."""
        undef = ir.Constant(_VEC, None)
        lane0 = builder.insert_element(undef, x, ir.Constant(_I32, 0))
        return builder.shuffle_vector(lane0, undef, ir.Constant(ir.VectorType(_I32, LANES), [0] * LANES))


    def _unpack(context, builder, signature, args):
        """An intrinsic's arguments: array structs (.data, .shape) for arrays, plain values otherwise."""
        return [context.make_array(ty)(context, builder, a) if isinstance(ty, numba.types.Array) else a
                for ty, a in zip(signature.args, args)]


    def _prefetch(builder, base, index, write):
        """Prefetch the cache line of base[index] into all cache levels (for a write or a read)."""
        fn = _llvm_fn(builder, "llvm.prefetch.p0i8", ir.VoidType(), [_I8P, _I32, _I32, _I32])
        ptr = builder.bitcast(builder.gep(base, [index]), _I8P)
        builder.call(fn, [ptr, ir.Constant(_I32, int(write)), ir.Constant(_I32, 3), ir.Constant(_I32, 1)])


    @numba.extending.intrinsic
    def _accumulate_ir(typingctx, wgt_t, fea_t, gid_t, n_t, acc_t):
        """acc (C, LANES) = sum over k < n of fea[gid[k], :, None] * wgt[k, None, :], C a multiple of LANES.

        The register-blocked core of the compositing, emitted as LLVM IR because numba has no vector
        types: per block of LANES channels the LANES x LANES accumulators (one <LANES x float> per
        channel, across the row's pixels) live in registers for the whole list, and each visit costs one
        vector load of its weights plus LANES broadcast-FMAs. Written to memory once per block, already
        channel-major, as the (C, H, W) map wants it. A narrower machine splits the vectors (slower, same
        result).
        """
        sig = numba.types.void(wgt_t, fea_t, gid_t, n_t, acc_t)

        def codegen(context, builder, signature, args):
            wgt, fea, gid, n, acc = _unpack(context, builder, signature, args)
            i64, vec = _I64, _VEC
            lanes = ir.Constant(i64, LANES)
            chans = builder.extract_value(fea.shape, 1)
            fmuladd = _llvm_fn(builder, f"llvm.fmuladd.v{LANES}f32", vec, [vec, vec, vec])
            slots = [cgutils.alloca_once(builder, vec) for _ in range(LANES)]  # promoted to registers
            with cgutils.for_range(builder, builder.udiv(chans, lanes)) as block:
                c0 = builder.mul(block.index, lanes)
                for s in slots:
                    builder.store(ir.Constant(vec, None), s)
                with cgutils.for_range(builder, n) as visit:
                    k = visit.index
                    ahead = builder.add(k, ir.Constant(i64, PREFETCH_AHEAD))  # gid is padded past n
                    ga = builder.sext(builder.load(builder.gep(gid.data, [ahead])), i64)
                    _prefetch(builder, fea.data, builder.add(builder.mul(ga, chans), c0), write=False)
                    wv = builder.load(_vec_at(builder, wgt.data, builder.mul(k, lanes)), align=4)
                    g = builder.sext(builder.load(builder.gep(gid.data, [k])), i64)
                    row = builder.gep(fea.data, [builder.add(builder.mul(g, chans), c0)])
                    for j, s in enumerate(slots):
                        f = builder.load(builder.gep(row, [ir.Constant(i64, j)]))
                        builder.store(builder.call(fmuladd, [_splat(builder, f), wv, builder.load(s)]), s)
                for j, s in enumerate(slots):
                    dst = _vec_at(builder, acc.data, builder.mul(builder.add(c0, ir.Constant(i64, j)), lanes))
                    builder.store(builder.load(s), dst, align=4)
            return context.get_dummy_value()

        return sig, codegen


    @numba.extending.intrinsic
    def _visit_ir(typingctx, colc_t, trans_t, wgt_t, k_t, u_t, dy_t, py_t, ca_t, cb_t, rad_t, op_t, xlo_t):
        """One gaussian on one tile row, all LANES pixels at once, as vector IR (numba turns such short
        loops into scalar code): the NumPy splatter's float32 alpha with its exact tests (square rule,
        power <= 0, alpha >= ALPHA_MIN; same operation order, no fused or reassociated math, so the
        discrete choices stay NumPy's), then the front-to-back step T' = T (1 - alpha): where T' < T_MIN
        the gaussian is not composited and the pixel stops (T' = 0, so every later weight there is 0).
        Writes wgt[k] = alpha T where composited, updates trans; returns (pairs composited, pixels live).
        """
        sig = numba.types.UniTuple(numba.types.int64, 2)(colc_t, trans_t, wgt_t, k_t, u_t, dy_t, py_t, ca_t,
                                                         cb_t, rad_t, op_t, xlo_t)

        def codegen(context, builder, signature, args):
            colc, trans, wgt, k, u, dy, py, ca, cb, rad, op, x_lo = _unpack(context, builder, signature, args)
            i64, vec = _I64, _VEC
            ivec = ir.VectorType(_I32, LANES)
            zero_i = ir.Constant(i64, 0)

            def const(x):
                return ir.Constant(vec, [float(np.float32(x))] * LANES)

            def splat(x):
                return _splat(builder, x)

            def vfun(name, *xs):
                return builder.call(_llvm_fn(builder, f"llvm.{name}.v{LANES}f32", vec, [vec] * len(xs)), list(xs))

            mul, add, sub = builder.fmul, builder.fadd, builder.fsub
            zero = const(0.0)
            dx = sub(builder.load(_vec_at(builder, colc.data, zero_i), align=4), splat(u))
            power = add(mul(mul(mul(const(-0.5), splat(ca)), dx), dx), splat(py))  # ((-0.5 A) dx) dx + py
            power = sub(power, mul(mul(splat(cb), dx), splat(dy)))  # - (B dx) dy
            xl = splat(x_lo)
            x = builder.select(builder.fcmp_ordered(">", xl, power), xl, power)  # Python max(power, x_lo)
            n = vfun("floor", add(mul(x, const(_LOG2E)), const(0.5)))
            r = sub(sub(x, mul(n, const(_LN2_HI))), mul(n, const(_LN2_LO)))
            e = const(_C[7])
            for cf in _C[6::-1]:  # Horner, innermost first: C0 + r (C1 + r (... + r C7))
                e = add(const(cf), mul(r, e))
            two_n = builder.bitcast(builder.shl(builder.add(builder.fptosi(n, ivec), ir.Constant(ivec, [127] * LANES)),
                                                ir.Constant(ivec, [23] * LANES)), vec)
            raw = mul(splat(op), mul(e, two_n))
            amax = const(ALPHA_MAX)
            alpha = builder.select(builder.fcmp_ordered("<", amax, raw), amax, raw)  # Python min(raw, amax)
            ok = builder.and_(builder.and_(builder.fcmp_ordered("<=", vfun("fabs", dx), splat(rad)),
                                           builder.fcmp_ordered("<=", power, zero)),
                              builder.fcmp_ordered(">=", alpha, const(ALPHA_MIN)))
            a = builder.select(ok, alpha, zero)
            tptr = _vec_at(builder, trans.data, zero_i)
            tr = builder.load(tptr, align=4)
            t_new = mul(tr, sub(const(1.0), a))
            go = builder.fcmp_ordered(">=", t_new, const(T_MIN))
            wv = builder.select(go, mul(a, tr), zero)
            tr2 = builder.select(go, t_new, zero)
            builder.store(tr2, tptr, align=4)
            builder.store(wv, _vec_at(builder, wgt.data, builder.mul(k, ir.Constant(i64, LANES))), align=4)
            mask = ir.IntType(LANES)
            ctpop = _llvm_fn(builder, f"llvm.ctpop.i{LANES}", mask, [mask])

            def count(bits):
                return builder.zext(builder.call(ctpop, [builder.bitcast(bits, mask)]), i64)

            pairs = count(builder.fcmp_unordered("!=", wv, zero))
            live = count(builder.fcmp_unordered("!=", tr2, zero))
            return context.make_tuple(builder, signature.return_type, [pairs, live])

        return sig, codegen


    @numba.extending.intrinsic
    def _prefetch_row(typingctx, out_t, i_t, j0_t, tw_t):
        """Prefetch-for-write of out[:, i, j0:j0 + tw]: a row's C segments lie in C different pages of the
        (C, H, W) map, and stores missing the cache drain one at a time (measured: ~115 cycles per
        segment, more than all of the row's compositing), so they are requested while the row computes."""
        sig = numba.types.void(out_t, i_t, j0_t, tw_t)

        def codegen(context, builder, signature, args):
            out, i, j0, tw = _unpack(context, builder, signature, args)
            h = builder.extract_value(out.shape, 1)
            w = builder.extract_value(out.shape, 2)
            first = builder.add(builder.mul(i, w), j0)
            last = builder.add(first, builder.sub(tw, ir.Constant(_I64, 1)))
            with cgutils.for_range(builder, builder.extract_value(out.shape, 0)) as ch:
                plane = builder.mul(ch.index, builder.mul(h, w))
                for off in (first, last):  # a 16-cell segment may straddle two lines
                    _prefetch(builder, out.data, builder.add(plane, off), write=True)
            return context.get_dummy_value()

        return sig, codegen

    _IR_ERROR: Exception | None = None
except Exception as e:  # noqa: BLE001 (any failure means: no IR build here)
    _IR_ERROR = e


@njit(cache=CACHE)
def _tile_ir(t, out, starts, lists, geo, row_rng, fea, ntx, h, w):
    """`_walk_tile` with the IR kernels: `_visit_ir` on all TILE cells at once, `_accumulate_ir` with
    the row's accumulators in registers, `_prefetch_row` requesting the row's output lines first."""
    return _walk_tile(_visit_ir, _accumulate_ir, _prefetch_row, t, out, starts, lists, geo, row_rng, fea, ntx,
                      h, w)


@njit(parallel=True, cache=CACHE)
def composite_ir(starts, lists, geo, row_rng, fea, order, ntx, h, w, out):
    """`composite` with `_tile_ir`."""
    n_tiles = order.shape[0]
    pairs = np.zeros(n_tiles, np.int64)
    for s in prange(n_tiles):
        t = order[s]
        pairs[t] = _tile_ir(t, out, starts, lists, geo, row_rng, fea, ntx, h, w)
    return pairs


# ---- which build this process runs ----

PLAIN_ENV = "GAUSSIANBEV_SPLAT_PLAIN"  # =1: run the plain build (no IR compile, no warning)
_composite_kernel = None  # the build `_select_composite` chose (once per process)
build = None  # its name, "ir" or "plain", once chosen


def _ir_check() -> None:
    """Build `composite_ir` and hold it to `composite` on a small scene (partial tiles, padded
    channels): raises on a failed build or on any difference."""
    from .workload import canonical_workload

    wl = canonical_workload(seed=0, m=300, c=20, grid=BevGrid(-9.0, 9.0, -8.0, 9.5, 0.5))
    _, args, c = _stages(*wl.arrays(), wl.grid)
    maps = []
    for kernel in (composite_ir, composite):
        out = np.full((c,) + wl.grid.shape, np.nan, np.float32)
        maps.append((kernel(*args, out), out))
    (pairs_ir, map_ir), (pairs, map_plain) = maps
    if not (np.array_equal(pairs_ir, pairs) and np.array_equal(map_ir, map_plain)):
        raise ArithmeticError("its map differs from the plain build's on the check scene")


def _select_composite():
    """The compositing build of this process, chosen on first use: `composite_ir` when it builds and
    matches `composite` bit for bit (`_ir_check`), else `composite` with one warning saying why;
    `composite` without a check when GAUSSIANBEV_SPLAT_PLAIN=1."""
    global _composite_kernel, build
    if _composite_kernel is None:
        why = None
        if os.environ.get(PLAIN_ENV, "") not in ("", "0"):
            _composite_kernel, build = composite, "plain"
            return _composite_kernel
        try:
            if _IR_ERROR is not None:
                raise _IR_ERROR
            _ir_check()
        except Exception as e:  # noqa: BLE001 (any failure of the IR build means the plain build)
            why = f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"
        if why is None:
            _composite_kernel, build = composite_ir, "ir"
        else:
            _composite_kernel, build = composite, "plain"
            warn(f"numba splatter: its vector-IR compositing does not work with numba {numba.__version__} "
                 f"({why}); running the plain-numba build (same results, ~5x slower)")
    return _composite_kernel


def _stages(positions, scales, rotations, opacities, features, grid: BevGrid):
    """`project` and `bin_tiles`: (stats, the compositing's arguments but `out`, C)."""
    pos, sca, rot, opa, fea = as_inputs(positions, scales, rotations, opacities, features)
    h, w = grid.shape
    stats = SplatStats(n_input=pos.shape[0])
    status, geo, rng, row_rng = project(pos, sca, rot, opa, fea, *grid.pixel_map(), h, w)
    stats.n_dropped_nonfinite = int((status == NONFINITE).sum())
    stats.n_dropped_degenerate = int((status == DEGENERATE).sum())
    stats.n_culled_outside = int((status == OUTSIDE).sum())
    keep = np.flatnonzero(status == OK)
    order = keep[np.argsort(-pos[keep, 2], kind="stable")]  # decreasing height, ties by index
    ntx, nty = -(-w // TILE), -(-h // TILE)
    starts, lists = bin_tiles(order, rng, TILE, ntx, nty)
    c = fea.shape[1]
    fea = np.ascontiguousarray(fea, dtype=np.float32)
    if c % LANES:  # `_accumulate` works in blocks of LANES channels: zero-pad the rest
        fea = np.pad(fea, ((0, 0), (0, -fea.shape[1] % LANES)))
    # Tiles in raster order, handed out one at a time to whichever thread is free: neighbouring tiles
    # complete each other's output cache lines while those are still cached (3-4 ms better than
    # longest-list-first on one core here; the dynamic hand-out keeps the threads balanced).
    tiles = np.arange(ntx * nty)
    return stats, (starts, lists, geo, row_rng, fea, tiles, ntx, h, w), c


def splat_bev_numba(positions, scales, rotations, opacities, features, grid: BevGrid,
                    out: np.ndarray | None = None, threads: int | None = None):
    """Same contract and stats as `numpy_backend.splat_bev`, compiled; `out` (C, H, W) float32 is reused.
    `threads`: numba threads for this call (default: numba's current setting)."""
    kernel = _select_composite()
    stats, args, c = _stages(positions, scales, rotations, opacities, features, grid)
    bev = output_buffer(out, c, grid)
    previous = numba.set_parallel_chunksize(1)
    previous_threads = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        pairs = kernel(*args, bev)
    finally:
        numba.set_parallel_chunksize(previous)
        numba.set_num_threads(previous_threads)
    stats.pairs_composited = int(pairs.sum())
    return bev, stats


__all__ = ["splat_bev_numba"]
