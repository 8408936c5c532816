"""Loss values against hand computations; masks, empty masks and the uncertainty weighting."""

import math

import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")

from gaussianbev.nn.losses import (
    BCE_FACTOR,
    POS_WEIGHT,
    GaussianBeVLoss,
    balanced_mse_loss,
    bce_loss,
    depth_loss,
    depth_object_weights,
    offset_loss,
    soft_dice_loss,
)


def test_bce_pos_weight_and_ignored_pixels():
    logits = torch.tensor([[[[0.0, 2.0], [-1.0, 5.0]]]])
    target = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]])
    valid = torch.tensor([[[[1.0, 1.0], [1.0, 0.0]]]])  # the last pixel is ignored
    def sp(x):
        return math.log1p(math.exp(x))

    expect = (POS_WEIGHT * sp(-0.0) + sp(2.0) + POS_WEIGHT * sp(1.0)) / 3
    assert bce_loss(logits, target, valid).item() == pytest.approx(expect, rel=1e-6)
    # changing the ignored pixel changes nothing
    logits2 = logits.clone(); logits2[0, 0, 1, 1] = -50
    assert bce_loss(logits2, target, valid).item() == pytest.approx(expect, rel=1e-6)


def test_balanced_mse_and_offset():
    pred = torch.tensor([[[[0.9, 0.2, 0.1, 0.0]]]])
    gt = torch.tensor([[[[1.0, 0.0, 0.0, 0.0]]]])
    valid = torch.ones_like(gt)
    # positives: (0.1)^2; negatives: mean(0.04, 0.01, 0) -> 0.5 * (0.01 + 0.05/3)
    assert balanced_mse_loss(pred, gt, valid).item() == pytest.approx(0.5 * (0.01 + 0.05 / 3), rel=1e-6)
    off_p = torch.tensor([[[[1.0, 5.0]], [[-1.0, 5.0]]]])  # (1, 2, 1, 2)
    off_g = torch.tensor([[[[0.5, 0.0]], [[0.0, 0.0]]]])
    objects = torch.tensor([[[[1.0, 0.0]]]])
    assert offset_loss(off_p, off_g, objects).item() == pytest.approx(1.5)
    assert offset_loss(off_p, off_g, torch.zeros_like(objects)).item() == 0.0  # empty: 0, not NaN


def test_depth_loss_log_ratio_ignores_unknown():
    pred = torch.tensor([[[[10.0, 5.0], [3.0, 7.0]]]])
    gt = torch.tensor([[[[5.0, 0.0], [3.0, 0.0]]]])  # sparse: two known pixels
    assert depth_loss(pred, gt).item() == pytest.approx((math.log(2.0) + 0.0) / 2, rel=1e-6)
    assert depth_loss(pred, torch.zeros_like(gt)).item() == 0.0


def _batch(b=2, h=6, w=6, n=2):
    torch.manual_seed(0)
    masks = (torch.rand(b, 4, h, w) > 0.7).float()
    return {
        "masks": masks, "valid": torch.ones(b, 4, h, w), "center": torch.rand(b, 1, h, w),
        "offset": torch.randn(b, 2, h, w), "has_instance": torch.ones(b), "depth": torch.rand(b, n, 3, 3) * 20,
    }


def _out(b=2, h=6, w=6, n=2, early=True):
    out = {"seg": torch.randn(b, 4, h, w, requires_grad=True), "center": torch.randn(b, 1, h, w, requires_grad=True),
           "offset": torch.randn(b, 2, h, w, requires_grad=True),
           "depth": (torch.rand(b, n, 3, 3) * 20 + 0.5).requires_grad_()}
    if early:
        out.update({f"early_{k}": torch.randn_like(out[k], requires_grad=True) for k in ("seg", "center", "offset")})
    return out


def test_total_is_eq9_with_uncertainty_weights_and_gradients_reach_them():
    batch, out = _batch(), _out()
    crit = GaussianBeVLoss(early_supervision=True, depth_supervision=True, lambda_depth=0.7)
    total, logs = crit(out, batch)
    # zero log-variances: sem = 10 bce + 0.5 ctr + 0.5 off
    assert logs["sem"] == pytest.approx(BCE_FACTOR * logs["sem_bce"] + 0.5 * logs["sem_center"]
                                        + 0.5 * logs["sem_offset"], rel=1e-5)
    assert logs["total"] == pytest.approx(logs["sem"] + logs["early"] + 0.7 * logs["depth"], rel=1e-5)
    total.backward()
    params = dict(crit.named_parameters())
    assert set(params) == {f"{h}.{t}" for h in ("main", "early") for t in ("seg", "center", "offset")}
    # d/dw (10 e^-w L + 0.5 w) at w = 0 is 0.5 - 10 L
    assert params["main.seg"].grad.item() == pytest.approx(0.5 - BCE_FACTOR * logs["sem_bce"], rel=1e-4)
    assert out["depth"].grad is not None and out["early_seg"].grad is not None


def test_ablations_and_missing_instance_targets():
    batch, out = _batch(), _out(early=False)
    crit = GaussianBeVLoss(early_supervision=False, depth_supervision=False)
    _, logs = crit(out, batch)
    assert "early" not in logs and "depth" not in logs
    assert logs["total"] == pytest.approx(logs["sem"], rel=1e-6)
    batch["has_instance"] = torch.zeros(2)
    _, logs = crit(out, batch)
    assert logs["sem_center"] == 0.0 and logs["sem_offset"] == 0.0
    with pytest.raises(ValueError, match="early_seg"):
        GaussianBeVLoss(early_supervision=True)(out, batch)


