"""Map ground truth from the nuScenes map expansion: drivable area and lane boundaries on a BeV grid.

The layer geometry comes from the devkit (`NuScenesMap.explorer.extract_polygon / extract_line` of
the drivable_area, road_divider and lane_divider records), is indexed once per location (an STRtree,
so a sample costs milliseconds instead of a scan over every record), moved into the ego frame of the
sample and rasterised with the synthetic world's own ground-truth rule (`synth.roads.region_cells` /
`line_cells` / `inner_ring`: NumPy only, exact at cell centres, so the masks do not depend on the
OpenCV version; docs/synthetic-world.md, "The cell rule"). Each drivable polygon (exterior and holes
together) covers the cells whose diamond it meets, polygons are united; a divider covers the cells
its polyline meets, one cell wide. Road edges are the synthetic world's rule too: the inner one-cell
ring of the drivable area (cells beyond the grid count as road).

We do not use `get_map_mask`: it rounds vertices to whole pixels (a half-cell shift against our
convention), flips rows, and its line path iterates MultiLineStrings, which shapely 2 forbids.
"""

from __future__ import annotations

import numpy as np

from gaussianbev.data.synth.roads import inner_ring, line_cells, region_cells
from gaussianbev.runtime.geometry.bev_grid import BevGrid

from .tables import yaw_of

DIVIDER_LAYERS = ("road_divider", "lane_divider")
PATCH_MARGIN = 2.0  # metres of geometry kept beyond the grid, so clipping never touches a cell


def road_edges(drivable: np.ndarray) -> np.ndarray:
    """The inner one-cell ring of a drivable mask (uint8 0/1): its cells with a 4-neighbour inside the
    grid that is not drivable (outside the grid counts as road).

    Same rule as `synth.roads.map_layers` (`inner_ring`), so nuScenes and synthetic lane boundaries
    mean the same thing.
    """
    return inner_ring(np.asarray(drivable) > 0).astype(np.uint8)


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
        drivable = np.zeros(grid.shape, bool)
        if self._poly_tree is not None:
            for i in self._poly_tree.query(patch, predicate="intersects"):
                for part in _parts(self.polygons[i].intersection(patch), "Polygon"):
                    # Per polygon: exterior and its own holes together (even-odd), then OR (another
                    # polygon may cover a hole).
                    rings = [self._to_ego(part.exterior.coords, affine)]
                    rings += [self._to_ego(h.coords, affine) for h in part.interiors]
                    drivable |= region_cells(grid, rings)
        dividers = np.zeros(grid.shape, bool)
        if self._line_tree is not None:
            segs = []
            for i in self._line_tree.query(patch, predicate="intersects"):
                segs.extend(self._to_ego(p.coords, affine)
                            for p in _parts(self.lines[i].intersection(patch), "LineString"))
            dividers = line_cells(grid, [s for s in segs if len(s) >= 2])
        return drivable.astype(np.uint8) * 255, dividers.astype(np.uint8) * 255
