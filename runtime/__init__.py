"""Torch-free deployment runtime: scene IO, geometry, splatting and ONNX Runtime inference.

Nothing here imports torch or any other part of gaussianbev; both halves share these formats.
The public way in is `Pipeline.open(...)`, and `BatchRun` / `run_batch` for `gbev infer`'s batch
(docs/api.md); the names below load lazily, so importing a format module (what training does in
every data worker) never pulls in ONNX Runtime.
"""

from __future__ import annotations

import importlib

_PUBLIC = {
    "Pipeline": ".engine.pipeline", "BevResult": ".engine.result", "FrameResult": ".engine.result",
    "Timings": ".engine.result",
    "FrameSource": ".scene.frames", "SceneFrames": ".scene.frames", "SceneDir": ".scene.scene_format",
    "Calib": ".scene.scene_format",
    "BevGrid": ".geometry.bev_grid", "UserError": ".errors", "ParameterError": ".errors", "CHOICES": ".engine.options",
    "default_model_dir": ".engine.options", "BatchRun": ".outputs.batch", "RayOptions": ".outputs.batch",
    "run_batch": ".outputs.batch",
    "InferSettings": ".engine.settings",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
