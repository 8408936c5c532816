"""The ground's appearance: a lit, textured top-down image of the flat world (z = 0) per frame.

Cameras look the ground up by ray-plane intersection (renderer.py), so it is drawn once per frame on
two metric rasters: a fine one near the ego and a coarse one out to the horizon (a two-level
mip-map; far ground pixels cover many decimetres, sampling the fine raster there would alias).
Everything is drawn with cv2's anti-aliased polygon and line fills, in 8-bit BGR.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from gaussianbev.runtime.geometry.bev_grid import BevGrid

from .roads import dashes, draw_lines, fill_polys, others_drivable
from .world import World

FINE = BevGrid(-40.0, 40.0, -40.0, 40.0, 0.1)
COARSE = BevGrid(-128.0, 128.0, -128.0, 128.0, 0.25)
LINE_WIDTH = 0.15  # metres of lane paint
DASH, GAP = 3.0, 6.0


@lru_cache(maxsize=8)
def noise_tile(shape: tuple[int, int], resolution: float, flip: int = 0) -> np.ndarray:
    """A fixed multiplicative grain + blotch texture (uint8 3-channel, 128 = x1); same in every process.

    `flip` (0-3) mirrors it vertically (bit 0) and/or horizontally (bit 1): four ground patterns.
    """
    if flip:
        base = noise_tile(shape, resolution, 0)
        return np.ascontiguousarray(base[:: -1 if flip & 1 else 1, :: -1 if flip & 2 else 1])
    rng = np.random.default_rng(20250101)
    h, w = shape
    grain = rng.standard_normal((h, w)).astype(np.float32) * 0.05
    blotch = np.zeros((h, w), np.float32)
    for size_m, amp in ((8.0, 0.08), (2.0, 0.06), (0.6, 0.04)):
        n = max(2, round(w * resolution / size_m))
        small = rng.standard_normal((n, n)).astype(np.float32)
        blotch += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) * amp
    v = np.clip(128.0 * (1.0 + grain + blotch), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(v[:, :, None], 3, axis=2))


def _bgr(c: np.ndarray, gain: float = 1.0) -> tuple[float, float, float]:
    c = np.clip(np.asarray(c) * gain * 255.0, 0, 255)
    return float(c[0]), float(c[1]), float(c[2])


def shadow_polygons(world: World) -> list[np.ndarray]:
    """Ground shadows of every box: the convex hull of its corners projected along the sun (eq.: p - z s_xy / s_z)."""
    s = world.look.sun
    if s[2] <= 0.05:
        return []
    k = s[:2] / s[2]
    polys = []
    for thing in world.objects + world.statics:
        for p in thing.parts:
            hl, hw, hh = p.size / 2
            c, sn = np.cos(p.yaw), np.sin(p.yaw)
            loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
            xy = loc @ np.array([[c, sn], [-sn, c]]) + p.center[:2]
            pts = np.concatenate([xy - (p.center[2] - hh) * k, xy - (p.center[2] + hh) * k])
            hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
            polys.append(hull)
    return polys


def paint_ground(world: World, grid: BevGrid) -> np.ndarray:
    """The lit ground texture (grid.shape + (3,)) uint8 BGR of one frame on `grid`."""
    look = world.look
    light = look.ambient + look.sun_strength * max(look.sun[2], 0.0)
    tex = np.empty(grid.shape + (3,), np.uint8)
    tex[:] = _bgr(look.grass, light)
    roads = world.roads
    walks = [r for r in roads if r.sidewalk > 0]
    fill_polys(tex, grid, [r.polygon(r.sidewalk) for r in walks], _bgr(look.sidewalk, light), aa=True)
    # Kerbs: drawn across the road edge, then the asphalt covers their inner half (and junctions).
    kerb = [r.offset(r.half_left) for r in walks] + [r.offset(-r.half_right) for r in walks]
    draw_lines(tex, grid, kerb, 0.35, _bgr(np.minimum(look.sidewalk * 1.25, 1), light), aa=True)
    fill_polys(tex, grid, [r.polygon() for r in roads], _bgr(look.asphalt, light), aa=True)
    fill_polys(tex, grid, [s for c in world.crosswalks for s in c.stripes()], _bgr(look.paint * 0.95, light), aa=True)

    white = np.zeros(grid.shape, np.uint8)
    yellow = np.zeros(grid.shape, np.uint8)
    for road, other in zip(roads, others_drivable(roads, grid, aa=True)):
        mw = np.zeros(grid.shape, np.uint8)
        my = np.zeros(grid.shape, np.uint8)
        for pts, style, is_yellow in road.dividers():
            m = my if is_yellow else mw
            if style == "dashed":
                phase = float((abs(pts[0, 0]) * 7.31 + abs(pts[0, 1]) * 3.17) % (DASH + GAP))
                draw_lines(m, grid, dashes(pts, DASH, GAP, phase), LINE_WIDTH, aa=True)
            elif style == "solid":
                draw_lines(m, grid, [pts], LINE_WIDTH, aa=True)
            elif style == "double":
                n = np.gradient(pts, axis=0)
                n = np.stack([-n[:, 1], n[:, 0]], 1) / np.linalg.norm(n, axis=1, keepdims=True)
                draw_lines(m, grid, [pts + 0.12 * n, pts - 0.12 * n], LINE_WIDTH, aa=True)
        if road.edge_lines:
            draw_lines(mw, grid, [road.offset(road.half_left - 0.3), road.offset(-road.half_right + 0.3)],
                       LINE_WIDTH + 0.05, aa=True)
        cv2.max(white, cv2.subtract(mw, other), dst=white)
        cv2.max(yellow, cv2.subtract(my, other), dst=yellow)
    for m, color in ((white, look.paint), (yellow, look.yellow)):
        if cv2.countNonZero(m):  # tex (1 - a) + color a with a = m / 255, in saturating 8-bit cv2 ops
            keep = cv2.multiply(tex, cv2.merge([cv2.bitwise_not(m)] * 3), scale=1.0 / 255.0)
            paint = cv2.multiply(cv2.merge([m] * 3), (*_bgr(color, light), 0.0), scale=1.0 / 255.0)
            tex = cv2.add(keep, paint)

    tex = cv2.multiply(tex, noise_tile(grid.shape, grid.resolution, look.texture_flip % 4), scale=1.0 / 128.0)

    shade = fill_polys(np.zeros(grid.shape, np.uint8), grid, shadow_polygons(world), aa=True)
    if cv2.countNonZero(shade):  # tex (1 - shadow a), a = shade / 255
        factor = cv2.addWeighted(shade, -look.shadow, shade, 0.0, 255.0)
        tex = cv2.multiply(tex, cv2.merge([factor] * 3), scale=1.0 / 255.0)
    return tex
