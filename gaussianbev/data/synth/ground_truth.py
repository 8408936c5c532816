"""Ground truth of a synthetic frame on a BeV grid, in the arrays of `runtime.scene.scene_format.GT_KEYS`.

Map layers come from the road polygons (roads.map_layers), objects from their boxes: a vehicle
covers the cells whose centres lie inside its footprint (its bottom corners), a pedestrian at least
the cell under its centre. Centre heatmap and offsets follow Simple-BEV / PointBeV: a gaussian
around each object's centre, and per object cell the (row, column) vector to that centre.

Everything here is NumPy arithmetic on the world (no OpenCV), with the exact cell rules written in
roads.py and docs/synthetic-world.md: the ground truth does not change with the OpenCV version.
"""

from __future__ import annotations

import numpy as np

from gaussianbev.runtime.geometry.bev_grid import CLASSES, BevGrid

from .roads import map_layers
from .world import World

CENTER_SIGMA = 1.5  # cells
VIS_BINS = (0.4, 0.6, 0.8)  # nuScenes visibility tokens 1..4: [0, 40), [40, 60), [60, 80), [80, 100] %
OBJ_CLASS = {"vehicle": 0, "pedestrian": 1}


def visibility_token(fraction: np.ndarray) -> np.ndarray:
    return (1 + np.searchsorted(np.array(VIS_BINS), np.asarray(fraction), side="right")).astype(np.uint8)


def footprint_cells(box: np.ndarray, grid: BevGrid, min_half: float = 0.0):
    """(rows, cols) of cells whose centres lie in the box footprint (half sizes at least `min_half`)."""
    x, y, _, length, width, _, yaw = box
    hl, hw = max(length / 2, min_half), max(width / 2, min_half)
    r = np.hypot(hl, hw)
    xs, ys = grid.cell_centers()
    rows = np.nonzero(np.abs(xs - x) <= r)[0]
    cols = np.nonzero(np.abs(ys - y) <= r)[0]
    if rows.size == 0 or cols.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    dx = xs[rows][:, None] - x
    dy = ys[cols][None, :] - y
    c, s = np.cos(yaw), np.sin(yaw)
    inside = (np.abs(c * dx + s * dy) <= hl) & (np.abs(-s * dx + c * dy) <= hw)
    ri, ci = np.nonzero(inside)
    return rows[ri], cols[ci]


def bev_ground_truth(world: World, grid: BevGrid, visibility: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    h, w = grid.shape
    masks = np.zeros((len(CLASSES), h, w), np.uint8)
    drivable, lanes = map_layers(world.roads, grid)
    masks[CLASSES.index("drivable_area")] = drivable
    masks[CLASSES.index("lane_boundary")] = lanes
    instance = np.zeros((h, w), np.int32)
    vis_map = np.zeros((h, w), np.uint8)
    center = np.zeros((h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    tokens = visibility_token(visibility)
    k = len(world.objects)
    boxes = np.zeros((k, 7), np.float32)
    classes = np.zeros(k, np.int8)
    rr = np.arange(h, dtype=np.float32)[:, None] + 0.5
    cc = np.arange(w, dtype=np.float32)[None, :] + 0.5
    win = int(np.ceil(4 * CENTER_SIGMA))
    for i, obj in enumerate(world.objects):
        boxes[i] = obj.box
        classes[i] = OBJ_CLASS[obj.kind]
        ped = obj.kind == "pedestrian"
        rows, cols = footprint_cells(obj.box, grid, min_half=grid.resolution / 2 if ped else 0.0)
        u, v = grid.to_pixels(obj.box[:2])  # (column, row) of the centre, continuous
        if ped and 0 <= v < h and 0 <= u < w:  # always at least the cell under the centre
            rows, cols = np.r_[rows, int(v)], np.r_[cols, int(u)]
        if rows.size:
            masks[classes[i], rows, cols] = 1
            instance[rows, cols] = i + 1
            vis_map[rows, cols] = tokens[i]
            offset[0, rows, cols] = v - (rows + 0.5)
            offset[1, rows, cols] = u - (cols + 0.5)
        r0, r1 = max(int(v) - win, 0), min(int(v) + win + 1, h)
        c0, c1 = max(int(u) - win, 0), min(int(u) + win + 1, w)
        if r1 > r0 and c1 > c0:
            g = np.exp(-((rr[r0:r1] - v) ** 2 + (cc[:, c0:c1] - u) ** 2) / (2 * CENTER_SIGMA**2))
            np.maximum(center[r0:r1, c0:c1], g, out=center[r0:r1, c0:c1])
    return {
        "masks": masks,
        "visibility": vis_map,
        "instance": instance,
        "center": center,
        "offset": offset,
        "depth": depth.astype(np.float16),
        "obj_class": classes,
        "obj_box": boxes,
        "obj_visibility": np.asarray(visibility, np.float32),
        "obj_vis_token": tokens,
        "grid": grid.as_array(),
    }
