"""Torch-free deployment runtime: scene IO, geometry, splatting and ONNX Runtime inference.

Nothing here imports torch or any other part of gaussianbev; both halves share these formats.
The public way in is `Pipeline.open(...)`, and `BatchRun` / `run_batch` for `gbev infer`'s batch
(docs/api.md); the names below load lazily, so importing a format module (what training does in
every data worker) never pulls in ONNX Runtime.
"""

from __future__ import annotations

import importlib

_PUBLIC = {
    "Pipeline": ".pipeline", "BevResult": ".result", "FrameResult": ".result", "Timings": ".result",
    "FrameSource": ".frames", "SceneFrames": ".frames", "SceneDir": ".scene_format", "Calib": ".scene_format",
    "BevGrid": ".bev_grid", "UserError": ".errors", "ParameterError": ".errors", "CHOICES": ".options",
    "default_model_dir": ".options", "BatchRun": ".batch", "RayOptions": ".batch", "run_batch": ".batch",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
