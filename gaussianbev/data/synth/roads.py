"""Road geometry of the synthetic world and its rasterisation onto metric grids.

Roads are centreline polylines with lanes on both sides; everything painted on the ground (asphalt,
sidewalks, lane paint, crosswalks) and every map layer of the ground truth (drivable area, lane
boundaries) comes from the same polygons and polylines, so pixels and labels cannot disagree.
Any metric raster here is described by a `BevGrid` (row 0 = +x, column 0 = +y).

Two rasterisers, on purpose:

- `fill_polys` / `draw_lines`: fixed-point cv2 drawing (anti-aliased for the camera textures,
  ground.py). Their exact pixels depend on the OpenCV version; they only paint images.
- `polygon_cells` / `region_cells` / `line_cells` / `inner_ring`: NumPy only, an exact rule at cell centres. The
  ground truth (here and in nuscenes.map_layers) and the world layout (where objects may stand) use these, so
  neither depends on OpenCV. The rule, in cell units (cell (i, j) centred at (u, v) = (j + 0.5, i + 0.5)): the cell's
  *diamond* is the closed square with corners at the midpoints of its sides,
  {p : |p_u - u| + |p_v - v| <= 1/2}. A cell is covered by a polygon iff the closed polygon meets
  its diamond (its centre is inside, even-odd rule, or an edge passes within L1 distance 1/2 of the
  centre), and by a polyline iff the polyline meets its diamond. Every inequality is inclusive,
  so a centre exactly on an edge (or exactly 1/2 away in L1) is covered; ties are decided in float64
  after `BevGrid.to_pixels`. A polyline so covers an 8-connected run of cells one cell wide (one
  cell per column of a mostly-horizontal segment: the cells whose centre lies within half a cell
  of it vertically), the Bresenham line that cv2's sub-pixel drawing approximates; a polygon covers
  the cells inside it plus that line along its outline, much as cv2's non-anti-aliased fillPoly.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gaussianbev.runtime.geometry.bev_grid import BevGrid, ego_to_pixel

SHIFT = 4  # fixed-point bits for cv2 drawing: polygons keep 1/16-pixel precision


@dataclass
class Road:
    """A road: centreline points (n, 2) in the ego frame, lanes right (along) and left (against) of it."""

    points: np.ndarray
    lanes_fwd: int
    lanes_back: int
    lane_width: float
    sidewalk: float = 0.0  # width of the sidewalk on each side, 0 = none
    center_line: str = "dashed"  # "dashed", "solid", "double" or "none"
    yellow_center: bool = False
    edge_lines: bool = True

    @property
    def tangents(self) -> np.ndarray:
        t = np.gradient(self.points, axis=0)
        return t / np.linalg.norm(t, axis=1, keepdims=True)

    @property
    def normals(self) -> np.ndarray:
        """Left normals (rotate the tangent by +90 degrees about +z)."""
        t = self.tangents
        return np.stack([-t[:, 1], t[:, 0]], axis=1)

    @property
    def half_left(self) -> float:
        return self.lanes_back * self.lane_width

    @property
    def half_right(self) -> float:
        return self.lanes_fwd * self.lane_width

    def offset(self, d: float) -> np.ndarray:
        """The centreline moved `d` metres to its left (negative: right)."""
        return self.points + d * self.normals

    def polygon(self, extra: float = 0.0) -> np.ndarray:
        return np.concatenate([self.offset(self.half_left + extra), self.offset(-self.half_right - extra)[::-1]])

    def lanes(self) -> list[tuple[np.ndarray, np.ndarray, bool]]:
        """(centre points, travel directions, is outermost) of every lane."""
        out = []
        t = self.tangents
        for k in range(self.lanes_fwd):
            out.append((self.offset(-(k + 0.5) * self.lane_width), t, k == self.lanes_fwd - 1))
        for k in range(self.lanes_back):
            out.append((self.offset((k + 0.5) * self.lane_width)[::-1], -t[::-1], k == self.lanes_back - 1))
        return out

    def dividers(self) -> list[tuple[np.ndarray, str, bool]]:
        """(polyline, paint style, yellow) of the lines between lanes; all are lane boundaries in the GT."""
        out = []
        if self.lanes_fwd and self.lanes_back and self.center_line != "none":
            out.append((self.points, self.center_line, self.yellow_center))
        for k in range(1, self.lanes_fwd):
            out.append((self.offset(-k * self.lane_width), "dashed", False))
        for k in range(1, self.lanes_back):
            out.append((self.offset(k * self.lane_width), "dashed", False))
        return out

    def nearest(self, xy: np.ndarray) -> int:
        return int(np.argmin(np.sum((self.points - xy) ** 2, axis=1)))


@dataclass
class Crosswalk:
    """A zebra crossing: a band `depth` metres long along `along`, spanning [lo, hi] across it."""

    center: np.ndarray  # (2,)
    along: np.ndarray  # (2,) unit, the road direction
    lo: float
    hi: float
    depth: float = 3.0

    def band(self) -> np.ndarray:
        n = np.array([-self.along[1], self.along[0]])
        h = self.along * self.depth / 2
        return np.array([self.center + self.lo * n - h, self.center + self.lo * n + h,
                         self.center + self.hi * n + h, self.center + self.hi * n - h])

    def stripes(self, width: float = 0.5, pitch: float = 1.0) -> list[np.ndarray]:
        n = np.array([-self.along[1], self.along[0]])
        h = self.along * self.depth / 2
        out = []
        for a in np.arange(self.lo + 0.3, self.hi - width, pitch):
            p0, p1 = self.center + a * n, self.center + (a + width) * n
            out.append(np.array([p0 - h, p0 + h, p1 + h, p1 - h]))
        return out


def straight_points(start: np.ndarray, direction: np.ndarray, s0: float, s1: float, step: float = 1.0) -> np.ndarray:
    s = np.arange(s0, s1 + 1e-9, step)
    return np.asarray(start, dtype=np.float64) + s[:, None] * np.asarray(direction, dtype=np.float64)


def arc_points(curvature: float, s0: float, s1: float, step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points and headings of a path through the origin heading +x with constant signed curvature."""
    s = np.arange(s0, s1 + 1e-9, step)
    if abs(curvature) < 1e-9:
        return np.stack([s, np.zeros_like(s)], axis=1), np.zeros_like(s)
    th = curvature * s
    return np.stack([np.sin(th) / curvature, (1 - np.cos(th)) / curvature], axis=1), th


