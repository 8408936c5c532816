"""Exact pinhole rendering of a `World` by ray casting, vectorised with NumPy.

Each pixel's ray is the exact back-projection of its centre (j + 0.5, i + 0.5) through K, so the
geometry a model learns from is the calibration's. The flat ground is a ray-plane intersection plus
a texture lookup; every box is a ray-slab test restricted to the box's projected bounds; a z-buffer
keeps the nearest surface. Ray parameters are camera-z depths (rig.CameraRays), so the z-buffer is
also the depth map. The renderer also returns each camera's object-id buffer and, per object, how
many pixels its unoccluded silhouette covers: visibility = visible pixels / silhouette pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gaussianbev.runtime.geometry.bev_grid import BevGrid, ego_to_pixel
from gaussianbev.runtime.scene.scene_format import Camera

from . import world as W
from .ground import COARSE, FINE, paint_ground
from .rig import CameraRays

FAR = 1000.0  # metres of camera depth beyond which the ground is left to the sky (haze hides it)
NEAR = 0.05
SKY, GROUND, STATIC, OBJECT = 0, 1, 2, 3  # surface kinds
_EDGES = np.array([(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)])
_SIGNS = np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]],
                  np.float64)


def _texture_maps(grid: BevGrid, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap coordinates (cv2 puts texel centres on integers) of ground points on a texture grid."""
    u, v = ego_to_pixel(gx, gy, *grid.pixel_map())
    return (u - 0.5).astype(np.float32), (v - 0.5).astype(np.float32)


class CameraView:
    """Everything about one camera that does not change between frames (the ground is static)."""

    def __init__(self, cam: Camera):
        self.cam = cam
        rays = CameraRays.of(cam)
        self.origin, self.dirs = rays.origin, rays.dirs
        self.ego2cam_r = np.linalg.inv(cam.rotation_matrix)
        dz = self.dirs[..., 2].astype(np.float64)
        with np.errstate(divide="ignore"):
            t = np.where(dz < 0, -self.origin[2] / dz, np.inf)
        t[t > FAR] = np.inf
        self.ground_t = t.astype(np.float32)
        g = np.isfinite(t)
        gx = np.where(g, self.origin[0] + t * self.dirs[..., 0], 1e6)
        gy = np.where(g, self.origin[1] + t * self.dirs[..., 1], 1e6)
        self.fine_maps = _texture_maps(FINE, gx, gy)
        self.coarse_maps = _texture_maps(COARSE, gx, gy)
        cheb = np.maximum(np.abs(gx), np.abs(gy))
        self.fine_weight = np.clip((FINE.x_max - 2.0 - cheb) / 6.0, 0, 1).astype(np.float32)[..., None]
        unit = self.dirs / np.linalg.norm(self.dirs, axis=-1, keepdims=True)
        self.unit = unit.astype(np.float32)
        self.elevation = np.clip(unit[..., 2], 0, 1).astype(np.float32)

    def rect(self, corners: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel bounds (r0, r1, c0, c1) of a box's projection, its edges clipped at the near plane."""
        pc = (corners - self.origin) @ self.ego2cam_r.T
        z = pc[:, 2]
        front = z > NEAR
        if not front.any():
            return None
        pts = [pc[front]]
        a, b = pc[_EDGES[:, 0]], pc[_EDGES[:, 1]]
        za, zb = a[:, 2], b[:, 2]
        cross = (za > NEAR) != (zb > NEAR)
        if cross.any():
            s = (NEAR - za[cross]) / (zb[cross] - za[cross])
            pts.append(a[cross] + s[:, None] * (b[cross] - a[cross]))
        p = np.concatenate(pts)
        k = self.cam.K
        u = k[0, 0] * p[:, 0] / p[:, 2] + k[0, 1] * p[:, 1] / p[:, 2] + k[0, 2]
        v = k[1, 1] * p[:, 1] / p[:, 2] + k[1, 2]
        c0, c1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, self.cam.width)
        r0, r1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, self.cam.height)
        if c1 <= c0 or r1 <= r0:
            return None
        return r0, r1, c0, c1


