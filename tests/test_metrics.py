"""IoU accumulation over a split, thresholds and the visibility filter, on hand-made masks."""

import math

import numpy as np
import pytest

from gaussianbev.runtime.evaluation.metrics import IoUAccumulator
from gaussianbev.runtime.geometry.bev_grid import CLASSES
from gaussianbev.runtime.scene.gt_utils import visibility_valid_mask


def _stack(*masks):
    return np.stack(masks).astype(np.float32)


def test_iou_exact_counts_and_split_accumulation():
    z = np.zeros((4, 4))
    gt1 = z.copy(); gt1[0, :2] = 1  # 2 positives
    pr1 = z.copy(); pr1[0, :3] = 0.9  # 3 predicted, 2 hit
    gt2 = z.copy(); gt2[1:3, 1:3] = 1  # 4 positives
    pr2 = z.copy(); pr2[1, 1] = 0.7  # 1 predicted, 1 hit
    acc = IoUAccumulator()
    acc.update(_stack(pr1, z, z, z), _stack(gt1, z, z, z))
    acc.update(_stack(pr2, z, z, z), _stack(gt2, z, z, z))
    res = acc.result()
    # over the split: I = 2 + 1, U = 3 + 4 (not the mean of the per-frame 66.7 % and 25 %)
    assert res["counts"]["vehicle"] == {"intersection": 3, "union": 7, "gt_pixels": 6, "pred_pixels": 4}
    assert res["iou"]["vehicle"] == pytest.approx(100 * 3 / 7)
    assert math.isnan(res["iou"]["pedestrian"])  # never present: undefined, not 0 or 100
    assert res["mean_iou"] == pytest.approx(100 * 3 / 7)
    assert res["frames"] == 2


def test_threshold_on_probabilities_and_logits():
    gt = np.zeros((1, 4, 2, 2)); gt[0, 0, 0, 0] = 1
    p = np.zeros((1, 4, 2, 2)); p[0, 0, 0, 0] = 0.5; p[0, 0, 1, 1] = 0.51  # 0.5 itself is not positive
    acc = IoUAccumulator()
    acc.update(p, gt)
    assert acc.result()["counts"]["vehicle"]["intersection"] == 0
    assert acc.result()["counts"]["vehicle"]["union"] == 2
    logits = np.full((1, 4, 2, 2), -3.0); logits[0, 0, 0, 0] = 0.2
    acc2 = IoUAccumulator()
    acc2.update(logits, gt, logits=True)
    assert acc2.iou()["vehicle"] == 100.0
    acc3 = IoUAccumulator(threshold=0.4)  # logit(0.4) = -0.405
    logits[0, 0, 1, 1] = -0.3
    acc3.update(logits, gt, logits=True)
    assert acc3.iou()["vehicle"] == 50.0


def test_visibility_filter_ignores_low_visibility_objects_only_for_object_classes():
    vis = np.array([[1, 1, 2], [0, 3, 4], [0, 0, 1]], dtype=np.uint8)
    ign = ~visibility_valid_mask(vis, 2)
    assert ign.shape == (4, 3, 3)
    expect = vis == 1
    np.testing.assert_array_equal(ign[CLASSES.index("vehicle")], expect)
    np.testing.assert_array_equal(ign[CLASSES.index("pedestrian")], expect)
    assert not ign[CLASSES.index("drivable_area")].any() and not ign[CLASSES.index("lane_boundary")].any()
    assert visibility_valid_mask(vis, 0).all() and visibility_valid_mask(vis, 1).all()
    np.testing.assert_array_equal(~visibility_valid_mask(vis, 4)[0], (vis >= 1) & (vis <= 3))

    # A token-1 vehicle predicted as negative is neither a miss nor, predicted positive, a false alarm.
    gt = np.zeros((4, 3, 3)); gt[0] = vis > 0; gt[2] = 1
    pred = np.zeros((4, 3, 3)); pred[0] = vis >= 2; pred[2] = 1
    pred[0, 1, 0] = 1  # a false positive on background
    pred[0, 0, 0] = 1  # a hit on an ignored (token-1) cell; the other token-1 cells are misses
    acc = IoUAccumulator()
    acc.update(pred, gt, ~ign)
    c = acc.result()["counts"]["vehicle"]
    # valid vehicle GT = tokens >= 2 (3 cells), all predicted; plus one false positive at (1, 0)
    assert (c["intersection"], c["union"]) == (3, 4)
    assert acc.iou()["drivable_area"] == 100.0  # map classes keep every pixel
    unfiltered = IoUAccumulator()
    unfiltered.update(pred, gt)
    assert unfiltered.result()["counts"]["vehicle"]["union"] > 4  # the ignored misses count without the filter


def test_valid_mask_shapes_merge_and_errors():
    rng = np.random.default_rng(0)
    p = rng.random((3, 4, 5, 5)); g = rng.random((3, 4, 5, 5)) > 0.6
    valid2d = rng.random((3, 5, 5)) > 0.7
    a = IoUAccumulator(); a.update(p, g, valid2d)
    b = IoUAccumulator(); b.update(p, g, np.repeat(valid2d[:, None], 4, axis=1))
    np.testing.assert_array_equal(a.counts_array(), b.counts_array())
    m = IoUAccumulator(); m.update(p[:1], g[:1], valid2d[:1])
    n = IoUAccumulator(); n.update(p[1:], g[1:], valid2d[1:])
    m.merge(n)
    np.testing.assert_array_equal(m.counts_array(), a.counts_array())
    r = IoUAccumulator(); r.load_counts_array(a.counts_array())
    assert r.result() == a.result()
    with pytest.raises(ValueError, match="does not match"):
        a.update(p, g[:, :, :4])
    with pytest.raises(ValueError, match="threshold"):
        IoUAccumulator(threshold=1.0)


def test_valid_mask_polarity_visibility_filter_and_missing_map():
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.scene.gt_utils import valid_mask

    inside = np.ones((3, 4), dtype=bool)
    inside[:, 0] = False  # cells warped in from outside the ground truth
    vis = np.zeros((3, 4), dtype=np.uint8)
    vis[1, 1], vis[1, 2], vis[2, 3] = 1, 2, 4
    gt = {"inside": inside, "visibility": vis}
    valid = valid_mask(gt, 0, "f.npz")
    assert valid.shape == (len(CLASSES), 3, 4) and valid.dtype == bool
    np.testing.assert_array_equal(valid, np.broadcast_to(inside, valid.shape))  # True = the pixel counts
    np.testing.assert_array_equal(valid_mask(gt, 1, "f.npz"), valid)  # 1 keeps every object
    v2 = valid_mask(gt, 2, "f.npz")
    objects = [c for c, name in enumerate(CLASSES) if name in ("vehicle", "pedestrian")]
    for c in range(len(CLASSES)):
        expect = inside.copy()
        if c in objects:
            expect[1, 1] = False  # token 1 (<= 40 %) ignored for object classes only
        np.testing.assert_array_equal(v2[c], expect)
    assert not valid_mask(gt, 3, "f.npz")[objects[0], 1, 2]
    del gt["visibility"]
    np.testing.assert_array_equal(valid_mask(gt, 1, "f.npz"), valid)  # not needed: no error
    with pytest.raises(UserError, match=r"^scene/gt/0001\.npz: no 'visibility' map, needed for min_visibility 2$"):
        valid_mask(gt, 2, "scene/gt/0001.npz")