def to_cv(grid: BevGrid, xy: np.ndarray) -> np.ndarray:
    """Fixed-point cv2 coordinates of ego points: cv2 puts pixel centres on integers, we at +0.5."""
    uv = grid.to_pixels(np.asarray(xy, dtype=np.float64)) - 0.5
    return np.round(uv * (1 << SHIFT)).astype(np.int32)


def fill_polys(mask: np.ndarray, grid: BevGrid, polys, value: int = 255, aa: bool = False) -> np.ndarray:
    # One call per polygon: a single fillPoly call fills overlaps even-odd (junctions would be holes).
    line = cv2.LINE_AA if aa else cv2.LINE_8
    for p in polys:
        cv2.fillPoly(mask, [to_cv(grid, p)], value, line, SHIFT)
    return mask


def draw_lines(mask: np.ndarray, grid: BevGrid, lines, width_m: float, value: int = 255,
               aa: bool = False) -> np.ndarray:
    """Polylines `width_m` wide (at least one pixel)."""
    if lines:
        thick = max(1, round(width_m / grid.resolution))
        cv2.polylines(mask, [to_cv(grid, p) for p in lines], False, value, thick,
                      cv2.LINE_AA if aa else cv2.LINE_8, SHIFT)
    return mask


DIAMOND = 0.5  # the cell rule's L1 radius, in cells
_DIAMOND_NC, _DIAMOND_NR = np.array([1.0, 1.0, -1.0, -1.0]), np.array([1.0, -1.0, 1.0, -1.0])  # its side normals


