"""One small randomly initialised model, saved as a checkpoint and exported once per test process.

Shared by test_export / test_pipeline / test_infer_cli / test_torch_free so the ~15 s export runs
once, not per file. Batch-norm running statistics are randomised so the exported graphs' folded BN
is really exercised (fresh BN layers are the identity in eval mode).
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from gaussianbev.runtime.bev_grid import BevGrid
from gaussianbev.runtime.scene_format import Calib, write_calib, write_frame

SEED = 0
CAMERA_WH = (96, 54)  # source images: cover-resized to 64x36 then cropped to 64x32 by prepare_frame


def tiny_config():
    from gaussianbev.config import get_preset

    return get_preset("tiny").with_(
        input_h=32, input_w=64, neck_channels=16, neck_hidden=16, embed_dim=8, head_hidden=8, bev_width=8,
        bev=BevGrid(-10.0, 10.0, -10.0, 10.0, 1.0),
    )


def random_model(cfg):
    import torch

    from gaussianbev.model import build_model

    torch.manual_seed(SEED)
    model = build_model(cfg)
    g = torch.Generator().manual_seed(SEED + 1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(torch.empty(m.running_var.shape).uniform_(0.5, 1.5, generator=g))
    return model.eval()


@dataclass(frozen=True)
class Exported:
    root: Path
    ckpt: Path
    model_dir: Path


@lru_cache(maxsize=1)
def exported() -> Exported:
    from gaussianbev.checkpoint import save_checkpoint
    from gaussianbev.export.onnx_export import export_checkpoint

    root = Path(tempfile.mkdtemp(prefix="gbev-export-test-"))
    atexit.register(shutil.rmtree, root, True)
    cfg = tiny_config()
    model = random_model(cfg)
    ckpt = root / "tiny.pt"
    save_checkpoint(ckpt, model.state_dict(), cfg, step=7)
    report = export_checkpoint(ckpt)
    return Exported(root, ckpt, report.out_dir)


def rig(width: int = CAMERA_WH[0], height: int = CAMERA_WH[1], n: int = 6):
    from gaussianbev.synth.rig import RIG, make_rig

    return make_rig(width, height, RIG[:n])


def smooth_images(n: int, seed: int, wh=CAMERA_WH) -> list[np.ndarray]:
    """BGR uint8 images with structure at several scales (a CNN sees edges, not just noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        coarse = rng.uniform(0, 255, size=(6, 10, 3)).astype(np.float32)
        img = cv2.resize(coarse, wh, interpolation=cv2.INTER_CUBIC) + rng.normal(0, 12, size=(wh[1], wh[0], 3))
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def write_scene(root: Path, n_frames: int, n_cams: int = 6, ext: str = ".png") -> Calib:
    """A scene dir of `n_frames` frames (frame ids 000000, ...) on the synthetic rig."""
    calib = Calib(cameras=rig(n=n_cams))
    write_calib(root / "calib.json", calib)
    for i in range(n_frames):
        write_frame(root, calib, f"{i:06d}", smooth_images(n_cams, seed=100 + i), ext=ext)
    return calib
