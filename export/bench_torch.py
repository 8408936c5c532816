"""The torch side of `gbev bench`: random-weight exports of a preset and the torch eager reference.

`export_random_preset` writes a checkpoint of a randomly initialised preset and exports it, so
`gbev bench --preset paper` times the paper-size network without a trained checkpoint (the
checkpoint stays next to the export so `--compare-torch` runs the very same weights).
`TorchEager` is what the speedup is measured against: the same checkpoint in torch eager mode,
`eval()`, `torch.inference_mode()`, the same thread count, computing exactly what the runtime
computes (generator -> torch rasterizer -> BeV head -> sigmoid; the early heads, which only feed
training losses, are skipped). With `bf16=True` the generator and the BeV head run under
`torch.autocast("cpu", dtype=torch.bfloat16)` (oneDNN convolutions on AVX-512-BF16 / AMX where the
CPU has them: the one line a torch user would add); the rasterizer runs in float32 on the gaussians
cast back to float32 (it rejects bfloat16 inputs), and the sigmoid of the float32-cast logits.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gaussianbev.config import get_preset
from gaussianbev.nn.model import build_model
from gaussianbev.nn.rasterizer import rasterize_bev
from gaussianbev.runtime.errors import UserError
from gaussianbev.training.checkpoint import load_model, save_checkpoint

from .onnx_export import export_model

RANDOM_SEED = 0


@dataclass(frozen=True)
class RandomExport:
    ckpt: Path
    model_dir: Path


def export_random_preset(preset: str, root: str | os.PathLike, log=lambda msg: None) -> RandomExport:
    """Checkpoint + model directory of `preset` with seeded random weights, under `root`."""
    try:
        cfg = get_preset(preset)
    except ValueError as e:
        raise UserError(f"--preset: {e}") from None
    root = Path(root)
    torch.manual_seed(RANDOM_SEED)
    model = build_model(cfg).eval()
    ckpt = root / f"{preset}-random.pt"
    save_checkpoint(ckpt, model.state_dict(), cfg, weights="random")
    report = export_model(model, cfg, root / f"{preset}-random_onnx",
                          source={"checkpoint": ckpt.name, "weights": "random"}, log=log)
    return RandomExport(ckpt, report.out_dir)


class TorchEager:
    """A checkpoint as a torch eager model that maps preprocessed arrays to class probabilities."""

    def __init__(self, ckpt: str | os.PathLike, threads: int, bf16: bool = False, model=None):
        if model is None:
            model, cfg, _ = load_model(ckpt)
            if getattr(cfg, "lift", "gaussian") != "gaussian":
                raise UserError(f"{ckpt}: a {cfg.lift}-lift model has no runtime twin to compare; "
                                "gbev bench --ckpt needs a gaussian-lift model")
        else:
            model, cfg = model
        torch.set_num_threads(int(threads))
        self.model = model.eval()
        self.cfg = cfg
        self.bf16 = bool(bf16)
        self.threads = torch.get_num_threads()

    def with_bf16(self) -> TorchEager:
        """The same weights (one model in memory) under bfloat16 autocast."""
        return TorchEager(None, self.threads, bf16=True, model=(self.model, self.cfg))

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16)

    def __call__(self, images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> np.ndarray:
        """images (N,3,H,W) normalised, K (N,3,3), cam2ego (N,4,4) -> probabilities (4, H_B, W_B)."""
        with torch.inference_mode():
            with self._autocast():
                g, _ = self.model.generator(torch.from_numpy(images), torch.from_numpy(k), torch.from_numpy(cam2ego))
            bev = rasterize_bev(*(t.float() for t in g), self.cfg.bev)
            with self._autocast():
                seg, _, _ = self.model.bev_head(bev[None])
            return torch.sigmoid(seg[0].float()).numpy()


def same_config(cfg, manifest_config: dict) -> bool:
    """Whether a checkpoint's ModelConfig is the manifest's, compared as ModelConfigs: keys added to
    ModelConfig after the export (bev_fine_skip, dice_weight, ...) take their defaults on both sides."""
    from gaussianbev.config import ModelConfig

    try:
        return ModelConfig.from_dict(manifest_config) == cfg
    except (ValueError, TypeError, KeyError):
        return False


def torch_contenders(pipe, ckpt: str | os.PathLike | None, bf16: bool) -> tuple:
    """(torch eager, torch bf16 autocast or None) as `runtime.evaluation.bench.Contender`s for `gbev bench
    --compare-torch`: the checkpoint `pipe`'s model dir was exported from (`ckpt`, else the one its
    manifest names), refused when its config differs from the export's."""
    from gaussianbev.runtime.evaluation.bench import Contender, source_checkpoint, torch_bf16_meta, torch_meta

    if ckpt is None:
        ckpt = source_checkpoint(pipe.model_dir, pipe.manifest)
        if ckpt is None:
            raise UserError(f"--compare-torch needs the checkpoint {pipe.model_dir} was exported from: pass --ckpt")
    fn = TorchEager(ckpt, pipe.threads)
    if not same_config(fn.cfg, pipe.manifest.config):
        raise UserError(f"{ckpt}: its model config differs from the one {pipe.model_dir} was exported from")
    eager = Contender(fn, torch_meta(fn.threads, ckpt))
    if not bf16:
        return eager, None
    bf = fn.with_bf16()  # generator and BeV head under bfloat16 autocast; the rasterizer in float32
    onednn = getattr(torch.backends.mkldnn, "is_available", lambda: False)()
    return eager, Contender(bf, torch_bf16_meta(bf.threads, onednn))
