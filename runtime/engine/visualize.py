"""Pictures for people: coloured BeV maps, camera mosaics, titled panels (NumPy + OpenCV, BGR uint8).

Shared by `gbev synth --preview`, `gbev infer` and `gbev demo`. BeV images use the grid layout of
bev_grid.py (row 0 = +x forward at the top, column 0 = +y left), upscaled by an integer factor so
every cell stays a crisp square.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..geometry.bev_grid import CLASSES, BevGrid

BACKGROUND = (28, 28, 28)
GRID_LINE = (150, 150, 150)  # blended GRID_ALPHA over the map: ~100 on the background, ~130 on a road
GRID_ALPHA = 0.6
# BGR colour of each class, drawn in this order: drivable area underneath, lanes, then objects on top.
CLASS_COLORS = {
    "drivable_area": (96, 96, 96),
    "lane_boundary": (0, 215, 255),
    "vehicle": (255, 144, 30),
    "pedestrian": (60, 20, 230),
}
DRAW_ORDER = ("drivable_area", "lane_boundary", "vehicle", "pedestrian")
EGO_COLOR = (235, 235, 235)
EGO_BODY = ((-1.0, 3.7), (-0.95, 0.95))  # ego x and y extent in metres (origin under the rear axle)
MOSAIC_SLOTS = {
    "CAM_FRONT_LEFT": (0, 0), "CAM_FRONT": (0, 1), "CAM_FRONT_RIGHT": (0, 2),
    "CAM_BACK_LEFT": (1, 0), "CAM_BACK": (1, 1), "CAM_BACK_RIGHT": (1, 2),
}
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _alpha(layer: np.ndarray, threshold: float | None) -> np.ndarray:
    """Per-cell opacity in [0, 1]: thresholded (binary) or the probability itself (threshold None)."""
    layer = np.asarray(layer)
    if layer.dtype == bool or np.issubdtype(layer.dtype, np.integer):
        return (layer > 0).astype(np.float32)
    if threshold is None:
        return np.clip(layer.astype(np.float32), 0.0, 1.0)
    return (layer >= threshold).astype(np.float32)


def _blend(img: np.ndarray, alpha: np.ndarray, color) -> None:
    a = alpha[..., None]
    img[:] = img * (1 - a) + np.asarray(color, np.float32) * a


def colorize_bev(
    masks: np.ndarray,
    grid: BevGrid,
    threshold: float | None = 0.5,
    scale: int = 2,
    legend: bool = True,
    ego: bool = True,
    grid_step: float = 10.0,
    classes: tuple[str, ...] = CLASSES,
) -> np.ndarray:
    """A BGR picture of a (len(classes), H, W) mask or probability stack on `grid`.

    Float input is thresholded at `threshold` (None: drawn with the probability as opacity); masks
    are drawn in DRAW_ORDER over a dark background with `grid_step` metre grid lines, the ego
    vehicle as a white box with a heading notch at the ego origin, and a legend strip underneath.
    """
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[0] != len(classes) or masks.shape[1:] != grid.shape:
        raise ValueError(f"expected a ({len(classes)}, {grid.height}, {grid.width}) stack, got {masks.shape}")
    scale = max(1, int(scale))
    h, w = grid.height * scale, grid.width * scale

    def up(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST) if scale > 1 else a

    img = np.empty((h, w, 3), np.float32)
    img[:] = BACKGROUND
    # Grid lines go over the drivable area (so they show on roads) and under everything else.
    for name in DRAW_ORDER:
        if name == "lane_boundary" and grid_step > 0:
            _grid_lines(img, grid, scale, grid_step)
        if name in classes:
            _blend(img, up(_alpha(masks[classes.index(name)], threshold)), CLASS_COLORS[name])
    out = np.round(img).astype(np.uint8)
    if ego:
        draw_ego(out, grid, scale)
    if grid_step > 0 and min(h, w) >= LABEL_MIN_PIXELS:
        _grid_labels(out, grid, scale, grid_step)
        _scale_bar(out, grid_step, grid.resolution, scale)
    if legend:
        out = np.concatenate([out, legend_strip(w, [c for c in DRAW_ORDER if c in classes])], axis=0)
    return out


LABEL_MIN_PIXELS = 200  # smaller maps have no room for grid labels
LABEL_COLOR = (200, 200, 200)


LABEL_SCALE = 0.4


def grid_label_positions(grid: BevGrid, scale: int, step: float,
                         shape: tuple[int, int]) -> list[tuple[str, tuple[int, int]]]:
    """(text, bottom-left origin) of each metre label: forward distance x at the right edge, above its line;
    lateral y (`L` / `R`) in the top row, centred on its line. A label is drawn when it fits inside the
    map, so a grid symmetric about the ego car gets symmetric labels (`20 m L` ... `20 m R`)."""
    h, w = shape
    out = []
    (_, top_h), _ = cv2.getTextSize("0", FONT, LABEL_SCALE, 1)
    top_row = top_h + 4  # the lateral labels' band: the forward labels keep below it
    gap = step / grid.resolution * scale  # pixels between two grid lines
    xs = np.arange(math.ceil(grid.x_min / step) * step, grid.x_max + 1e-9, step)
    ys = np.arange(math.ceil(grid.y_min / step) * step, grid.y_max + 1e-9, step)

    def forward(x):
        return f"{x:+.0f} m" if round(x) else "0 m"

    def lateral(y):
        return f"{abs(y):.0f} m {'L' if y > 0 else 'R'}" if round(y) else "0"

    widest = max(cv2.getTextSize(lateral(y), FONT, LABEL_SCALE, 1)[0][0] for y in ys) if len(ys) else 0
    # every k-th line labelled (0 m included, symmetric) so labels never run together (`--preview` at +-50 m)
    k_lateral = max(1, math.ceil((widest + 8) / gap))
    k_forward = max(1, math.ceil((top_h + 6) / gap))
    for x in xs:
        if round(x / step) % k_forward:
            continue
        r = int(round(grid.to_pixels((x, 0.0))[1] * scale))
        text = forward(x)
        (tw, th), _ = cv2.getTextSize(text, FONT, LABEL_SCALE, 1)
        if r - 3 - th >= top_row + 2 and r < h - 2:
            out.append((text, (w - tw - 4, r - 3)))
    for y in ys:
        if round(y / step) % k_lateral:
            continue
        c = int(round(grid.to_pixels((0.0, y))[0] * scale))
        text = lateral(y)
        (tw, th), _ = cv2.getTextSize(text, FONT, LABEL_SCALE, 1)
        x0 = c - tw // 2
        if x0 >= 2 and x0 + tw <= w - 2:
            out.append((text, (x0, top_h + 3)))
    return out


def outlined_text(img: np.ndarray, text: str, org: tuple[int, int], font_scale: float = LABEL_SCALE,
                  color=LABEL_COLOR) -> None:
    """Light text with a dark outline: legible over lane lines, roads and objects alike."""
    cv2.putText(img, text, org, FONT, font_scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, font_scale, color, 1, cv2.LINE_AA)


def _grid_labels(img: np.ndarray, grid: BevGrid, scale: int, step: float) -> None:
    """Metres at the grid lines (grid_label_positions), outlined."""
    for text, org in grid_label_positions(grid, scale, step, img.shape[:2]):
        outlined_text(img, text, org)


def _scale_bar(img: np.ndarray, step: float, resolution: float, scale: int) -> None:
    """A `step`-metre bar with its length written beside it, on a dark box at the bottom-left corner."""
    length = int(round(step / resolution * scale))
    text = f"{step:g} m"
    (tw, th), _ = cv2.getTextSize(text, FONT, 0.4, 1)
    h = img.shape[0]
    x0, y = 8, h - 10
    if x0 + length + tw + 14 > img.shape[1] // 2:
        return  # a bar wider than half the map says nothing
    cv2.rectangle(img, (x0 - 5, y - th - 6), (x0 + length + tw + 12, h - 3), (0, 0, 0), -1)
    cv2.line(img, (x0, y), (x0 + length, y), (230, 230, 230), 2)
    for x in (x0, x0 + length):
        cv2.line(img, (x, y - 4), (x, y + 3), (230, 230, 230), 1)
    cv2.putText(img, text, (x0 + length + 6, y + 3), FONT, 0.4, (230, 230, 230), 1, cv2.LINE_AA)


def _grid_lines(img: np.ndarray, grid: BevGrid, scale: int, step: float) -> None:
    """Thin lines where x or y is a multiple of `step` metres (blended, so the map shows through)."""
    for x in np.arange(math.ceil(grid.x_min / step) * step, grid.x_max + 1e-9, step):
        r = int(round(grid.to_pixels((x, 0.0))[1] * scale))
        if 0 <= r < img.shape[0]:
            img[r] = img[r] * (1 - GRID_ALPHA) + np.asarray(GRID_LINE, np.float32) * GRID_ALPHA
    for y in np.arange(math.ceil(grid.y_min / step) * step, grid.y_max + 1e-9, step):
        c = int(round(grid.to_pixels((0.0, y))[0] * scale))
        if 0 <= c < img.shape[1]:
            img[:, c] = img[:, c] * (1 - GRID_ALPHA) + np.asarray(GRID_LINE, np.float32) * GRID_ALPHA


def draw_ego(img: np.ndarray, grid: BevGrid, scale: int) -> None:
    """The ego vehicle's outline, pointing forward (up), in place."""
    (x0, x1), (y0, y1) = EGO_BODY
    body = np.array([[x1, y1], [x1, y0], [x0, y0], [x0, y1]])
    uv = grid.to_pixels(body) * scale
    pts = np.round(uv * 16).astype(np.int32)
    cv2.fillPoly(img, [pts], EGO_COLOR, cv2.LINE_AA, 4)
    nose = grid.to_pixels(np.array([[x1, 0.0], [x1 - 1.2, 0.6], [x1 - 1.2, -0.6]])) * scale
    cv2.fillPoly(img, [np.round(nose * 16).astype(np.int32)], (40, 40, 40), cv2.LINE_AA, 4)


