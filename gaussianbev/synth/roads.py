"""Road geometry of the synthetic world and its rasterisation onto metric grids.

Roads are centreline polylines with lanes on both sides; everything painted on the ground (asphalt,
sidewalks, lane paint, crosswalks) and every map layer of the ground truth (drivable area, lane
boundaries) is rasterised from the same polygons, so pixels and labels cannot disagree.
Any metric raster here is described by a `BevGrid` (row 0 = +x, column 0 = +y).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gaussianbev.runtime.bev_grid import BevGrid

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


def draw_lines(mask: np.ndarray, grid: BevGrid, lines, width_m: float, value: int = 255, aa: bool = False) -> np.ndarray:
    """Polylines `width_m` wide (at least one pixel)."""
    if lines:
        thick = max(1, round(width_m / grid.resolution))
        cv2.polylines(mask, [to_cv(grid, p) for p in lines], False, value, thick, cv2.LINE_AA if aa else cv2.LINE_8, SHIFT)
    return mask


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


def drivable_mask(roads: list[Road], grid: BevGrid, aa: bool = False) -> np.ndarray:
    return fill_polys(np.zeros(grid.shape, np.uint8), grid, [r.polygon() for r in roads], aa=aa)


def sidewalk_mask(roads: list[Road], grid: BevGrid, drivable: np.ndarray, aa: bool = False) -> np.ndarray:
    m = fill_polys(np.zeros(grid.shape, np.uint8), grid, [r.polygon(r.sidewalk) for r in roads if r.sidewalk > 0], aa=aa)
    return cv2.subtract(m, drivable)


def others_drivable(roads: list[Road], grid: BevGrid, aa: bool = False) -> list[np.ndarray]:
    """For each road, the drivable area of all *other* roads: where its paint and edges stop (junctions)."""
    masks = [fill_polys(np.zeros(grid.shape, np.uint8), grid, [r.polygon()], aa=aa) for r in roads]
    out = []
    for i in range(len(roads)):
        m = np.zeros(grid.shape, np.uint8)
        for j, mj in enumerate(masks):
            if j != i:
                cv2.max(m, mj, dst=m)
        out.append(m)
    return out


def lane_boundary_mask(roads: list[Road], grid: BevGrid, drivable: np.ndarray | None = None) -> np.ndarray:
    """GT lane boundaries: lane dividers (solid, even where painted dashed) + road edges, ~1 cell wide."""
    if drivable is None:
        drivable = drivable_mask(roads, grid)
    lines = np.zeros(grid.shape, np.uint8)
    for road, other in zip(roads, others_drivable(roads, grid)):
        m = draw_lines(np.zeros(grid.shape, np.uint8), grid, [p for p, _, _ in road.dividers()], grid.resolution)
        m[other > 0] = 0
        cv2.max(lines, m, dst=lines)
    # Road edges: the inner one-cell ring of the drivable area (erosion treats outside-grid as road).
    edge = cv2.subtract(drivable, cv2.erode(drivable, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))))
    return ((lines > 0) | (edge > 0)).astype(np.uint8)
