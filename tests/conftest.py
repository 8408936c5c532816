"""Shared test fixtures.

- `run_cli`: `gbev ARGS` in-process through its console entry point, as a user's shell would.
- `exported`: one small randomly initialised model, saved as a checkpoint and exported once per test
  process (session scope: once per xdist worker), so the ~15 s export runs once, not per file.
  Batch-norm running statistics are randomised so the exported graphs' folded BN is really exercised
  (fresh BN layers are the identity in eval mode).
- `tiny_config`, `random_model`, `rig`, `smooth_images`, `write_scene`: the pieces that model and its
  test scenes are built from, as factories (call them with arguments).
- `run_blocked`: a child Python in which `import torch` (or onnx / onnxscript / torchvision) raises.
- `bag_scene`: a 3-frame JPEG scene dir and its ROS 2 bag (`gbev scene-to-bag`'s writer), once per
  test process; bags with faults or many frames are made from the same writer's `rig_messages`.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:
    from gaussianbev.runtime.scene.scene_format import Calib

SEED = 0
CAMERA_WH = (96, 54)  # source images: cover-resized to 64x36 then cropped to 64x32 by prepare_frame

# Installed first in the child: any `import torch` (or onnx / onnxscript, export-only tools) raises.
BLOCK = textwrap.dedent(
    """
    import sys, importlib.abc

    class _Block(importlib.abc.MetaPathFinder):
        BLOCKED = ("torch", "onnx", "onnxscript", "torchvision")

        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.BLOCKED:
                raise ImportError(f"No module named {name!r} (blocked by test_torch_free)", name=name)
            return None

    sys.meta_path.insert(0, _Block())
    """
)


@dataclass(frozen=True)
class Exported:
    root: Path
    ckpt: Path
    model_dir: Path


def _tiny_config():
    from gaussianbev.config import get_preset
    from gaussianbev.runtime.geometry.bev_grid import BevGrid

    return get_preset("tiny").with_(
        input_h=32, input_w=64, neck_channels=16, neck_hidden=16, embed_dim=8, head_hidden=8, bev_width=8,
        bev=BevGrid(-10.0, 10.0, -10.0, 10.0, 1.0),
    )


def _random_model(cfg):
    import torch

    from gaussianbev.nn.model import build_model

    torch.manual_seed(SEED)
    model = build_model(cfg)
    g = torch.Generator().manual_seed(SEED + 1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(torch.empty(m.running_var.shape).uniform_(0.5, 1.5, generator=g))
    return model.eval()


def _rig(width: int = CAMERA_WH[0], height: int = CAMERA_WH[1], n: int = 6):
    from gaussianbev.data.synth.rig import RIG, make_rig

    return make_rig(width, height, RIG[:n])


def _smooth_images(n: int, seed: int, wh=CAMERA_WH) -> list[np.ndarray]:
    """BGR uint8 images with structure at several scales (a CNN sees edges, not just noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        coarse = rng.uniform(0, 255, size=(6, 10, 3)).astype(np.float32)
        img = cv2.resize(coarse, wh, interpolation=cv2.INTER_CUBIC) + rng.normal(0, 12, size=(wh[1], wh[0], 3))
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def _write_scene(root: Path, n_frames: int, n_cams: int = 6, ext: str = ".png") -> Calib:
    """A scene dir of `n_frames` frames (frame ids 000000, ...) on the synthetic rig."""
    from gaussianbev.runtime.scene.scene_format import Calib, write_calib, write_frame

    calib = Calib(cameras=_rig(n=n_cams))
    write_calib(root / "calib.json", calib)
    for i in range(n_frames):
        write_frame(root, calib, f"{i:06d}", _smooth_images(n_cams, seed=100 + i), ext=ext)
    return calib


def _run_blocked(body: str, *argv: str) -> subprocess.CompletedProcess:
    code = BLOCK + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300, check=False)


@pytest.fixture(scope="session")
def tiny_config():
    """`tiny_config()`: the tiny preset at a 64x32 input with a 20x20 BeV grid of 1 m cells."""
    return _tiny_config


@pytest.fixture(scope="session")
def random_model():
    """`random_model(cfg)`: a seeded model in eval mode with random BN running statistics."""
    return _random_model


@pytest.fixture(scope="session")
def rig():
    """`rig(width=96, height=54, n=6)`: the first `n` cameras of the synthetic rig."""
    return _rig


@pytest.fixture(scope="session")
def smooth_images():
    """`smooth_images(n, seed, wh=(96, 54))`: BGR uint8 images with structure at several scales."""
    return _smooth_images


@pytest.fixture(scope="session")
def write_scene():
    """`write_scene(root, n_frames, n_cams=6, ext=".png")`: a scene dir on the synthetic rig; returns its Calib."""
    return _write_scene


@dataclass(frozen=True)
class BagScene:
    scene: Path
    bag: Path
    frames: int = 3


@pytest.fixture(scope="session")
def bag_scene(tmp_path_factory) -> BagScene:
    """`bag_scene.scene` (3 frames, 6 cameras, JPEG) and `bag_scene.bag`, written by `scene_to_bag`;
    read only."""
    pytest.importorskip("mcap_ros2", reason="ROS 2 bags need the ros extra (mcap, mcap-ros2-support)")
    from gaussianbev.runtime.scene.bag_write import scene_to_bag

    root = tmp_path_factory.mktemp("bag-scene")
    _write_scene(root, BagScene.frames, ext=".jpg")
    bag = tmp_path_factory.mktemp("bag") / "drive.mcap"
    scene_to_bag(root, bag)
    return BagScene(root, bag)


@pytest.fixture(scope="session")
def run_blocked():
    """`run_blocked(body, *argv)`: `python -c BLOCK+body argv...` with torch/onnx imports blocked."""
    return _run_blocked


@pytest.fixture(scope="session")
def exported(tmp_path_factory) -> Exported:
    """The tiny random model saved as `tiny.pt` (step 7) and exported beside it, once per test process."""
    for mod in ("torch", "onnx", "onnxscript"):
        pytest.importorskip(mod, reason="making the test model needs the train extra (torch, onnx, onnxscript)")
    from gaussianbev.export.onnx_export import export_checkpoint
    from gaussianbev.training.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("gbev-export-test-")
    cfg = _tiny_config()
    model = _random_model(cfg)
    ckpt = root / "tiny.pt"
    save_checkpoint(ckpt, model.state_dict(), cfg, step=7)
    report = export_checkpoint(ckpt)
    return Exported(root, ckpt, report.out_dir)


@pytest.fixture
def run_cli(capsys):
    """`run_cli(args)`: `gbev ARGS` through `cli.main.main` (UserError -> exit 2); returns (exit code, stdout,
    stderr)."""

    def run(args: list) -> tuple[int, str, str]:
        from gaussianbev.cli.main import main

        old = sys.argv
        sys.argv = ["gbev", *map(str, args)]
        try:
            main()
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        finally:
            sys.argv = old
        out, err = capsys.readouterr()
        return code, out, err

    return run