def legend_strip(width: int, names: list[str], row_height: int = 20) -> np.ndarray:
    """A dark strip with a colour swatch and the name of each class, wrapped onto more rows if narrow."""
    items, x, row = [], 6, 0
    for name in names:
        text = name.replace("_", " ")
        (tw, _), _ = cv2.getTextSize(text, FONT, 0.4, 1)
        if x > 6 and x + 14 + tw > width:
            x, row = 6, row + 1
        items.append((x, row, name, text))
        x += 14 + tw + 12
    strip = np.empty((row_height * (row + 1) + 2, width, 3), np.uint8)
    strip[:] = (15, 15, 15)
    for x, r, name, text in items:
        y = r * row_height
        cv2.rectangle(strip, (x, y + 6), (x + 10, y + 16), CLASS_COLORS[name], -1)
        cv2.putText(strip, text, (x + 14, y + 15), FONT, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
    return strip


def label(img: np.ndarray, text: str, org: tuple[int, int] = (4, 4), font_scale: float = 0.45) -> None:
    """White text on a dark box at the top-left corner `org`, in place."""
    (tw, th), base = cv2.getTextSize(text, FONT, font_scale, 1)
    x, y = org
    cv2.rectangle(img, (x, y), (x + tw + 6, y + th + base + 4), (0, 0, 0), -1)
    cv2.putText(img, text, (x + 3, y + th + 2), FONT, font_scale, (255, 255, 255), 1, cv2.LINE_AA)


def camera_mosaic(images: list[np.ndarray], names: list[str], tile_size: tuple[int, int] | None = None) -> np.ndarray:
    """A labelled grid of camera images.

    The nuScenes cameras go 2x3 (top FRONT_LEFT, FRONT, FRONT_RIGHT; bottom BACK_LEFT, BACK,
    BACK_RIGHT; a missing one leaves its tile black); any other set fills rows of three in the
    given order. Tiles are `tile_size` (w, h), by default the first image's size.
    """
    if len(images) != len(names) or not images:
        raise ValueError(f"{len(images)} images for {len(names)} names")
    tw, th = tile_size or (images[0].shape[1], images[0].shape[0])
    if all(n in MOSAIC_SLOTS for n in names) and len(set(names)) == len(names):
        slots = [MOSAIC_SLOTS[n] for n in names]
        rows = 1 + max(r for r, _ in slots)
        cols = 3
    else:
        cols = min(3, len(images))
        rows = math.ceil(len(images) / cols)
        slots = [(i // cols, i % cols) for i in range(len(images))]
    out = np.zeros((rows * th, cols * tw, 3), np.uint8)
    for img, name, (r, c) in zip(images, names, slots):
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if img.shape[:2] != (th, tw):
            interp = cv2.INTER_AREA if img.shape[1] > tw else cv2.INTER_LINEAR
            img = cv2.resize(img, (tw, th), interpolation=interp)
        tile = out[r * th:(r + 1) * th, c * tw:(c + 1) * tw]
        tile[:] = img
        label(tile, name)
    return out


def side_by_side(panels: list[np.ndarray], titles: list[str] | None = None, gap: int = 6,
                 title_height: int = 24) -> np.ndarray:
    """Panels in a row, each under its title, padded (never resampled) to a common height."""
    titles = titles or [""] * len(panels)
    if len(titles) != len(panels):
        raise ValueError(f"{len(titles)} titles for {len(panels)} panels")
    th = title_height if any(titles) else 0
    height = max(p.shape[0] for p in panels) + th
    width = sum(p.shape[1] for p in panels) + gap * (len(panels) - 1)
    out = np.empty((height, width, 3), np.uint8)
    out[:] = (20, 20, 20)
    x = 0
    for panel, title in zip(panels, titles):
        if panel.ndim == 2:
            panel = cv2.cvtColor(panel, cv2.COLOR_GRAY2BGR)
        out[th:th + panel.shape[0], x:x + panel.shape[1]] = panel
        if title:
            cv2.putText(out, title, (x + 4, th - 7), FONT, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
        x += panel.shape[1] + gap
    return out


BEV_MIN_PIXELS = 400  # BeV cells are upscaled by an integer factor until the map is at least this big


def bev_scale(grid: BevGrid) -> int:
    """The one scale rule of result pictures: the smallest integer upscale that makes the map >= BEV_MIN_PIXELS."""
    return max(1, math.ceil(BEV_MIN_PIXELS / max(grid.shape)))


SHORT_NAMES = {"vehicle": "veh", "pedestrian": "ped", "drivable_area": "drv", "lane_boundary": "lane"}


def frame_iou_text(pred: np.ndarray, gt: np.ndarray, classes: tuple[str, ...] = CLASSES) -> str:
    """This frame's IoU per class in percent (`-` where neither shows the class), e.g.
    `veh 45% ped - drv 88% lane 30%`."""
    parts = []
    for i, name in enumerate(classes):
        p, g = pred[i].astype(bool), gt[i] > 0
        union = int((p | g).sum())
        parts.append(f"{SHORT_NAMES.get(name, name)} {100.0 * (p & g).sum() / union:.0f}%" if union else
                     f"{SHORT_NAMES.get(name, name)} -")
    return " ".join(parts)


def caption_strip(width: int, text: str, height: int = 22) -> np.ndarray:
    """A dark strip with one line of text (what the picture shows: frame, model, precision)."""
    strip = np.empty((height, width, 3), np.uint8)
    strip[:] = (20, 20, 20)
    cv2.putText(strip, text, (6, height - 7), FONT, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    return strip


def render_frame(probs: np.ndarray, grid: BevGrid, threshold: float = 0.5, images: list[np.ndarray] | None = None,
                 names: list[str] | None = None, gt_masks: np.ndarray | None = None, title: str = "",
                 model: str = "") -> np.ndarray:
    """The picture of one result (`gbev infer`, `gbev demo`, `BevResult.render`): the predicted BeV
    ("prediction"), then the ground truth when given ("truth", with the frame's IoU), then the camera
    mosaic when images are given, scaled to the BeV's height; underneath, a caption with `title` (the
    frame) and `model` (which model and precision made the prediction)."""
    scale = bev_scale(grid)
    bev = colorize_bev(probs, grid, threshold=threshold, scale=scale)
    panels, titles = [bev], ["prediction"]
    if gt_masks is not None:
        panels.append(colorize_bev(gt_masks, grid, scale=scale))
        titles.append(f"truth: IoU {frame_iou_text(probs >= threshold, gt_masks)}")
    if images:
        rows = 1 if len(images) <= 3 else 2
        tile_h = max(16, bev.shape[0] // rows)
        tile_w = max(16, round(tile_h * images[0].shape[1] / images[0].shape[0]))
        names = list(names) if names is not None else [f"camera {i}" for i in range(len(images))]
        panels.append(camera_mosaic(images, names, (tile_w, tile_h)))
        titles.append("cameras")
    picture = side_by_side(panels, titles)
    caption = "   ".join(t for t in (title, f"model: {model}" if model else "") if t)
    if caption:
        picture = np.concatenate([picture, caption_strip(picture.shape[1], caption)], axis=0)
    return picture
