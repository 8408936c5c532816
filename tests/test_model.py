"""The composed GaussianBeV model: output contract, per-sample rasterization, ablations, BeV head."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from gaussianbev.config import get_preset
from gaussianbev.nn.bev_head import BevEncode, BevHead, zero_started
from gaussianbev.nn.model import GaussianBeV, build_model
from gaussianbev.nn.rasterizer import rasterize_bev
from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry import transforms as geo
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.training.checkpoint import CheckpointError, load_checkpoint, load_weights, save_checkpoint

GRID = BevGrid(-8.0, 8.0, -8.0, 8.0, 0.5)  # 32 x 32
H, W = 32, 64


def small_cfg(**kw):
    return get_preset("tiny").with_(bev=GRID, input_h=H, input_w=W, **kw)


def rig(b: int, n: int, pitch: float = 0.3) -> tuple[torch.Tensor, torch.Tensor]:
    """n cameras in a ring 1.5 m up, looking out and `pitch` rad down; K for the W x H input."""
    f = 0.6 * W
    k = torch.tensor([[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]]).expand(b, n, 3, 3).contiguous()
    t = torch.stack([
        torch.tensor(geo.pose_matrix([1.0, 0.0, 1.5],
                                     geo.matrix_to_quat(geo.camera_rotation(2 * math.pi * i / n, pitch))),
                     dtype=torch.float32)
        for i in range(n)
    ]).expand(b, n, 4, 4).contiguous()
    return k, t


def test_output_contract_and_per_sample_rasterization():
    torch.manual_seed(0)
    cfg = small_cfg()
    model = build_model(cfg).eval()
    b, n = 2, 3
    k, t = rig(b, n)
    t[1, :, 0, 3] += 2.0  # second sample: rig moved 2 m forward, so the samples differ
    x = torch.randn(b, n, 3, H, W)
    with torch.no_grad():
        out = model(x, k, t)
    hb, wb = GRID.shape
    expect = {"seg": (b, 4, hb, wb), "center": (b, 1, hb, wb), "offset": (b, 2, hb, wb),
              "early_seg": (b, 4, hb, wb), "early_center": (b, 1, hb, wb), "early_offset": (b, 2, hb, wb),
              "depth": (b, n, H // 8, W // 8), "bev": (b, cfg.embed_dim, hb, wb)}
    assert {key: tuple(v.shape) for key, v in out.items()} == expect
    assert all(torch.isfinite(v).all() for v in out.values())
    assert out["bev"].abs().sum() > 0
    with torch.no_grad():
        # sample 1 alone gives the same result as within the batch: gaussians are split per sample
        alone = model(x[1:], k[1:], t[1:])
        for key in expect:
            torch.testing.assert_close(alone[key][0], out[key][1], atol=1e-4, rtol=1e-4)
        # and the BeV map is the rasterizer's output for that sample's gaussians only
        g, depth = model.generator(x[1], k[1], t[1])
        torch.testing.assert_close(out["bev"][1], rasterize_bev(*g, GRID), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(out["depth"][1], depth)
        for got, key in zip(model.bev_head(out["bev"]), ("seg", "center", "offset")):
            torch.testing.assert_close(got, out[key])


def test_training_step_is_end_to_end_differentiable():
    torch.manual_seed(0)
    model = build_model(small_cfg()).train()
    k, t = rig(1, 2)
    out = model(torch.randn(1, 2, 3, H, W), k, t)
    loss = sum(v.square().mean() for v in out.values())
    loss.backward()
    for prefix in ("generator.backbone", "generator.disparity_head", "generator.scale_head",
                   "generator.rotation_head", "generator.embedding_head", "bev_head.encoder", "early_heads"):
        grads = [p.grad for name, p in model.named_parameters() if name.startswith(prefix)]
        assert grads and all(g is not None for g in grads), prefix
        assert sum(g.abs().sum().item() for g in grads) > 0, prefix


def test_table4_ablation_switches():
    base = small_cfg()
    no_bev_backbone = GaussianBeV(base.with_(bev_backbone=False))
    assert no_bev_backbone.bev_head.encoder is None
    assert no_bev_backbone.bev_head.heads.segmentation[0].in_channels == base.embed_dim
    no_early = GaussianBeV(base.with_(early_supervision=False)).eval()
    assert no_early.early_heads is None
    k, t = rig(1, 2)
    with torch.no_grad():
        out = no_early(torch.randn(1, 2, 3, H, W), k, t)
        assert not any(key.startswith("early_") for key in out)
        out = no_bev_backbone.eval()(torch.randn(1, 2, 3, H, W), k, t)
    assert out["seg"].shape == (1, 4, *GRID.shape)
    names = {n for n, _ in GaussianBeV(base.with_(rotation_head=False, offset_head=False)).named_parameters()}
    assert not any(".rotation_head." in n or ".offset_head." in n for n in names)


@pytest.mark.parametrize("hw", [(100, 100), (200, 200), (25, 31)])
def test_bev_encode_keeps_any_size(hw):
    enc = BevEncode(8, w=8).eval()
    with torch.no_grad():
        y = enc(torch.randn(1, 8, *hw))
    assert y.shape == (1, 16, *hw)


def test_lss_widths_and_paper_preset():
    cfg = get_preset("paper")
    head = BevHead(cfg)
    enc = head.encoder
    assert (enc.conv1.kernel_size, enc.conv1.stride, enc.conv1.out_channels) == ((7, 7), (2, 2), 64)
    assert [enc.layer1[0].conv1.out_channels, enc.layer2[0].conv1.out_channels,
            enc.layer3[0].conv1.out_channels] == [64, 128, 256]
    assert enc.up1[0].in_channels == 64 + 256 and enc.up1[3].out_channels == 256 and enc.out_channels == 128
    with torch.device("meta"):
        model = GaussianBeV(cfg)
    assert model.generator.backbone.variant == "efficientnet_b4"
    # the paper setting: 224x480 input -> 28x60 features with C_F = 128 channels, one image
    gen = model.generator.to_empty(device="cpu")
    for mod in gen.modules():
        if hasattr(mod, "reset_parameters"):
            mod.reset_parameters()
    gen.eval()
    with torch.no_grad():
        feats = gen.image_features(torch.randn(1, 3, cfg.input_h, cfg.input_w))
    assert feats.shape == (1, 128, 28, 60)


def test_checkpoint_round_trip_and_backbone_weights(tmp_path):
    torch.manual_seed(0)
    cfg = small_cfg(early_supervision=False)
    model = build_model(cfg).eval()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model.state_dict(), cfg, step=3)
    cfg2, state, rest = load_checkpoint(path)
    assert cfg2 == cfg and rest["step"] == 3
    clone = build_model(cfg2).eval()
    clone.load_state_dict(state, strict=True)
    k, t = rig(1, 2)
    x = torch.randn(1, 2, 3, H, W)
    with torch.no_grad():
        torch.testing.assert_close(clone(x, k, t)["seg"], model(x, k, t)["seg"])

    from gaussianbev.nn.backbones import build_backbone

    weights = tmp_path / "resnet18.pth"
    torch.save(build_backbone("resnet18", full=True).state_dict(), weights)
    loaded = build_model(cfg.with_(backbone="resnet18"), backbone_weights=weights)
    ref = torch.load(weights, weights_only=True)
    assert torch.equal(loaded.generator.backbone.layer3[1].conv2.weight, ref["layer3.1.conv2.weight"])
    with pytest.raises(UserError, match="nope.pth: backbone weights file not found"):
        build_model(cfg, backbone_weights=tmp_path / "nope.pth")


def test_fine_skip_fine_tunes_from_a_checkpoint_without_it():
    torch.manual_seed(0)
    plain = build_model(small_cfg()).eval()
    cfg = small_cfg(bev_fine_skip=True)
    model = build_model(cfg)
    assert zero_started(model) == ("bev_head.encoder.fine.",) and zero_started(plain) == ()
    load_weights(model, plain.state_dict(), "plain.pt", zero_started(model))
    model.eval()
    k, t = rig(1, 2)
    x = torch.randn(1, 2, 3, H, W)
    with torch.no_grad():  # the zero-initialised 1x1 makes it LSS's encoder until it trains
        torch.testing.assert_close(model(x, k, t)["seg"], plain(x, k, t)["seg"])
    model.train()
    model(x, k, t)["seg"].square().mean().backward()
    assert model.bev_head.encoder.fine[-1].weight.grad.abs().sum() > 0
    partial = {k: v for k, v in plain.state_dict().items() if not k.startswith("bev_head.encoder.layer1.")}
    with pytest.raises(CheckpointError, match="plain.pt: weights do not fit"):
        load_weights(model, partial, "plain.pt", zero_started(model))
    with pytest.raises(CheckpointError, match="plain.pt: weights do not fit"):
        load_weights(model, plain.state_dict(), "plain.pt")  # only when the caller says the module is new


@pytest.mark.parametrize("fine_skip", [False, True])
def test_bev_head_exports_to_onnx_with_runtime_parity(tmp_path, fine_skip):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    cfg = small_cfg(bev_fine_skip=fine_skip)
    head = BevHead(cfg).eval()
    if fine_skip:  # trained-looking, not the zero start
        torch.nn.init.normal_(head.encoder.fine[-1].weight, std=0.1)
    x = torch.randn(1, cfg.embed_dim, *GRID.shape)
    path = tmp_path / "head.onnx"
    torch.onnx.export(head, (x,), str(path), dynamo=True, verbose=False)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x2 = torch.randn(1, cfg.embed_dim, *GRID.shape)
    outs = sess.run(None, {sess.get_inputs()[0].name: x2.numpy()})
    with torch.no_grad():
        ref = head(x2)
    assert [o.shape for o in outs] == [tuple(r.shape) for r in ref]
    for o, r in zip(outs, ref):
        torch.testing.assert_close(torch.from_numpy(o), r, atol=1e-4, rtol=1e-4)