def part_corners(p: W.Part) -> np.ndarray:
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    loc = _SIGNS * (p.size / 2)
    return np.stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1], loc[:, 2]], 1) + p.center


def _local(p: W.Part, origin: np.ndarray, d: np.ndarray):
    """Ray origin and directions in the part's frame (x along its yaw)."""
    c, s = np.float32(np.cos(p.yaw)), np.float32(np.sin(p.yaw))
    o = origin - p.center
    ox, oy, oz = c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]
    dx = c * d[..., 0] + s * d[..., 1]
    dy = c * d[..., 1] - s * d[..., 0]
    return (np.float32(ox), np.float32(oy), np.float32(oz)), (dx, dy, d[..., 2])


def ray_box(p: W.Part, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Entry parameter t of each ray into the box (slab method), inf where the ray misses it."""
    o, dl = _local(p, origin, d)
    half = (p.size / 2).astype(np.float32)
    t_near = None
    t_far = None
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            inv = np.float32(1.0) / dl[a]
            t1 = (-half[a] - o[a]) * inv
            t2 = (half[a] - o[a]) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            t_near = lo if t_near is None else np.maximum(t_near, lo)
            t_far = hi if t_far is None else np.minimum(t_far, hi)
    hit = (t_far >= t_near) & (t_near > 0)
    return np.where(hit, t_near, np.float32(np.inf))


def _face_light(p: W.Part, look: W.Look) -> np.ndarray:
    """Lambert + sky light of the six faces, indexed 2 * axis + (sign > 0)."""
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    normals = np.array([[-c, -s, 0], [c, s, 0], [s, -c, 0], [-s, c, 0], [0, 0, -1], [0, 0, 1]])
    lam = np.maximum(normals @ look.sun, 0) * look.sun_strength
    return (lam + look.ambient * (1 + 0.2 * normals[:, 2])).astype(np.float32)


def _pattern(p: W.Part, q: np.ndarray, axis: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo (m, 3) of the hit points q (m, 3) in the part frame: windows, wheels, lights, facades."""
    half = (p.size / 2).astype(np.float32)
    base = np.asarray(p.color, np.float32)
    col = np.broadcast_to(base, q.shape).copy()
    zb = q[:, 2] + half[2]  # height above the part's bottom
    side = axis == 1
    front = (axis == 0) & pos
    back = (axis == 0) & ~pos
    top = (axis == 2) & pos
    m = p.material
    glass = np.array([0.22, 0.18, 0.16], np.float32)
    dark = np.array([0.06, 0.06, 0.07], np.float32)
    if m in (W.BODY, W.VAN, W.BUS, W.CARGO):
        r = np.float32(min(0.36, 0.45 * p.size[2] if m == W.BODY else 0.5))
        wx = max(half[0] - 0.85, 0.3)
        for x0 in (-wx, wx):
            wheel = side & ((q[:, 0] - x0) ** 2 + (zb - r) ** 2 < r * r)
            col[wheel] = dark
            col[wheel & ((q[:, 0] - x0) ** 2 + (zb - r) ** 2 < 0.25 * r * r)] = (0.45, 0.45, 0.47)
        col[(axis != 2) & (zb < 0.12)] = dark
        lamp_h = 0.6 * p.size[2] if m == W.BODY else 0.35 * min(p.size[2], 2.0)
        lamp = (np.abs(zb - lamp_h) < 0.09) & (np.abs(q[:, 1]) > 0.6 * half[1]) & (np.abs(q[:, 1]) < 0.92 * half[1])
        col[front & lamp & (m != W.CARGO)] = (0.85, 0.9, 0.95)
        col[back & lamp] = (0.1, 0.1, 0.75)
    if m == W.CABIN:
        pillar = (np.abs(q[:, 0]) > half[0] - 0.1) & side
        win = ~top & ~pillar & (zb < 2 * half[2] - 0.06)
        col[win] = glass
    elif m == W.VAN:
        h = p.size[2]
        col[front & (zb > 0.55 * h) & (zb < 0.92 * h)] = glass
        col[side & (zb > 0.58 * h) & (zb < 0.88 * h) & (q[:, 0] > half[0] - 1.3)] = glass
    elif m == W.BUS:
        h = p.size[2]
        band = side & (zb > 0.45 * h) & (zb < 0.85 * h) & ((q[:, 0] + half[0]) % 1.4 > 0.18)
        col[band] = glass
        col[(front | back) & (zb > 0.38 * h) & (zb < 0.9 * h) & (np.abs(q[:, 1]) < 0.9 * half[1])] = glass
    elif m == W.HEAD:
        col[top | (back & (zb > 0.4 * p.size[2]))] = (0.1, 0.12, 0.15)
    elif m == W.BUILDING:
        a = np.where(axis == 0, q[:, 1] + half[1], q[:, 0] + half[0])
        win = (axis != 2) & (zb > 1.0) & (zb % 3.2 > 1.0) & (zb % 3.2 < 2.4) & (a % 3.4 > 0.9) & (a % 3.4 < 2.6)
        col[win] = col[win] * 0.35 + np.array([0.3, 0.22, 0.16], np.float32)
        col[top] *= 0.7
    elif m == W.CROWN:
        f = np.sin(q[:, 0] * 5.3 + 1.1) * np.sin(q[:, 1] * 4.7) * np.sin(q[:, 2] * 6.1 + 0.5)
        col *= (0.8 + 0.25 * f)[:, None]
    shiny = np.zeros(len(q), bool) if m in (W.PED, W.HEAD, W.TRUNK, W.CROWN, W.POLE) else np.all(col == glass, axis=1)
    return col, shiny


def _shade_part(p: W.Part, origin: np.ndarray, d: np.ndarray, t: np.ndarray, look: W.Look) -> np.ndarray:
    o, dl = _local(p, origin, d)
    q = np.stack([o[a] + t * dl[a] for a in range(3)], axis=1)
    rel = np.abs(q) / (p.size / 2).astype(np.float32)
    axis = np.argmax(rel, axis=1)
    pos = q[np.arange(len(q)), axis] > 0
    albedo, shiny = _pattern(p, q, axis, pos)
    light = _face_light(p, look)[2 * axis + pos]
    col = albedo * light[:, None]
    if shiny.any():  # glass reflects the sky a little
        col[shiny] += 0.12 * look.sky_horizon.astype(np.float32)
    return col


@dataclass
class Frame:
    """A rendered frame: per-camera images and buffers, per-object pixel counts."""

    images: list[np.ndarray]  # (h, w, 3) uint8 BGR
    depth: np.ndarray  # (N, h, w) float32 camera-z metres, 0 for sky
    object_ids: np.ndarray  # (N, h, w) int32 object index + 1 of the visible surface, 0 none
    surface: np.ndarray  # (N, h, w) uint8 SKY / GROUND / STATIC / OBJECT
    silhouette_px: np.ndarray  # (K,) pixels each object's unoccluded silhouette covers, all cameras
    visible_px: np.ndarray  # (K,) pixels where it is the nearest surface

    @property
    def visibility(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.silhouette_px > 0, self.visible_px / np.maximum(self.silhouette_px, 1), 0.0)


class Renderer:
    """Renders worlds for one rig; the per-camera constants are computed once."""

    def __init__(self, cameras: list[Camera]):
        self.cameras = cameras
        self.views = [CameraView(c) for c in cameras]

    def _draw_thing(self, view, thing, buf, oid: int, kind: int, look) -> int:
        rects = [view.rect(part_corners(p)) for p in thing.parts]
        rects = [r for r in rects if r is not None]
        if not rects:
            return 0
        r0, r1 = min(r[0] for r in rects), max(r[1] for r in rects)
        c0, c1 = min(r[2] for r in rects), max(r[3] for r in rects)
        d = view.dirs[r0:r1, c0:c1]
        best = np.full((r1 - r0, c1 - c0), np.inf, np.float32)
        which = np.zeros(best.shape, np.int8)
        for k, p in enumerate(thing.parts):
            t = ray_box(p, view.origin, d)
            closer = t < best
            best = np.where(closer, t, best)
            which[closer] = k
        silhouette = int(np.count_nonzero(np.isfinite(best)))
        zb = buf["depth"][r0:r1, c0:c1]
        win = best < zb
        if win.any():
            zb[win] = best[win]
            buf["ids"][r0:r1, c0:c1][win] = oid
            buf["surface"][r0:r1, c0:c1][win] = kind
            color = buf["color"][r0:r1, c0:c1]
            for k, p in enumerate(thing.parts):
                sel = win & (which == k)
                if sel.any():
                    color[sel] = _shade_part(p, view.origin, d[sel], best[sel], look)
        return silhouette

    def render(self, world: W.World, rng: np.random.Generator) -> Frame:
        look = world.look
        fine, coarse = paint_ground(world, FINE), paint_ground(world, COARSE)
        n_obj = len(world.objects)
        sil = np.zeros(n_obj, np.int64)
        vis = np.zeros(n_obj, np.int64)
        images, depths, ids_all, surf_all = [], [], [], []
        zen, hor = look.sky_zenith.astype(np.float32), look.sky_horizon.astype(np.float32)
        for ci, view in enumerate(self.views):
            h, w = view.cam.height, view.cam.width
            g_f = cv2.remap(fine, *view.fine_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            g_c = cv2.remap(coarse, *view.coarse_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            wf = view.fine_weight
            color = (g_f.astype(np.float32) * wf + g_c.astype(np.float32) * (1 - wf)) * np.float32(1 / 255)
            buf = {
                "depth": view.ground_t.copy(),
                "ids": np.zeros((h, w), np.int32),
                "surface": np.where(np.isfinite(view.ground_t), GROUND, SKY).astype(np.uint8),
                "color": color,
            }
            for i, thing in enumerate(world.objects):
                sil[i] += self._draw_thing(view, thing, buf, i + 1, OBJECT, look)
            for thing in world.statics:
                self._draw_thing(view, thing, buf, 0, STATIC, look)
            depth = buf["depth"]
            sky = ~np.isfinite(depth)
            # Sky: horizon-to-zenith gradient and a glow around the sun; haze by distance (Beer-Lambert).
            e = view.elevation[sky][:, None]
            sun_cos = view.unit[sky] @ look.sun.astype(np.float32)
            glow = (look.sun_strength * 0.5 * np.exp((sun_cos - 1) * 25))[:, None]
            color[sky] = hor + (zen - hor) * (1 - np.exp(-e * 5)) + glow * np.float32(1.0)
            hit = ~sky
            fog = (1 - np.exp(-depth[hit] / np.float32(look.fog_distance)))[:, None]
            color[hit] = color[hit] * (1 - fog) + hor * fog
            gain = np.float32(look.exposure * look.camera_gain[ci % len(look.camera_gain)] * 255.0)
            img = color * gain + rng.standard_normal(color.shape, dtype=np.float32) * np.float32(look.noise)
            img = cv2.GaussianBlur(np.clip(img, 0, 255), (3, 3), 0.6)
            images.append(np.round(img).astype(np.uint8))
            depths.append(np.where(sky, 0.0, depth).astype(np.float32))
            ids_all.append(buf["ids"])
            surf_all.append(buf["surface"])
            if n_obj:
                vis += np.bincount(buf["ids"].ravel(), minlength=n_obj + 1)[1:]
        return Frame(images, np.stack(depths), np.stack(ids_all), np.stack(surf_all), sil, vis)
