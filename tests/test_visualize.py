"""BeV colouring, camera mosaics and panels: the pictures `synth --preview`, `infer` and `demo` write."""

from __future__ import annotations

import numpy as np
import pytest

from gaussianbev.runtime.engine.visualize import (
    BACKGROUND,
    CLASS_COLORS,
    EGO_COLOR,
    camera_mosaic,
    colorize_bev,
    side_by_side,
)
from gaussianbev.runtime.geometry.bev_grid import CLASSES, BevGrid

GRID = BevGrid(-10.0, 10.0, -10.0, 10.0, 0.5)  # 40 x 40 cells


def _cell(img: np.ndarray, row: int, col: int, scale: int) -> tuple[int, ...]:
    return tuple(int(v) for v in img[row * scale + scale // 2, col * scale + scale // 2])


def test_colorize_bev_colours_classes_in_draw_order():
    m = np.zeros((4, 40, 40), np.uint8)
    v, p, d, lane = (CLASSES.index(c) for c in ("vehicle", "pedestrian", "drivable_area", "lane_boundary"))
    m[d, 2:8, 2:8] = 1
    m[v, 3, 3] = 1  # a vehicle on the road
    m[lane, 5, 5] = 1
    m[v, 6, 6] = m[p, 6, 6] = 1  # pedestrians are drawn over vehicles
    img = colorize_bev(m, GRID, scale=3)
    assert img.shape[1:] == (40 * 3, 3) and img.shape[0] > 40 * 3 and img.dtype == np.uint8
    assert _cell(img, 3, 3, 3) == CLASS_COLORS["vehicle"]
    assert _cell(img, 6, 6, 3) == CLASS_COLORS["pedestrian"]
    assert _cell(img, 5, 5, 3) == CLASS_COLORS["lane_boundary"]
    assert _cell(img, 2, 7, 3) == CLASS_COLORS["drivable_area"]
    assert _cell(img, 30, 3, 3) == BACKGROUND
    assert _cell(img, 19, 20, 3) == EGO_COLOR  # ego origin is the grid centre; the body reaches forward
    assert colorize_bev(m, GRID, scale=3, legend=False).shape == (120, 120, 3)
    assert colorize_bev(np.zeros((4, 200, 200)), BevGrid(), scale=2).shape == (400 + 22, 400, 3)  # one legend row
    legend = img[120:]
    for name in ("vehicle", "pedestrian", "drivable_area", "lane_boundary"):
        assert np.all(legend == CLASS_COLORS[name], axis=-1).sum() >= 100, name  # an 11x11 swatch


def test_colorize_bev_grid_lines_every_10_m():
    img = colorize_bev(np.zeros((4, 40, 40), np.float32), GRID, scale=2, legend=False, ego=False)
    assert img.shape == (80, 80, 3)
    lines = np.nonzero(np.any(img[:, 5] != BACKGROUND, axis=-1))[0]  # rows crossed by horizontal lines
    assert list(lines) == [0, 40]  # x = +10 m (top edge) and x = 0 m; x = -10 m is the bottom edge


def test_colorize_bev_thresholds_or_blends_probabilities():
    probs = np.zeros((4, 40, 40), np.float32)
    probs[0, 4, 4], probs[0, 4, 6] = 0.6, 0.4
    img = colorize_bev(probs, GRID, scale=2)
    assert _cell(img, 4, 4, 2) == CLASS_COLORS["vehicle"] and _cell(img, 4, 6, 2) == BACKGROUND
    soft = colorize_bev(probs, GRID, threshold=None, scale=2)
    expect = 0.4 * np.array(CLASS_COLORS["vehicle"]) + 0.6 * np.array(BACKGROUND)
    np.testing.assert_allclose(_cell(soft, 4, 6, 2), expect, atol=1)
    with pytest.raises(ValueError, match="expected a"):
        colorize_bev(probs[:3], GRID)


def _solid(i: int, hw=(45, 80)) -> np.ndarray:
    return np.full(hw + (3,), (20 * i + 40, 10, 200 - 20 * i), np.uint8)


def test_camera_mosaic_places_the_nuscenes_cameras():
    names = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]
    images = [_solid(i) for i in range(6)]
    mos = camera_mosaic(images, names)
    assert mos.shape == (90, 240, 3)
    where = {"CAM_FRONT_LEFT": (0, 0), "CAM_FRONT": (0, 1), "CAM_FRONT_RIGHT": (0, 2),
             "CAM_BACK_LEFT": (1, 0), "CAM_BACK": (1, 1), "CAM_BACK_RIGHT": (1, 2)}
    for i, name in enumerate(names):
        r, c = where[name]
        assert tuple(mos[r * 45 + 40, c * 80 + 70]) == tuple(images[i][0, 0]), name
        label = mos[r * 45 + 4:r * 45 + 20, c * 80 + 4:c * 80 + 60]
        # white text on a dark box (anti-aliased text peaks at 250 with OpenCV 4.11, at 255 with 4.12+)
        assert (label >= 240).all(axis=-1).any() and (label == 0).all(axis=-1).any()
    five = camera_mosaic(images[:3] + images[4:], names[:3] + names[4:])  # no CAM_BACK
    assert five.shape == (90, 240, 3) and not five[45:, 80:160].any()


def test_camera_mosaic_other_rigs_and_sizes():
    images = [_solid(i) for i in range(4)] + [_solid(5, (90, 160))]
    mos = camera_mosaic(images, ["a", "b", "c", "d", "e"])
    assert mos.shape == (90, 240, 3)
    assert tuple(mos[80, 120]) == tuple(images[4][0, 0])  # e: 2nd row, 2nd column, resized to the tile
    assert not mos[45:, 160:].any()
    with pytest.raises(ValueError):
        camera_mosaic(images, ["a"])


def test_side_by_side_pads_and_titles():
    a, b = _solid(1, (50, 30)), _solid(2, (20, 40))
    out = side_by_side([a, b], ["left", "right"], gap=4)
    assert out.shape == (50 + 24, 30 + 4 + 40, 3)
    assert np.array_equal(out[24:74, :30], a) and np.array_equal(out[24:44, 34:74], b)
    assert (out[:24, :30] > 200).any() and (out[:24, 34:] > 200).any()  # title text
    assert side_by_side([a, b]).shape == (50, 30 + 6 + 40, 3)  # no titles: no title bar


# -- titles, the model in the picture, symmetric legible metre labels ----------------
SHIPPED = BevGrid(-25.0, 25.0, -25.0, 25.0, 0.5)  # the default model's grid


def test_metre_labels_are_symmetric_and_outlined():
    from gaussianbev.runtime.engine.visualize import bev_scale, grid_label_positions

    scale = bev_scale(SHIPPED)
    h, w = SHIPPED.height * scale, SHIPPED.width * scale
    labels = grid_label_positions(SHIPPED, scale, 10.0, (h, w))
    texts = [t for t, _ in labels]
    lateral = [t for t, _ in sorted(labels, key=lambda lo: lo[1][0]) if t.endswith((" L", " R")) or t == "0"]
    assert lateral == ["20 m L", "10 m L", "0", "10 m R", "20 m R"]  # left to right
    forward = [t for t in texts if t.endswith(" m") and t[0] in "+-0"]
    assert {"+10 m", "0 m", "-10 m", "-20 m"} <= set(forward)
    # over a lane boundary everywhere, the labels still have dark pixels around the light text
    lanes = np.zeros((4, *SHIPPED.shape), bool)
    lanes[CLASSES.index("lane_boundary")] = True
    img = colorize_bev(lanes, SHIPPED, scale=scale, legend=False, ego=False)
    (text, (x, y)), = [(t, o) for t, o in grid_label_positions(SHIPPED, scale, 10.0, (h, w)) if t == "20 m R"]
    box = img[y - 12:y + 3, x - 2:x + 45].reshape(-1, 3)
    assert (box.max(axis=1) < 40).sum() > 20  # the outline
    assert (box.min(axis=1) > 150).sum() > 10  # the light text itself


def test_result_picture_titles_and_names_the_model(monkeypatch):
    from gaussianbev.runtime.engine import visualize

    seen = {}
    real = visualize.side_by_side

    def spy(panels, titles=None, **kw):
        seen["titles"] = titles
        return real(panels, titles, **kw)

    captions = []
    real_caption = visualize.caption_strip
    monkeypatch.setattr(visualize, "side_by_side", spy)
    monkeypatch.setattr(visualize, "caption_strip",
                        lambda w, text, **kw: captions.append(text) or real_caption(w, text))
    probs = np.zeros((4, *GRID.shape), np.float32)
    pic = visualize.render_frame(probs, GRID, 0.5, gt_masks=np.zeros((4, *GRID.shape), np.uint8),
                                 title="frame scene/000000", model="default_model_int8 (int8)")
    assert seen["titles"][0] == "prediction" and seen["titles"][1].startswith("truth")
    assert captions == ["frame scene/000000   model: default_model_int8 (int8)"]
    assert pic.shape[1] == real([colorize_bev(probs, GRID, scale=visualize.bev_scale(GRID))] * 2).shape[1]


# -- preview labels that ran together, IoU without `%`, faint grid lines -------------------
def _label_boxes(grid, scale):
    import cv2

    from gaussianbev.runtime.engine.visualize import FONT, LABEL_SCALE, grid_label_positions

    h, w = grid.height * scale, grid.width * scale
    out = []
    for text, (x, y) in grid_label_positions(grid, scale, 10.0, (h, w)):
        (tw, th), _ = cv2.getTextSize(text, FONT, LABEL_SCALE, 1)
        out.append((text, x, y - th, x + tw, y))
    return out


@pytest.mark.parametrize("grid, scale", [(BevGrid(-50.0, 50.0, -50.0, 50.0, 0.5), 2),  # gbev synth --preview
                                         (SHIPPED, None), (BevGrid(-50.0, 50.0, -50.0, 50.0, 0.25), 1)])
def test_metre_labels_never_overlap(grid, scale):
    from gaussianbev.runtime.engine.visualize import bev_scale

    boxes = _label_boxes(grid, scale or bev_scale(grid))
    lateral = sorted((b for b in boxes if b[0] == "0" or b[0].endswith((" L", " R"))), key=lambda b: b[1])
    assert len(lateral) >= 3 and [b[0] for b in lateral] == [b[0].replace("R", "L") if b[0].endswith("R") else
                                                             b[0].replace("L", "R") for b in lateral[::-1]]
    for a, b in zip(lateral, lateral[1:]):
        assert b[1] - a[3] >= 4, (a, b)  # 4 px between neighbours at least: no `50 m L40 m L`
    forward = sorted((b for b in boxes if b not in lateral), key=lambda b: b[2])
    for a, b in zip(forward, forward[1:]):
        assert b[2] - a[4] >= 2, (a, b)


def test_frame_iou_caption_is_in_percent():
    from gaussianbev.runtime.engine.visualize import frame_iou_text

    pred, gt = np.zeros((4, 4, 4), bool), np.zeros((4, 4, 4), np.uint8)
    pred[0, :2], gt[0, :1] = True, 1
    pred[2], gt[2] = True, 1
    pred[3, 0, 0] = True
    assert frame_iou_text(pred, gt) == "veh 50% ped - drv 100% lane 0%"


def test_grid_lines_stand_out_on_the_background_and_on_roads():
    m = np.zeros((4, 40, 40), np.uint8)
    m[CLASSES.index("drivable_area"), :, 20:] = 1  # road on the right half
    img = colorize_bev(m, GRID, scale=4, legend=False, ego=False).astype(int)
    line, off = 20 * 4, 20 * 4 + 8  # the x = 0 m row, and a row between lines
    assert (img[line, 10] - img[off, 10]).min() >= 60  # on the background (was 21 levels)
    assert (img[line, 150] - img[off, 150]).min() >= 30  # on the road (was ~0)
