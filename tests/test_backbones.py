"""Image backbones: torchvision naming and sizes, strides, neck, strict weight loading."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from gaussianbev.nn.backbones import BACKBONES, build_backbone, load_backbone_weights
from gaussianbev.nn.efficientnet import StochasticDepth
from gaussianbev.nn.neck import SimpleBevNeck
from gaussianbev.runtime.errors import UserError

# torchvision's published parameter counts (the `num_params` of each ImageNet weights entry).
TORCHVISION_PARAMS = {
    "efficientnet_b0": 5_288_548,
    "efficientnet_b1": 7_794_184,
    "efficientnet_b2": 9_109_994,
    "efficientnet_b3": 12_233_232,
    "efficientnet_b4": 19_341_616,
    "resnet18": 11_689_512,
    "resnet34": 21_797_672,
    "resnet50": 25_557_032,
}

# A few keys and shapes written down from torchvision's module tree.
TORCHVISION_KEYS = {
    "efficientnet_b0": {
        "features.0.0.weight": (32, 3, 3, 3),
        "features.0.1.running_var": (32,),
        "features.1.0.block.0.0.weight": (32, 1, 3, 3),  # expand ratio 1: no expand conv, depthwise first
        "features.1.0.block.1.fc1.weight": (8, 32, 1, 1),
        "features.1.0.block.2.0.weight": (16, 32, 1, 1),
        "features.2.0.block.0.0.weight": (96, 16, 1, 1),  # expand
        "features.2.0.block.1.0.weight": (96, 1, 3, 3),  # depthwise
        "features.2.0.block.2.fc2.bias": (96,),
        "features.5.2.block.3.1.weight": (112,),
        "features.8.0.weight": (1280, 320, 1, 1),
        "classifier.1.weight": (1000, 1280),
    },
    "efficientnet_b4": {
        "features.0.0.weight": (48, 3, 3, 3),
        "features.1.1.block.0.0.weight": (24, 1, 3, 3),
        "features.7.1.block.3.0.weight": (448, 2688, 1, 1),
        "features.8.0.weight": (1792, 448, 1, 1),
    },
    "resnet18": {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.num_batches_tracked": (),
        "layer1.0.conv1.weight": (64, 64, 3, 3),
        "layer2.0.downsample.0.weight": (128, 64, 1, 1),
        "layer2.0.downsample.1.running_mean": (128,),
        "layer4.1.bn2.bias": (512,),
        "fc.weight": (1000, 512),
    },
    "resnet50": {
        "layer1.0.conv3.weight": (256, 64, 1, 1),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer2.0.conv2.weight": (128, 128, 3, 3),
        "fc.weight": (1000, 2048),
    },
}


@pytest.mark.parametrize("name", BACKBONES)
def test_full_architecture_matches_torchvision(name):
    with torch.device("meta"):
        net = build_backbone(name, full=True)
    assert sum(p.numel() for p in net.parameters()) == TORCHVISION_PARAMS[name]
    sd = net.state_dict()
    for key, shape in TORCHVISION_KEYS.get(name, {}).items():
        assert tuple(sd[key].shape) == shape, key


@pytest.mark.parametrize("name, c8, c16", [("efficientnet_b0", 40, 112), ("efficientnet_b4", 56, 160),
                                           ("resnet18", 128, 256), ("resnet50", 512, 1024)])
def test_strides_and_channels(name, c8, c16):
    net = build_backbone(name).eval()
    assert (net.channels_s8, net.channels_s16) == (c8, c16)
    with torch.no_grad():
        f8, f16 = net(torch.randn(1, 3, 64, 96))
    assert f8.shape == (1, c8, 8, 12) and f16.shape == (1, c16, 4, 6)
    # the truncated backbone is a strict subset of the torchvision key set
    with torch.device("meta"):
        full = build_backbone(name, full=True).state_dict()
    assert set(net.state_dict()) < set(full)


def test_neck_fuses_to_stride_8():
    neck = SimpleBevNeck(40, 112, 32, 24)
    out = neck(torch.randn(2, 40, 14, 30), torch.randn(2, 112, 7, 15))
    assert out.shape == (2, 24, 14, 30)


def test_stochastic_depth_is_identity_at_eval():
    sd = StochasticDepth(0.5)
    x = torch.randn(400, 3)
    sd.eval()
    assert torch.equal(sd(x), x)
    sd.train()
    torch.manual_seed(0)
    y = sd(x)
    dropped = (y == 0).all(dim=1)
    assert 150 < int(dropped.sum()) < 250  # whole rows dropped, about half
    torch.testing.assert_close(y[~dropped], 2 * x[~dropped])


@pytest.mark.parametrize("name", ["resnet18", "efficientnet_b0"])
def test_load_torchvision_state_dict(tmp_path, name):
    torch.manual_seed(0)
    source = build_backbone(name, full=True)
    for p in source.parameters():  # make the weights distinguishable from a fresh init
        p.data.uniform_(-1, 1)
    path = tmp_path / f"{name}.pth"
    torch.save(source.state_dict(), path)
    net = build_backbone(name)
    load_backbone_weights(net, path)
    src = source.state_dict()
    for k, v in net.state_dict().items():
        assert torch.equal(v, src[k]), k
    # torchvision's older files carry no num_batches_tracked: still accepted
    torch.save({k: v for k, v in src.items() if not k.endswith("num_batches_tracked")}, path)
    load_backbone_weights(build_backbone(name), path)


def test_renamed_key_is_reported(tmp_path):
    sd = build_backbone("resnet18", full=True).state_dict()
    sd["layer1.0.conv_one.weight"] = sd.pop("layer1.0.conv1.weight")
    path = tmp_path / "renamed.pth"
    torch.save(sd, path)
    with pytest.raises(UserError) as e:
        load_backbone_weights(build_backbone("resnet18"), path)
    assert str(e.value) == (
        f"{path}: not torchvision resnet18 weights; missing keys: layer1.0.conv1.weight; "
        "unexpected keys: layer1.0.conv_one.weight"
    )


def test_wrong_architecture_and_bad_files(tmp_path):
    path = tmp_path / "r34.pth"
    torch.save(build_backbone("resnet34", full=True).state_dict(), path)
    with pytest.raises(UserError, match=r"r34\.pth: not torchvision resnet18 weights; unexpected keys: "
                                        r"layer1\.2\.conv1\.weight, .* \(\d+ in all\)"):
        load_backbone_weights(build_backbone("resnet18"), path)

    sd = build_backbone("resnet18", full=True).state_dict()
    sd["fc.weight"] = torch.zeros(10, 512)
    torch.save(sd, path)
    with pytest.raises(UserError, match=r"shape mismatches: fc\.weight \(10, 512\) vs \(1000, 512\)"):
        load_backbone_weights(build_backbone("resnet18"), path)

    with pytest.raises(UserError, match=r"missing\.pth: backbone weights file not found"):
        load_backbone_weights(build_backbone("resnet18"), tmp_path / "missing.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"definitely not a zip")
    with pytest.raises(UserError, match=r"junk\.pth: not a readable torch state dict"):
        load_backbone_weights(build_backbone("resnet18"), junk)
    torch.save({"model": {"a": torch.zeros(1)}}, junk)
    with pytest.raises(UserError, match=r"junk\.pth: not a state dict"):
        load_backbone_weights(build_backbone("resnet18"), junk)


def test_unknown_backbone():
    with pytest.raises(ValueError, match="unknown backbone 'vgg16'"):
        build_backbone("vgg16")
