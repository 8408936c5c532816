"""Mixed-precision training (`gbev train --autocast`), per-class BCE weights and `--init`: bfloat16
where it is safe, float32 where precision.py says it must stay, the same loss as float32 to within
bfloat16's rounding, and one-line errors for bad flags."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
import torch.nn.functional as F

from gaussianbev.nn.losses import GaussianBeVLoss, bce_loss
from gaussianbev.nn.precision import autocast, float32_region
from gaussianbev.training.recipe import TrainOptions, TrainStep
from gaussianbev.training.run import train

sys.path.insert(0, str(Path(__file__).parent))
from test_data import write_toy_scene
from test_train import SMALL, _opts


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("precision")
    return write_toy_scene(root / "train", frames=4, seed=3), write_toy_scene(root / "val", frames=2, seed=98)


def _batch(toy, cfg):
    from gaussianbev.data.dataset import Augmentation, SceneDataset, collate

    ds = SceneDataset(toy[0], (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(), 0)
    return collate([ds[0], ds[1]])


def _small_cfg():
    from gaussianbev.training.recipe import model_config

    return model_config(TrainOptions(data="", out="", config_overrides=SMALL))


def test_bf16_autocast_keeps_decoding_rasterizer_and_depthwise_convs_float32(toy):
    from gaussianbev.nn.efficientnet import DepthwiseConv2d
    from gaussianbev.nn.model import build_model

    torch.manual_seed(0)
    cfg = _small_cfg()
    model = build_model(cfg)
    seen = {}
    for name, m in model.named_modules():
        if isinstance(m, (DepthwiseConv2d, torch.nn.Conv2d)):
            m.register_forward_hook(
                lambda mod, i, o, name=name: seen.setdefault(type(mod).__name__, set()).add(o.dtype))
    b = _batch(toy, cfg)
    with autocast("bf16", "cpu"):
        out = model(b["images"], b["intrinsics"], b["cam2ego"])
    assert seen["DepthwiseConv2d"] == {torch.float32}
    assert torch.bfloat16 in seen["Conv2d"]  # the dense convs do run in bfloat16
    assert out["bev"].dtype == torch.float32 and out["depth"].dtype == torch.float32  # rasterizer, eq. 1


def test_bf16_step_matches_fp32_loss_and_gradients_as_closely_as_input_noise(toy):
    """At random init the generator's gradients are chaotic (the rasterizer's depth order and tiles
    switch): a 0.4 % perturbation of the images (bfloat16's resolution) turns them as far as bfloat16
    does. So the bar is: the loss within 2 %, the early heads' gradients (straight on the float32
    rasterized map) aligned, and bfloat16 no farther from float32 than that input noise."""
    from gaussianbev.nn.model import build_model

    cfg = _small_cfg()
    b = _batch(toy, cfg)
    noisy = dict(b, images=b["images"] * (1 + 4e-3 * torch.randn(b["images"].shape,
                                                                 generator=torch.Generator().manual_seed(5))))
    results = {}
    for name, prec, batch in (("fp32", "fp32", b), ("bf16", "bf16", b), ("noise", "fp32", noisy)):
        torch.manual_seed(0)
        step = TrainStep(build_model(cfg), GaussianBeVLoss.from_config(cfg), prec)
        loss, _ = step(batch)
        assert loss.dtype == torch.float32
        loss.backward()
        grads = {n: p.grad.flatten() for n, p in step.named_parameters() if p.grad is not None}
        results[name] = (loss.item(), grads)

    def cos(a: str, c: str, prefix: str = "") -> float:
        keys = [k for k in results["fp32"][1] if k.startswith(prefix)]
        return F.cosine_similarity(torch.cat([results[a][1][k] for k in keys]),
                                   torch.cat([results[c][1][k] for k in keys]), dim=0).item()

    l32, l16 = results["fp32"][0], results["bf16"][0]
    assert abs(l16 - l32) < 0.02 * abs(l32), (l32, l16)
    assert cos("fp32", "bf16", "model.early_heads") > 0.95
    assert cos("fp32", "bf16") >= cos("fp32", "noise") - 0.05


def test_float32_region_is_a_no_op_outside_autocast():
    x = torch.ones(2, dtype=torch.float64)
    ctx, (y,) = float32_region(x)
    with ctx:
        assert y.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")


def test_per_class_pos_weight_weighs_each_class_positives():
    logits = torch.randn(1, 4, 3, 3, generator=torch.Generator().manual_seed(0))
    target = (torch.rand(1, 4, 3, 3, generator=torch.Generator().manual_seed(1)) > 0.5).float()
    valid = torch.ones_like(target)
    weights = (2.13, 10.0, 1.0, 3.0)
    got = bce_loss(logits, target, valid, weights)
    p = torch.sigmoid(logits)
    w = torch.tensor(weights).view(1, 4, 1, 1)
    want = -(w * target * torch.log(p) + (1 - target) * torch.log(1 - p)).mean()
    assert torch.allclose(got, want, atol=1e-6)
    assert torch.allclose(bce_loss(logits, target, valid, 2.13), bce_loss(logits, target, valid, (2.13,) * 4))


def test_tiny_preset_weighs_pedestrians_and_paper_keeps_simple_bev():
    from gaussianbev.config import get_preset

    assert get_preset("tiny").pos_weight[1] > get_preset("tiny").pos_weight[0]
    assert get_preset("paper").pos_weight == (2.13,) * 4


def test_init_starts_from_a_checkpoint(toy, tmp_path):
    first = tmp_path / "first"
    train(_opts(toy, first, steps=2, val_data=None))
    from gaussianbev.training.checkpoint import load_checkpoint

    _, base, _ = load_checkpoint(first / "last.pt")
    for init, close in ((str(first / "last.pt"), True), (None, False)):
        out = tmp_path / f"tuned_{close}"
        train(_opts(toy, out, steps=1, lr=1e-9, val_data=None, seed=123, init=init))
        _, tuned, _ = load_checkpoint(out / "last.pt")
        key = next(k for k in base if k.endswith("weight") and base[k].ndim == 4)
        assert np.allclose(base[key].numpy(), tuned[key].numpy(), atol=1e-6) == close


def test_init_keeps_the_learned_loss_weights_when_the_terms_match(toy, tmp_path):
    """Eq. 7's uncertainty weights travel with --init; reset to 0 they re-balance the tasks for
    thousands of steps. A checkpoint without them (weights only) starts them at 0."""
    first = tmp_path / "first"
    train(_opts(toy, first, steps=1, val_data=None))
    payload = torch.load(first / "last.pt", weights_only=True)
    learned = {k: torch.tensor(-2.0 + 0.5 * i) for i, k in enumerate(payload["loss"])}
    payload["loss"] = learned
    torch.save(payload, first / "learned.pt")
    same = tmp_path / "same"
    train(_opts(toy, same, steps=1, lr=1e-9, val_data=None, init=str(first / "learned.pt")))
    got = torch.load(same / "last.pt", weights_only=True)["loss"]
    assert {k: round(float(v), 4) for k, v in got.items()} == {k: round(float(v), 4) for k, v in learned.items()}
    shipped = {k: v for k, v in payload.items() if k != "loss"}  # e.g. a shipped model.pt: weights only
    torch.save(shipped, first / "shipped.pt")
    fresh = tmp_path / "fresh"
    train(_opts(toy, fresh, steps=1, lr=1e-9, val_data=None, init=str(first / "shipped.pt")))
    got = torch.load(fresh / "last.pt", weights_only=True)["loss"]
    assert set(got) == set(learned) and all(abs(float(v)) < 1e-6 for v in got.values())


@pytest.mark.parametrize("args, message", [
    (["--autocast", "fp16", "--device", "cpu"], "--autocast fp16 needs a CUDA device"),
    (["--autocast", "half"], "--autocast must be one of auto, fp32, bf16, fp16"),
    (["--pos-weight", "2,x"], "--pos-weight must be numbers"),
    (["--pos-weight", "1,2"], "give one positive weight or 4"),
    (["--pos-weight", "0"], "give one positive weight or 4"),
    (["--dice-weight", "1,y"], "--dice-weight must be numbers"),
    (["--dice-weight", "0,-1,0,0"], "give one non-negative weight or 4"),
    (["--init", "nope.pt"], "nope.pt: checkpoint not found"),
])
def test_bad_training_flags_are_one_line_errors(toy, tmp_path, run_cli, args, message):
    code, _, err = run_cli(["train", "--data", str(toy[0]), "--out", str(tmp_path / "r"), "--steps", "1",
                            "--no-progress", *args])
    assert code != 0 and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_auto_precision_is_bf16_exactly_where_the_cpu_has_native_bfloat16():
    from gaussianbev.nn.precision import check_autocast

    cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    native = any(f in cpuinfo.split() for f in ("avx512_bf16", "amx_bf16"))
    assert check_autocast("auto", "cpu") == ("bf16" if native else "fp32")
    assert check_autocast("fp32", "cpu") == "fp32"


def test_bf16_cli_run_trains_and_records_its_precision(toy, tmp_path, run_cli):
    import json

    out = tmp_path / "bf16"
    over = []
    code, _, err = run_cli(["train", "--data", str(toy[0]), "--out", str(out), "--steps", "2", "--batch-size", "2",
                            "--threads", "1", "--no-progress", "--autocast", "bf16", "--input-size", "48x96",
                            "--bev-range", "8", *over])
    assert code == 0, err
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["autocast"] == "bf16"
    logs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["total"]) for r in logs if "total" in r)


def test_the_old_flag_name_still_works_with_one_deprecation_line(toy, tmp_path, run_cli):
    """Training's autocast mode was --precision, the word the runtime uses for float32 / int8 models."""
    import json

    out = tmp_path / "old"
    code, _, err = run_cli(["train", "--data", str(toy[0]), "--out", str(out), "--steps", "1", "--batch-size", "2",
                            "--threads", "1", "--no-progress", "--precision", "fp32", "--input-size", "48x96",
                            "--bev-range", "8"])
    assert code == 0, err
    assert [line for line in err.splitlines() if "deprecated" in line] == [
        "deprecated: --precision is now --autocast (the old spelling goes in a later release)"]
    assert json.loads((out / "config.json").read_text())["train"]["autocast"] == "fp32"


def test_options_saved_under_the_old_name_read_as_autocast():
    from gaussianbev.training.recipe import TrainOptions, resumed_options

    old = {"data": "d", "out": "o", "precision": "bf16", "steps": 3}
    assert TrainOptions.from_dict(old).autocast == "bf16"
    assert resumed_options(TrainOptions(data="d", out="o"), old).autocast == "bf16"
    # a checkpoint from before the mode was saved at all trained in float32
    assert resumed_options(TrainOptions(data="d", out="o"), {"steps": 3}).autocast == "fp32"