def _grid_px(grid: BevGrid, xy) -> tuple[np.ndarray, np.ndarray]:
    """Column and row coordinates (float64) of ego points, with cell centres on integers."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    u, v = ego_to_pixel(xy[:, 0], xy[:, 1], *grid.pixel_map())  # = grid.to_pixels, unstacked
    return u - 0.5, v - 0.5


def _spans(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(owner, value): every integer in [lo[k], hi[k]] for each k (lo, hi integer arrays)."""
    n = np.maximum(hi - lo + 1, 0)
    owner = np.repeat(np.arange(len(lo)), n)
    start = np.cumsum(n) - n
    return owner, lo[owner] + (np.arange(owner.size) - start[owner])


def _segment_cells(c0, r0, c1, r1, shape) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the cells whose diamond meets a segment (c0, r0)-(c1, r1), for arrays of segments.

    For a segment with |dc| >= |dr| this is exactly: the cells whose diamond holds an endpoint, plus in
    every column j within [min c, max c] the cells with |r(j) - i| <= 1/2 (a diamond met by a segment
    at most 45 degrees steep either holds an endpoint or is crossed on its vertical diagonal). Steeper
    segments the same with rows and columns swapped.
    """
    h, w = shape
    rows, cols = [], []
    dc, dr = c1 - c0, r1 - r0
    shallow = np.abs(dc) >= np.abs(dr)
    for flat, by_column, (a0, b0, a1, b1, size, size_b) in (
        (shallow, True, (c0, r0, c1, r1, w, h)),  # one or two cells per column
        (~shallow, False, (r0, c0, r1, c1, h, w)),  # one or two cells per row
    ):
        a0, b0, a1, b1 = a0[flat], b0[flat], a1[flat], b1[flat]
        da, db = a1 - a0, b1 - b0
        lo = np.maximum(np.ceil(np.minimum(a0, a1)), 0).astype(np.int64)
        hi = np.minimum(np.floor(np.maximum(a0, a1)), size - 1).astype(np.int64)
        k, a = _spans(lo, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = np.where(da != 0, db / da, 0.0)
        b = b0[k] + (a - a0[k]) * slope[k]
        for step in range(2):  # the one or two cells with |b - cell| <= 1/2
            cell = np.ceil(b - DIAMOND) + step
            keep = (cell <= b + DIAMOND) & (cell >= 0) & (cell <= size_b - 1)
            major, minor = a[keep], cell[keep].astype(np.int64)
            if by_column:
                rows.append(minor)
                cols.append(major)
            else:
                rows.append(major)
                cols.append(minor)
    # the endpoints' own diamonds
    pc, pr = np.concatenate([c0, c1]), np.concatenate([r0, r1])
    for dj in range(2):
        for di in range(2):
            j, i = np.floor(pc) + dj, np.floor(pr) + di
            keep = np.abs(pc - j) + np.abs(pr - i) <= DIAMOND
            keep &= (j >= 0) & (j <= w - 1) & (i >= 0) & (i <= h - 1)
            rows.append(i[keep].astype(np.int64))
            cols.append(j[keep].astype(np.int64))
    return np.concatenate(rows), np.concatenate(cols)


def line_cells(grid: BevGrid, lines) -> np.ndarray:
    """Bool mask of the cells whose diamond meets any of the polylines (the module's cell rule)."""
    mask = np.zeros(grid.shape, bool)
    seg = []
    for p in lines:
        c, r = _grid_px(grid, p)
        if len(c):  # a single point is a segment of length 0
            seg.append((c[:-1], r[:-1], c[1:], r[1:]) if len(c) > 1 else (c, r, c, r))
    if seg:
        rows, cols = _segment_cells(*(np.concatenate([s[k] for s in seg]) for k in range(4)), grid.shape)
        mask[rows, cols] = True
    return mask


def polygon_cells(grid: BevGrid, polys) -> np.ndarray:
    """Bool mask of the cells whose diamond meets any of the closed polygons (the module's cell rule).

    Each polygon is taken on its own (even-odd inside it) and the results are united, so overlapping
    roads fill a junction rather than cancelling in it.
    """
    return _region_cells(grid, [[p] for p in polys])


def region_cells(grid: BevGrid, rings) -> np.ndarray:
    """Bool mask of the cells whose diamond meets the closed region bounded by `rings` together (an
    exterior and its holes: inside is even-odd over all of them), e.g. a map polygon with holes."""
    return _region_cells(grid, [list(rings)])


def _region_cells(grid: BevGrid, regions) -> np.ndarray:
    h, w = grid.shape
    mask = np.zeros(h * w, bool)
    outline = []
    for rings in regions:
        px = [_grid_px(grid, ring) for ring in rings]
        px = [(c, r) for c, r in px if len(c)]
        if not px:
            continue
        c, r = np.concatenate([c for c, _ in px]), np.concatenate([r for _, r in px])
        c1 = np.concatenate([np.roll(c, -1) for c, _ in px])  # each ring closed on itself
        r1 = np.concatenate([np.roll(r, -1) for _, r in px])
        outline.append((c, r, c1, r1))
        # Inside (even-odd): each edge crosses the rows i with min(r) <= i < max(r) (half-open, so a
        # vertex on a row counts once); the crossings of a row, sorted, pair up into inside runs.
        e = r != r1
        ec, er, ec1, er1 = c[e], r[e], c1[e], r1[e]
        lo = np.maximum(np.ceil(np.minimum(er, er1)), 0).astype(np.int64)
        hi = np.minimum(np.ceil(np.maximum(er, er1)) - 1, h - 1).astype(np.int64)
        k, i = _spans(lo, hi)
        if i.size == 0:
            continue
        x = ec[k] + (i - er[k]) * ((ec1[k] - ec[k]) / (er1[k] - er[k]))
        order = np.lexsort((x, i))
        i, x = i[order], x[order]
        # each row holds an even number of crossings, so consecutive pairs share a row
        j0 = np.maximum(np.ceil(x[0::2]), 0).astype(np.int64)
        j1 = np.minimum(np.floor(x[1::2]), w - 1).astype(np.int64)
        run, j = _spans(j0, j1)
        mask[i[0::2][run] * w + j] = True
    mask = mask.reshape(h, w)
    if outline:
        rows, cols = _segment_cells(*(np.concatenate([o[k] for o in outline]) for k in range(4)), grid.shape)
        mask[rows, cols] = True
    return mask


def convex_window(grid: BevGrid, poly) -> tuple[slice, slice, np.ndarray] | None:
    """(rows, cols, mask): the cells of `grid` a convex polygon covers, as `polygon_cells` rules, within
    the window of slices rows x cols that holds all of them; None if its reach misses the grid.

    Half-plane tests, fast on small polygons: a diamond meets a convex polygon iff its centre lies in
    their Minkowski sum, the convex polygon bounded by the polygon's edge directions and the
    diamond's four: n . centre <= max over the polygon's vertices of n . vertex + max(|n_c|, |n_r|) / 2
    for every such outward normal n.
    """
    c, r = _grid_px(grid, poly)
    h, w = grid.shape
    j0, j1 = max(int(np.ceil(c.min() - DIAMOND)), 0), min(int(np.floor(c.max() + DIAMOND)), w - 1)
    i0, i1 = max(int(np.ceil(r.min() - DIAMOND)), 0), min(int(np.floor(r.max() + DIAMOND)), h - 1)
    if j1 < j0 or i1 < i0:
        return None
    c1, r1 = np.concatenate((c[1:], c[:1])), np.concatenate((r[1:], r[:1]))
    area2 = float(np.sum(c * r1 - c1 * r))
    k = len(c)
    both = area2 == 0  # degenerate (a segment or a point): both sides of its edges
    nc, nr = np.empty(2 * k + 4 if both else k + 4), np.empty(2 * k + 4 if both else k + 4)
    sign = -1.0 if area2 < 0 else 1.0  # outward edge normals whichever way the vertices run
    nc[:k], nr[:k] = sign * (r1 - r), sign * (c - c1)
    if both:
        nc[k:2 * k], nr[k:2 * k] = -nc[:k], -nr[:k]
    nc[-4:], nr[-4:] = _DIAMOND_NC, _DIAMOND_NR
    bound = (c[:, None] * nc + r[:, None] * nr).max(axis=0) + DIAMOND * np.maximum(np.abs(nc), np.abs(nr))
    cols = nc[:, None, None] * np.arange(j0, j1 + 1, dtype=np.float64)
    rows = nr[:, None, None] * np.arange(i0, i1 + 1, dtype=np.float64)[:, None]
    mask = np.logical_and.reduce(cols + rows <= bound[:, None, None], axis=0)
    return slice(i0, i1 + 1), slice(j0, j1 + 1), mask


def convex_cells(grid: BevGrid, poly) -> np.ndarray:
    """`polygon_cells(grid, [poly])` for a convex polygon, by `convex_window`."""
    mask = np.zeros(grid.shape, bool)
    win = convex_window(grid, poly)
    if win is not None:
        mask[win[0], win[1]] = win[2]
    return mask


def inner_ring(mask: np.ndarray) -> np.ndarray:
    """Cells of `mask` with a 4-neighbour outside it (cells beyond the grid count as inside)."""
    m = np.pad(np.asarray(mask, bool), 1, mode="constant", constant_values=True)
    interior = m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return m[1:-1, 1:-1] & ~interior


def dashes(points: np.ndarray, dash: float, gap: float, phase: float) -> list[np.ndarray]:
    """Split a polyline into dashes `dash` long every `dash + gap` metres of arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    start = -phase
    while start < s[-1]:
        a, b = max(start, 0.0), min(start + dash, s[-1])
        if b > a:
            ss = np.concatenate([[a], s[(s > a) & (s < b)], [b]])
            out.append(np.stack([np.interp(ss, s, points[:, 0]), np.interp(ss, s, points[:, 1])], axis=1))
        start += dash + gap
    return out


def drivable_mask(roads: list[Road], grid: BevGrid) -> np.ndarray:
    """Bool mask of the drivable area: the cells the road polygons cover (NumPy cell rule)."""
    return polygon_cells(grid, [r.polygon() for r in roads])


def sidewalk_mask(roads: list[Road], grid: BevGrid, drivable: np.ndarray) -> np.ndarray:
    """Bool mask of the sidewalks (road polygons widened by the sidewalk, less the drivable area)."""
    return polygon_cells(grid, [r.polygon(r.sidewalk) for r in roads if r.sidewalk > 0]) & ~drivable


def others_drivable(roads: list[Road], grid: BevGrid, aa: bool = False) -> list[np.ndarray]:
    """For each road, the drivable area of all *other* roads, cv2-drawn: where its paint stops (images)."""
    masks = [fill_polys(np.zeros(grid.shape, np.uint8), grid, [r.polygon()], aa=aa) for r in roads]
    out = []
    for i in range(len(roads)):
        m = np.zeros(grid.shape, np.uint8)
        for j, mj in enumerate(masks):
            if j != i:
                cv2.max(m, mj, dst=m)
        out.append(m)
    return out


def map_layers(roads: list[Road], grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """GT (drivable_area, lane_boundary) bool masks, NumPy only (the module's cell rule).

    drivable_area: the cells any road polygon covers. lane_boundary: each road's lane dividers (the
    polylines of `Road.dividers`, whole even where painted dashed) less the cells other roads cover
    (so they stop at junctions), plus the road edges: the inner ring of the drivable area, i.e. its
    cells with a 4-neighbour inside the grid that is not drivable.
    """
    own = [polygon_cells(grid, [r.polygon()]) for r in roads]
    drivable = np.zeros(grid.shape, bool)
    for m in own:
        drivable |= m
    lines = np.zeros(grid.shape, bool)
    for k, road in enumerate(roads):
        dividers = [p for p, _, _ in road.dividers()]
        if not dividers:
            continue
        other = np.zeros(grid.shape, bool)
        for j, m in enumerate(own):
            if j != k:
                other |= m
        lines |= line_cells(grid, dividers) & ~other
    return drivable, lines | inner_ring(drivable)


def lane_boundary_mask(roads: list[Road], grid: BevGrid) -> np.ndarray:
    """GT lane boundaries (uint8 0/1): lane dividers + road edges, one cell wide (see `map_layers`)."""
    return map_layers(roads, grid)[1].astype(np.uint8)
