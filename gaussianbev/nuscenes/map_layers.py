"""Map ground truth from the nuScenes map expansion: drivable area and lane boundaries on a BeV grid.

The layer geometry comes from the devkit (`NuScenesMap.explorer.extract_polygon / extract_line` of
the drivable_area, road_divider and lane_divider records), is indexed once per location (an STRtree,
so a sample costs milliseconds instead of a scan over every record), moved into the ego frame of the
sample and rasterised with the synthetic world's own drawing code (`synth.roads.fill_polys` /
`draw_lines`: fixed-point cv2, cell centres at +0.5, lines one cell wide). Road edges are the
synthetic world's rule too: the inner one-cell ring of the drivable area.

We do not use `get_map_mask`: it rounds vertices to whole pixels (a half-cell shift against our
convention), flips rows, and its line path iterates MultiLineStrings, which shapely 2 forbids.
"""

from __future__ import annotations

import cv2
import numpy as np

from gaussianbev.runtime.bev_grid import BevGrid
from gaussianbev.synth.roads import draw_lines, fill_polys

from .tables import yaw_of

DIVIDER_LAYERS = ("road_divider", "lane_divider")
PATCH_MARGIN = 2.0  # metres of geometry kept beyond the grid, so clipping never touches a cell


def road_edges(drivable: np.ndarray) -> np.ndarray:
    """The inner one-cell ring of a drivable mask (erosion treats outside the grid as road).

    Same rule as `synth.roads.lane_boundary_mask`, so nuScenes and synthetic lane boundaries mean
    the same thing.
    """
    return cv2.subtract(drivable, cv2.erode(drivable, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))))


def lane_boundary_mask(drivable: np.ndarray, dividers: np.ndarray, with_road_edges: bool = True) -> np.ndarray:
    """Lane-boundary mask (0/1): the dividers, plus the road edges of the drivable area when asked."""
    out = dividers > 0
    if with_road_edges:
        out |= road_edges(drivable) > 0
    return out.astype(np.uint8)


def _parts(geom, kind: str) -> list:
    import shapely

    return [g for g in shapely.get_parts(geom) if g.geom_type == kind and not g.is_empty] if geom is not None else []


class MapLayers:
    """Drivable-area polygons and divider lines of one map location, ready for per-sample patches."""

    def __init__(self, nusc_map):
        import shapely
        from shapely.strtree import STRtree

        ex = nusc_map.explorer
        polys = []
        for rec in nusc_map.drivable_area:
            for token in rec["polygon_tokens"]:
                p = ex.extract_polygon(token)
                if not p.is_valid:  # a few real records self-touch; make_valid keeps their area
                    p = shapely.make_valid(p)
                polys.extend(_parts(p, "Polygon"))
        lines = []
        for layer in DIVIDER_LAYERS:
            for rec in getattr(nusc_map, layer):
                try:
                    line = ex.extract_line(rec["line_token"])
                except (ValueError, shapely.errors.GEOSException):  # a record with fewer than two nodes
                    continue
                if not line.is_empty and len(line.coords) >= 2:
                    lines.append(line)
        self.location = nusc_map.map_name
        self.polygons, self.lines = polys, lines
        self._poly_tree = STRtree(polys) if polys else None
        self._line_tree = STRtree(lines) if lines else None

    @staticmethod
    def _patch(ego_pose: np.ndarray, grid: BevGrid):
        """The grid rectangle (plus margin) in global coordinates, and the global -> ego 2D affine."""
        from shapely.geometry import Polygon

        m = PATCH_MARGIN
        corners = np.array([[grid.x_max + m, grid.y_max + m], [grid.x_min - m, grid.y_max + m],
                            [grid.x_min - m, grid.y_min - m], [grid.x_max + m, grid.y_min - m]])
        yaw = yaw_of(ego_pose[:3, :3])
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s], [s, c]])  # ego -> global, heading only: the map is 2D
        t = ego_pose[:2, 3]
        patch = Polygon(corners @ rot.T + t)
        # global -> ego: p_ego = rot^T (p - t)
        inv = rot.T
        off = -inv @ t
        return patch, (inv, off)

    @staticmethod
    def _to_ego(coords, affine) -> np.ndarray:
        inv, off = affine
        xy = np.asarray(coords, dtype=np.float64)[:, :2]
        return xy @ inv.T + off

    def rasterize(self, ego_pose: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
        """(drivable, dividers) uint8 masks (255 = set) on `grid` in the ego frame of `ego_pose` (4x4 ego->global)."""
        patch, affine = self._patch(ego_pose, grid)
        drivable = np.zeros(grid.shape, np.uint8)
        if self._poly_tree is not None:
            for i in self._poly_tree.query(patch, predicate="intersects"):
                for part in _parts(self.polygons[i].intersection(patch), "Polygon"):
                    # Per polygon: exterior filled, its own holes cleared, then OR (another polygon may cover a hole).
                    m = fill_polys(np.zeros(grid.shape, np.uint8), grid, [self._to_ego(part.exterior.coords, affine)])
                    holes = [self._to_ego(h.coords, affine) for h in part.interiors]
                    if holes:
                        fill_polys(m, grid, holes, value=0)
                    cv2.max(drivable, m, dst=drivable)
        dividers = np.zeros(grid.shape, np.uint8)
        if self._line_tree is not None:
            segs = []
            for i in self._line_tree.query(patch, predicate="intersects"):
                segs.extend(self._to_ego(p.coords, affine) for p in _parts(self.lines[i].intersection(patch), "LineString"))
            draw_lines(dividers, grid, [s for s in segs if len(s) >= 2], grid.resolution)
        return drivable, dividers
