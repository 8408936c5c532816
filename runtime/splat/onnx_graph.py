"""The splatting contract (`contract`) as a standard-op ONNX graph: the splat any ONNX Runtime can run.

Why: a model dir's three pieces (generator.onnx, a Python splat, head.onnx) cannot leave this package;
with the splat written in ONNX ops (opset >= 18, no custom or contrib op) the whole model is one graph
(`engine.single_graph`) that C++, Node.js or any ONNX Runtime execution provider runs as it is.

The NumPy backend's algorithm, op for op, in its three stages:

- `project` (float64, rounded once to float32 as NumPy's record): hygiene, Sigma2, conic, radius and
  the cells each gaussian may reach (the square clipped by the bounding box of its alpha >= ALPHA_MIN
  ellipse, one cell of slack); the compositing order by TopK on height, whose ties go to the lower
  index by the ONNX spec (stable, as the contract wants).
- `bin_tiles`: a (tiles, L) coverage matrix of the L listed gaussians; NonZero lists its true entries
  in row-major order, i.e. by tile and within a tile in compositing order (a counting sort: no sort
  of pairs), scattered into (tiles, K_max) lists padded with a gaussian that never composites.
- `composite`: a Loop over chunks of CHUNK_TILES tiles, longest lists first, each padded to its own
  longest list K: alphas of all (pixel, candidate) pairs by broadcasting with the exact float32 tests
  of the other backends (same operation order), transmittance along each list as exp of an exclusive
  CumSum of log(1 - alpha) (float32: at most K terms, T to ~1e-6, finer than the other backends'
  running float32 product; the T_MIN stop as the mask T_incl >= T_MIN, the contract's equivalent
  form), features by one batched MatMul; the chunks come out as the Loop's scan output (no canvas
  carried and copied per iteration) and are scattered into the map once.

Memory is bounded by the lists, not by M x (2 R_max + 1)^2: a chunk holds CHUNK_TILES x K x TILE^2
alphas (K its longest list, at most L), the coverage matrix tiles x L booleans.

Outputs: `bev` (1, C, H, W) float32 and `splat_stats` (5,) int64: n_input, n_dropped_nonfinite,
n_dropped_degenerate, n_culled_outside, pairs_composited (`contract.SplatStats`, the same counts).
Building the graph needs the `onnx` package (`gaussianbev[graph]`); running it needs only onnxruntime.
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import UserError, install_hint
from ..geometry.bev_grid import BevGrid
from .contract import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN, SplatStats, as_inputs

OPSET = 18  # Split(num_outputs) and ReduceMax's axes input need 18, which `gbev export` writes by default
IR_VERSION = 10  # as the torch exporter writes (onnx.compose merges graphs of one IR version)
GRAPH_VERSION = "1"  # bump when the graph's arithmetic changes: it keys the composed-model cache
INPUTS = ("positions", "scales", "rotations", "opacities", "features")
OUTPUTS = ("bev", "splat_stats")
STAT_FIELDS = ("n_input", "n_dropped_nonfinite", "n_dropped_degenerate", "n_culled_outside", "pairs_composited")
TILE = 8  # tile side in cells (the NumPy backend's): lists per tile, alphas dense within a tile
CHUNK_TILES = 16  # tiles per Loop iteration: (16, K, T, T) alphas, K the chunk's longest list
_COORD_CLAMP = 1e7


def require_onnx():
    """The onnx module, or a UserError with the install hint (building graphs needs it; running does not)."""
    try:
        import onnx
    except ImportError:
        raise UserError("building the single-graph model needs the onnx package: " + install_hint("graph")) from None
    return onnx


class _Builder:
    """Nodes, initializers and fresh names under one prefix (`splat/`), so the graph merges into others."""

    def __init__(self, onnx, prefix: str = "splat/"):
        self.onnx, self.h, self.prefix = onnx, onnx.helper, prefix
        self.nodes, self.inits, self._n = [], [], 0

    def name(self, hint: str) -> str:
        self._n += 1
        return f"{self.prefix}{hint}_{self._n}"

    def const(self, value, dtype) -> str:
        arr = np.asarray(value, dtype=dtype)
        name = self.name("c")
        self.inits.append(self.onnx.numpy_helper.from_array(arr, name))
        return name

    def op(self, op_type: str, *inputs: str, n_out: int = 1, **attrs):
        outs = [self.name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(self.h.make_node(op_type, list(inputs), outs, name=outs[0], **attrs))
        return outs[0] if n_out == 1 else outs

    # shorthands, so the arithmetic below reads as the contract's formulas
    def add(self, a, b): return self.op("Add", a, b)
    def sub(self, a, b): return self.op("Sub", a, b)
    def mul(self, a, b): return self.op("Mul", a, b)
    def div(self, a, b): return self.op("Div", a, b)
    def and_(self, *xs):
        out = xs[0]
        for x in xs[1:]:
            out = self.op("And", out, x)
        return out
    def col(self, x, j: int, i64): return self.op("Gather", x, i64(j), axis=1)
    def take(self, x, idx):  # 1-D: GatherElements (ORT's Gather copies element by element, ~12x slower)
        return self.op("GatherElements", x, idx, axis=0)
    def where(self, cond, a, b): return self.op("Where", cond, a, b)


def _finite_rows(b: _Builder, x: str, f32) -> str:
    """(M,) bool: every entry of the row is finite (no NaN, no inf)."""
    bad = b.op("Or", b.op("IsNaN", x), b.op("IsInf", x))
    return b.op("Not", b.op("Greater", b.op("ReduceMax", b.op("Cast", bad, to=b.onnx.TensorProto.FLOAT),
                                               b.const([1], np.int64),
                                               keepdims=0), f32(0.0)))


def _count(b: _Builder, mask: str) -> str:
    """() int64: how many entries of a bool vector are true."""
    return b.op("ReduceSum", b.op("Cast", mask, to=b.onnx.TensorProto.INT64), keepdims=0)


def build_splat_model(grid: BevGrid, channels: int, tile: int = TILE, chunk_tiles: int = CHUNK_TILES,
                      opset: int = OPSET, ir_version: int = IR_VERSION):
    """The splat graph (an onnx ModelProto) for one BeV grid and feature width C, inputs as the generator's
    outputs (float32: positions (M,3), scales (M,3), rotations (M,4), opacities (M,1), features (M,C))."""
    onnx = require_onnx()
    from onnx import TensorProto as TP

    b = _Builder(onnx)
    h_, w_ = grid.shape
    u0, v0, res = grid.pixel_map()
    f64 = functools.partial(b.const, dtype=np.float64)
    f32 = functools.partial(b.const, dtype=np.float32)
    i64 = functools.partial(b.const, dtype=np.int64)
    DBL, FLT, I64 = TP.DOUBLE, TP.FLOAT, TP.INT64

    # -- project (numpy_backend.project): hygiene and footprints in float64 ------------------------
    finite = b.and_(*(_finite_rows(b, x, f32) for x in INPUTS))
    pos, sca, rot = (b.op("Cast", x, to=DBL) for x in ("positions", "scales", "rotations"))
    opa32 = b.op("Reshape", "opacities", i64([-1]))
    opa = b.op("Cast", opa32, to=DBL)
    q = b.div(rot, b.op("Sqrt", b.op("ReduceSum", b.mul(rot, rot), i64([1]), keepdims=1)))
    qw, qx, qy, qz = (b.col(q, j, i64) for j in range(4))
    one, two = f64(1.0), f64(2.0)

    def twice(x):
        return b.mul(two, x)

    # first two rows of R(q): only Sigma3's x-y block reaches the BeV (3DGS covariance R S S^T R^T)
    r0 = (b.sub(one, twice(b.add(b.mul(qy, qy), b.mul(qz, qz)))), twice(b.sub(b.mul(qx, qy), b.mul(qw, qz))),
          twice(b.add(b.mul(qx, qz), b.mul(qw, qy))))
    r1 = (twice(b.add(b.mul(qx, qy), b.mul(qw, qz))), b.sub(one, twice(b.add(b.mul(qx, qx), b.mul(qz, qz)))),
          twice(b.sub(b.mul(qy, qz), b.mul(qw, qx))))
    s2 = [b.mul(s, s) for s in (b.col(sca, j, i64) for j in range(3))]

    def block(ra, rb):
        terms = [b.mul(b.mul(x, y), s) for x, y, s in zip(ra, rb, s2)]
        return b.add(b.add(terms[0], terms[1]), terms[2])

    sxx, syy, sxy = block(r0, r0), block(r1, r1), block(r0, r1)
    res2 = f64(res * res)
    a = b.add(b.div(syy, res2), f64(LOWPASS))  # J = [[0, -1/res], [-1/res, 0]]: u along -y, v along -x
    c = b.add(b.div(sxx, res2), f64(LOWPASS))
    bb = b.div(sxy, res2)
    det = b.sub(b.mul(a, c), b.mul(bb, bb))
    mid = b.mul(f64(0.5), b.add(a, c))
    disc = b.op("Max", b.sub(b.mul(mid, mid), det), f64(EIG_FLOOR))
    radius = b.op("Ceil", b.mul(f64(RADIUS_SIGMAS), b.op("Sqrt", b.add(mid, b.op("Sqrt", disc)))))
    con = (b.div(c, det), b.div(b.op("Neg", bb), det), b.div(a, det))
    x_, y_ = b.col(pos, 0, i64), b.col(pos, 1, i64)
    u = b.div(b.sub(f64(u0), y_), f64(res))  # geometry.bev_grid.ego_to_pixel
    v = b.div(b.sub(f64(v0), x_), f64(res))

    def isfinite(x):
        return b.op("Not", b.op("Or", b.op("IsNaN", x), b.op("IsInf", x)))

    good = b.and_(finite, *(isfinite(x) for x in con), isfinite(radius))
    valid = b.and_(b.op("Greater", opa, f64(0.0)), b.op("Greater", det, f64(0.0)))
    keep = b.and_(good, valid)
    degenerate = b.and_(finite, b.op("Not", keep))
    rr = b.op("Min", radius, f64(_COORD_CLAMP))
    uc = b.op("Min", b.op("Max", u, f64(-_COORD_CLAMP)), f64(_COORD_CLAMP))
    vc = b.op("Min", b.op("Max", v, f64(-_COORD_CLAMP)), f64(_COORD_CLAMP))
    half = f64(0.5)
    c0, c1 = b.op("Ceil", b.sub(b.sub(uc, rr), half)), b.op("Floor", b.sub(b.add(uc, rr), half))
    q0, q1 = b.op("Ceil", b.sub(b.sub(vc, rr), half)), b.op("Floor", b.sub(b.add(vc, rr), half))
    ge, le = (lambda x, y: b.op("GreaterOrEqual", x, y)), (lambda x, y: b.op("LessOrEqual", x, y))
    inside = b.and_(ge(c1, f64(0.0)), le(c0, f64(w_ - 1)), ge(q1, f64(0.0)), le(q0, f64(h_ - 1)),
                    le(c0, c1), le(q0, q1))
    culled = b.and_(keep, b.op("Not", inside))
    keep = b.and_(keep, inside)
    # a gaussian with float32 opacity < ALPHA_MIN never composites (alpha <= opacity): listed nowhere
    listed = b.and_(keep, ge(opa32, f32(np.float32(ALPHA_MIN))))
    # cells of the alpha >= ALPHA_MIN ellipse's bounding box (slack as numpy_backend.project), clipped
    k = b.op("Max", b.add(b.mul(two, b.op("Log", b.div(opa, f64(ALPHA_MIN)))), f64(2e-3)), f64(0.0))
    eu = b.op("Min", rr, b.add(b.op("Sqrt", b.mul(k, a)), f64(0.05)))
    ev = b.op("Min", rr, b.add(b.op("Sqrt", b.mul(k, c)), f64(0.05)))

    def clip(x, hi):
        return b.op("Min", b.op("Max", x, f64(0.0)), f64(hi))

    m1 = f64(1.0)
    rc0 = clip(b.sub(b.op("Ceil", b.sub(b.sub(uc, eu), half)), m1), w_ - 1)
    rc1 = clip(b.add(b.op("Floor", b.sub(b.add(uc, eu), half)), m1), w_ - 1)
    rq0 = clip(b.sub(b.op("Ceil", b.sub(b.sub(vc, ev), half)), m1), h_ - 1)
    rq1 = clip(b.add(b.op("Floor", b.sub(b.add(vc, ev), half)), m1), h_ - 1)
    zero = f64(0.0)
    safe = [b.where(listed, x, zero) for x in (rc0, rc1, rq0, rq1)]  # NaN never reaches a Cast to int
    # the tile range of each gaussian's cells (`numpy_backend.bin_tiles`: c // tile)
    t_rng = [b.op("Cast", b.op("Floor", b.div(x, f64(float(tile)))), to=I64) for x in safe]
    # the contract's per-gaussian record, float64 rounded once to float32 (contract.COL_*)
    record = [b.op("Cast", b.where(listed, x, zero), to=FLT)
              for x in (u, v, con[0], con[1], con[2], radius, opa)]

    # compositing order: decreasing height, ties by input index (TopK's ties go to the lower index)
    z = b.where(listed, b.col("positions", 2, i64), f32(-np.inf))
    _, order = b.op("TopK", z, b.op("Shape", z), n_out=2, largest=1, sorted=1)
    order = b.op("Compress", order, b.take(listed, order), axis=0)  # (L,) listed, front to back
    n_listed = b.op("Shape", order)
    # rank L is a gaussian that never composites (radius -1 fails the square rule, opacity 0): the padding
    pad = {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0, 4: 0.0, 5: -1.0, 6: 0.0}
    rec = [b.op("Concat", b.take(x, order), f32([pad[j]]), axis=0) for j, x in enumerate(record)]
    tx0, tx1, ty0, ty1 = (b.take(x, order) for x in t_rng)

    # -- bin_tiles: per-tile lists in compositing order, from a (tiles, L) coverage matrix -----------
    ntx, nty = -(-w_ // tile), -(-h_ // tile)
    n_tiles = ntx * nty
    tid = np.arange(n_tiles)
    tile_x, tile_y = i64((tid % ntx)[:, None]), i64((tid // ntx)[:, None])
    row = lambda x: b.op("Unsqueeze", x, i64([0]))  # noqa: E731
    covers = b.and_(le(row(tx0), tile_x), le(tile_x, row(tx1)), le(row(ty0), tile_y), le(tile_y, row(ty1)))
    counts = b.op("Cast", b.op("ReduceSum", b.op("Cast", covers, to=FLT), i64([1]), keepdims=0), to=I64)  # (tiles,)
    # NonZero lists the true entries in row-major order: by tile, then by compositing rank (a counting sort)
    hits = b.op("NonZero", covers)
    hit_tile, hit_rank = (b.op("Squeeze", x, i64([0])) for x in b.op("Split", hits, n_out=2, axis=0, num_outputs=2))
    starts = b.op("CumSum", counts, i64(0), exclusive=1)
    slot = b.sub(b.op("Range", i64(0), b.op("Squeeze", b.op("Shape", hit_tile)), i64(1)), b.take(starts, hit_tile))
    k_max = b.op("ReduceMax", b.op("Concat", counts, i64([0]), axis=0), keepdims=1)
    lists = b.op("ScatterND",
                 b.op("Expand", b.op("Cast", n_listed, to=I64), b.op("Concat", i64([n_tiles]), k_max, axis=0)),
                 b.op("Concat", b.op("Unsqueeze", hit_tile, i64([1])), b.op("Unsqueeze", slot, i64([1])), axis=1),
                 hit_rank)  # (tiles, K_max) ranks, padded with L
    counts_sorted, tiles_sorted = b.op("TopK", counts, i64([n_tiles]), n_out=2, largest=1, sorted=1)
    n_active = _count(b, b.op("Greater", counts, i64(0)))
    # chunks of `chunk_tiles` tiles, longest lists first; the last chunk is filled up with a virtual tile
    # (id n_tiles: an empty list, its canvas row dropped), so every chunk has the same shape
    fill = np.full(chunk_tiles, n_tiles, np.int64)
    tiles_sorted = b.op("Concat", tiles_sorted, i64(fill), axis=0)
    counts_sorted = b.op("Concat", counts_sorted, i64(np.zeros(chunk_tiles, np.int64)), axis=0)
    lists = b.op("Concat", lists,
                 b.op("Expand", b.op("Cast", n_listed, to=I64), b.op("Concat", i64([1]), k_max, axis=0)),
                 axis=0)

    # -- composite: chunks of tiles with similar list length, each padded to its own longest list ------
    feats = b.op("Concat", b.op("Gather", "features", order, axis=0),
                 b.op("ConstantOfShape", i64([1, channels]), value=onnx.helper.make_tensor("v", FLT, [1], [0.0])),
                 axis=0)  # (L + 1, C) in compositing order, the padding's row zero
    offs = np.arange(tile, dtype=np.float32) + np.float32(0.5)
    tid1 = np.arange(n_tiles + 1)
    colc = (tid1 % ntx).astype(np.float32)[:, None] * tile + offs
    rowc = (tid1 // ntx).astype(np.float32)[:, None] * tile + offs
    colc[colc >= w_], rowc[rowc >= h_] = np.inf, np.inf  # edge tiles: no cell past the grid
    colc[n_tiles], rowc[n_tiles] = np.inf, np.inf
    tables = {"lists": lists, "counts": counts_sorted, "tiles": tiles_sorted,
              "feats": feats, "rec": rec, "colc": f32(colc), "rowc": f32(rowc)}
    n_chunks = b.div(b.add(n_active, i64(chunk_tiles - 1)), i64(chunk_tiles))
    results, pairs = _composite_loop(b, onnx, tables, n_chunks, tile, channels, chunk_tiles)
    done = b.op("Reshape", results, i64([-1, channels, tile * tile]))  # (chunks * chunk_tiles, C, T*T)
    which = b.op("Slice", tiles_sorted, i64([0]), b.op("Shape", done, end=1), i64([0]))
    canvas = b.op("ScatterND", b.op("ConstantOfShape", i64([n_tiles + 1, channels, tile * tile]),
                                    value=onnx.helper.make_tensor("v", FLT, [1], [0.0])),
                  b.op("Unsqueeze", which, i64([1])), done)
    canvas = b.op("Slice", canvas, i64([0]), i64([n_tiles]), i64([0]))
    img = b.op("Reshape", b.op("Transpose", b.op("Reshape", canvas, i64([nty, ntx, channels, tile, tile])),
                               perm=[2, 0, 3, 1, 4]), i64([1, channels, nty * tile, ntx * tile]))
    bev = b.op("Slice", img, i64([0, 0]), i64([h_, w_]), i64([2, 3]))
    b.nodes.append(onnx.helper.make_node("Identity", [bev], ["bev"], name="splat/out_bev"))
    stats = b.op("Concat", b.op("Shape", "positions", end=1), *(b.op("Reshape", x, i64([1])) for x in (
        _count(b, b.op("Not", finite)), _count(b, degenerate), _count(b, culled), pairs)), axis=0)
    b.nodes.append(onnx.helper.make_node("Identity", [stats], ["splat_stats"], name="splat/out_stats"))

    vi = onnx.helper.make_tensor_value_info
    ins = [vi("positions", FLT, ["M", 3]), vi("scales", FLT, ["M", 3]), vi("rotations", FLT, ["M", 4]),
           vi("opacities", FLT, ["M", 1]), vi("features", FLT, ["M", channels])]
    outs = [vi("bev", FLT, [1, channels, h_, w_]), vi("splat_stats", I64, [len(STAT_FIELDS)])]
    graph = onnx.helper.make_graph(b.nodes, "gaussianbev_splat", ins, outs, initializer=b.inits,
                                   doc_string="GaussianBeV orthographic splat (runtime/splat/contract.py)")
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", opset)],
                                   ir_version=ir_version, producer_name="gaussianbev")
    onnx.helper.set_model_props(model, {"gaussianbev.splat_graph": GRAPH_VERSION, "gaussianbev.bev_grid":
                                        ",".join(repr(float(x)) for x in grid.as_array())})
    return model


def _composite_loop(b: _Builder, onnx, t: dict, n_chunks: str, tile: int, channels: int, chunk_tiles: int):
    """A Loop over chunks of `chunk_tiles` tiles (longest lists first), each padded to its own longest
    list: alphas by broadcasting, transmittance by a CumSum of log(1 - alpha) along the lists, features
    by one batched MatMul (`numpy_backend._composite_chunk`, operation for operation). Returns the
    chunks' (chunks, chunk_tiles, C, T*T) results as the Loop's scan output, and the pairs composited."""
    from onnx import TensorProto as TP

    h = onnx.helper
    s = _Builder(onnx, prefix="splat/chunk/")
    f32 = functools.partial(s.const, dtype=np.float32)
    i64 = functools.partial(s.const, dtype=np.int64)
    FLT, I64 = TP.FLOAT, TP.INT64
    it, pairs_in = "splat/chunk/iter", "splat/chunk/pairs_in"
    one = i64([1])
    start = s.mul(s.op("Unsqueeze", it, i64([0])), i64([chunk_tiles]))
    tiles = s.op("Slice", t["tiles"], start, s.add(start, i64([chunk_tiles])), i64([0]))  # (B,)
    k = s.op("Max", s.op("GatherElements", t["counts"], start, axis=0), one)  # (1,) the chunk's longest list
    idx = s.op("Slice", s.op("Gather", t["lists"], tiles, axis=0), i64([0]), k, one)  # (B, K)
    flat = s.op("Reshape", idx, i64([-1]))
    shape_bk1 = s.op("Concat", s.op("Shape", idx), one, axis=0)
    u, v, ca, cb, cc, rad, op = (s.op("Reshape", s.op("GatherElements", x, flat, axis=0), shape_bk1) for x in t["rec"])
    cols = s.op("Unsqueeze", s.op("Gather", t["colc"], tiles, axis=0), one)  # (B, 1, T) pixel-centre u
    rows = s.op("Unsqueeze", s.op("Gather", t["rowc"], tiles, axis=0), one)  # (B, 1, T) pixel-centre v
    dx, dy = s.sub(cols, u), s.sub(rows, v)  # (B, K, T)
    inx = s.op("LessOrEqual", s.op("Abs", dx), rad)
    iny = s.op("LessOrEqual", s.op("Abs", dy), rad)
    m_half, ninf, zero = f32(-0.5), f32(-np.inf), f32(0.0)
    # power = -0.5 (A dx^2 + C dy^2) - B dx dy, separable; the square rule folded in as -inf
    px = s.where(inx, s.mul(s.mul(s.mul(m_half, ca), dx), dx), ninf)
    py = s.where(iny, s.mul(s.mul(s.mul(m_half, cc), dy), dy), ninf)
    bdx = s.where(inx, s.mul(cb, dx), zero)
    dyz = s.where(iny, dy, zero)
    ax2, ax3 = i64([2]), i64([3])
    power = s.add(s.op("Unsqueeze", px, ax2), s.op("Unsqueeze", py, ax3))  # (B, K, T, T)
    power = s.sub(power, s.mul(s.op("Unsqueeze", bdx, ax2), s.op("Unsqueeze", dyz, ax3)))
    alpha = s.op("Min", s.mul(s.op("Exp", power), s.op("Unsqueeze", op, ax3)), f32(np.float32(ALPHA_MAX)))
    keep = s.and_(s.op("GreaterOrEqual", alpha, f32(np.float32(ALPHA_MIN))), s.op("LessOrEqual", power, zero))
    alpha = s.op("Reshape", s.where(keep, alpha, zero), s.op("Concat", s.op("Shape", idx), i64([tile * tile]), axis=0))
    # front to back along each list (at most L terms: float32 keeps T to ~1e-6, finer than the other
    # backends' running float32 product): T_excl = exp(exclusive CumSum of log(1 - alpha))
    one_minus = s.sub(f32(1.0), alpha)
    t_excl = s.op("Exp", s.op("CumSum", s.op("Log", one_minus), i64(1), exclusive=1))
    t_incl = s.mul(t_excl, one_minus)
    weight = s.where(s.op("GreaterOrEqual", t_incl, f32(np.float32(T_MIN))), s.mul(alpha, t_excl), zero)
    # weights are >= 0: their signs sum to the pairs composited (float32: exact below 2^24 per chunk)
    pairs = s.add(pairs_in, s.op("Cast", s.op("ReduceSum", s.op("Sign", weight), keepdims=0), to=I64))
    feats = s.op("Gather", t["feats"], idx, axis=0)  # (B, K, C)
    res = s.op("MatMul", s.op("Transpose", feats, perm=[0, 2, 1]), weight)  # (B, C, T*T)
    for src, dst in (("splat/chunk/go_in", "splat/chunk/go_out"), (pairs, "splat/chunk/pairs_out"),
                     (res, "splat/chunk/res")):
        s.nodes.append(h.make_node("Identity", [src], [dst], name=dst))
    vi = h.make_tensor_value_info
    body = h.make_graph(s.nodes, "splat_composite_chunk",
                        [vi(it, I64, []), vi("splat/chunk/go_in", TP.BOOL, []), vi(pairs_in, I64, [])],
                        [vi("splat/chunk/go_out", TP.BOOL, []), vi("splat/chunk/pairs_out", I64, []),
                         vi("splat/chunk/res", FLT, [chunk_tiles, channels, tile * tile])],
                        initializer=s.inits)
    pairs, results = b.op("Loop", n_chunks, b.const(True, np.bool_), b.const(0, np.int64), n_out=2, body=body)
    return results, pairs


@functools.lru_cache(maxsize=8)
def _session(grid_key: tuple, channels: int, threads: int):
    import onnxruntime as ort

    model = build_splat_model(BevGrid(*grid_key), channels)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def splat_bev_graph(positions, scales, rotations, opacities, features, grid: BevGrid,
                    out: np.ndarray | None = None, threads: int | None = None) -> tuple[np.ndarray, SplatStats]:
    """The splat graph run alone in ONNX Runtime (CPU), with the other backends' signature: (C, H, W), stats.

    The graph is built once per (grid, C, threads) and process (needs onnx); `Pipeline` runs it inside
    model.onnx instead."""
    pos, sca, rot, opa, fea = as_inputs(positions, scales, rotations, opacities, features)
    f32 = np.float32
    feeds = {"positions": pos.astype(f32), "scales": sca.astype(f32), "rotations": rot.astype(f32),
             "opacities": opa.astype(f32).reshape(-1, 1), "features": np.ascontiguousarray(fea, f32)}
    sess = _session(tuple(grid.as_array().tolist()), fea.shape[1], int(threads or 1))
    bev, counts = sess.run(list(OUTPUTS), feeds)
    stats = SplatStats(**{k: int(v) for k, v in zip(STAT_FIELDS, counts)})
    if out is not None:
        out[...] = bev[0]
        return out, stats
    return bev[0], stats