def test_soft_dice_by_hand_ignored_cells_and_empty_classes():
    target = torch.zeros(2, 2, 3, 3)
    target[0, 0, 1, 1] = 1.0  # class 0: one cell in the first frame; class 1: empty everywhere
    valid = torch.ones_like(target)
    logits = torch.full_like(target, -4.0)
    logits[0, 0, 1, 1] = 2.0
    p = torch.sigmoid(logits)
    inter = p[:, 0][target[:, 0] > 0].sum()
    want0 = 1 - (2 * inter + 1) / (p[:, 0].sum() + 1 + 1)
    want1 = 1 - 1 / (p[:, 1].sum() + 1)  # empty class: pooled over the batch, not 0/0
    got = soft_dice_loss(logits, target, valid)
    assert got.shape == (2,)
    assert got[0].item() == pytest.approx(want0.item(), rel=1e-6)
    assert got[1].item() == pytest.approx(want1.item(), rel=1e-6)
    # exact masks cost ~0; ignored cells change nothing
    sharp = torch.where(target > 0, 20.0, -20.0)
    assert soft_dice_loss(sharp, target, valid).max().item() < 1e-6
    valid2 = valid.clone(); valid2[1, 0, 0, 0] = 0.0
    wild = logits.clone(); wild[1, 0, 0, 0] = 30.0
    assert torch.allclose(soft_dice_loss(wild, target, valid2), soft_dice_loss(logits, target, valid2))


def test_dice_weight_adds_a_term_only_for_weighted_classes():
    from gaussianbev.config import get_preset

    torch.manual_seed(0)
    b, h, w = 2, 8, 8
    masks = (torch.rand(b, 4, h, w) > 0.9).float()
    batch = {"masks": masks, "valid": torch.ones_like(masks), "has_instance": torch.ones(b, dtype=torch.bool),
             "center": torch.rand(b, 1, h, w), "offset": torch.randn(b, 2, h, w), "depth": torch.rand(b, 1, 2, 2) + 1}
    seg = torch.randn(b, 4, h, w, requires_grad=True)
    out = {"seg": seg, "center": torch.randn(b, 1, h, w), "offset": torch.randn(b, 2, h, w),
           "depth": torch.rand(b, 1, 2, 2) + 1}
    cfg = get_preset("tiny").with_(early_supervision=False)
    plain, logs = GaussianBeVLoss.from_config(cfg)(out, batch)
    assert "sem_dice" not in logs
    dice_cfg = cfg.with_(dice_weight=(0.0, 2.0, 0.0, 0.0))
    weighted, logs = GaussianBeVLoss.from_config(dice_cfg)(out, batch)
    want = 2.0 * soft_dice_loss(seg, masks, batch["valid"])[1]
    assert logs["sem_dice"] == pytest.approx(want.item(), rel=1e-5)
    assert (weighted - plain).item() == pytest.approx(want.item(), rel=1e-5)
    g_plain, = torch.autograd.grad(plain, seg)
    g_dice, = torch.autograd.grad(weighted, seg)
    changed = (g_dice - g_plain).abs().amax(dim=(0, 2, 3))
    assert changed[1] > 0 and changed[[0, 2, 3]].max() == 0  # only the pedestrian channel's gradient moves
    assert get_preset("paper").dice_weight == (0.0,) * 4  # the paper's loss stays the default
    with pytest.raises(ValueError, match="dice_weight has 3 entries for 4 classes"):
        GaussianBeVLoss(False, False, dice_weight=(1.0, 0.0, 0.0))(out, batch)


def test_object_weighted_depth_loss():
    pred = torch.tensor([[[[2.0, 4.0, 8.0, 5.0]]]])
    target = torch.tensor([[[[1.0, 4.0, 4.0, 0.0]]]])  # the last pixel is unknown
    obj = torch.tensor([[[[-1, 0, 1, 1]]]], dtype=torch.int8)
    w = depth_object_weights(obj, (3.0, 20.0))
    assert w.tolist() == [[[[1.0, 3.0, 20.0, 20.0]]]]
    ln2 = math.log(2.0)
    assert depth_loss(pred, target).item() == pytest.approx(2 * ln2 / 3, rel=1e-6)  # eq. 8: known pixels only
    assert depth_loss(pred, target, w).item() == pytest.approx((ln2 + 20 * ln2) / 3, rel=1e-6)
    # weights of 1 are the paper's loss: the module leaves the batch's labels unused
    from gaussianbev.config import get_preset

    cfg = get_preset("tiny").with_(early_supervision=False)
    assert GaussianBeVLoss.from_config(cfg).depth_object_weight is None
    weighted = GaussianBeVLoss.from_config(cfg.with_(depth_object_weight=(3.0, 20.0)))
    b, h, wd = 1, 4, 4
    batch = {"masks": torch.zeros(b, 4, h, wd), "valid": torch.ones(b, 4, h, wd), "has_instance": torch.ones(b),
             "center": torch.zeros(b, 1, h, wd), "offset": torch.zeros(b, 2, h, wd), "depth": target}
    out = {"seg": torch.zeros(b, 4, h, wd), "center": torch.zeros(b, 1, h, wd), "offset": torch.zeros(b, 2, h, wd),
           "depth": pred}
    with pytest.raises(ValueError, match="no depth_object map"):
        weighted(out, batch)
    _, logs = weighted(out, dict(batch, depth_object=obj))
    assert logs["depth"] == pytest.approx(21 * ln2 / 3, rel=1e-5)
