"""Measuring a model: split-wide IoU counts (`metrics`, NumPy only: training shares them), the
runtime's evaluation of a stream against ground truth (`evaluator`) and the speed benchmarks
(`bench`).

May import: `engine`, `scene`, `geometry`, `splat` and the runtime's base modules; not outputs.
`from gaussianbev.runtime.evaluation import Evaluator, frames_with_gt, evaluate_pipeline` works
(docs/api.md); the names load lazily, so training's `evaluation.metrics` never pulls in the engine.
"""

from __future__ import annotations

import importlib

_PUBLIC = {"Evaluator": ".evaluator", "evaluate_pipeline": ".evaluator", "frames_with_gt": ".evaluator",
           "IoUAccumulator": ".metrics"}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
