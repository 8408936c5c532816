"""IoU of an exported model over scene dirs through the torch-free runtime.

Same protocol as `gaussianbev.training.evaluate` (threshold on probabilities, intersection and union summed
over the split, low-visibility object pixels ignored), with the ground truth handled by the same
`gt_utils.crop_gt` / `gt_utils.valid_mask`, so the torch and runtime figures are comparable to the
last pixel. `Evaluator` scores the frames of a `Pipeline.stream(..., with_gt=True)`; `gbev eval` and
`gbev demo` both drain one.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from ..engine.pipeline import Pipeline
from ..engine.result import FrameResult
from ..errors import UserError
from ..geometry.bev_grid import BevGrid
from ..scene.frames import FrameSource, SceneFrames
from ..scene.gt_utils import crop_gt, valid_mask
from .metrics import IoUAccumulator


def frames_with_gt(data: str | os.PathLike) -> SceneFrames:
    """Every frame that has ground truth, over one scene dir or a folder of them, in sorted order."""
    src = SceneFrames(data, require_gt=True, strict=True, qualified=True)
    if not len(src):
        raise UserError(f"{data}: no frames with ground truth (gt/<frame>.npz)")
    return src


class Evaluator:
    """Accumulates IoU counts of streamed frames against their ground truth on the model grid."""

    def __init__(self, source: FrameSource, grid: BevGrid, min_visibility: int = 0, threshold: float = 0.5):
        self.source, self.grid, self.min_visibility = source, grid, int(min_visibility)
        self.acc = IoUAccumulator(threshold=threshold)

    def add(self, fr: FrameResult) -> dict[str, np.ndarray]:
        """Count one frame (from a `with_gt` stream); returns its ground truth cropped to the grid.
        A frame that failed is a UserError: IoU over a silently smaller split would mislead."""
        if not fr.ok:
            raise UserError(f"frame {fr.frame_id}: {fr.error}")
        where = self.source.gt_where(fr.index)
        gt = crop_gt(fr.gt, self.grid, where)
        self.acc.update(fr.result.probs, gt["masks"], valid_mask(gt, self.min_visibility, where))
        return gt


def evaluate_pipeline(
    pipeline: Pipeline,
    data: str | os.PathLike | FrameSource,
    min_visibility: int = 0,
    threshold: float = 0.5,
    progress: Callable[[int], None] | None = None,
    workers: int = 2,
) -> dict:
    """`IoUAccumulator.result()` of the pipeline over `data`, plus frames/s of the whole loop."""
    source = data if isinstance(data, FrameSource) else frames_with_gt(data)
    ev = Evaluator(source, pipeline.grid, min_visibility, threshold)
    t0 = time.perf_counter()
    for fr in pipeline.stream(source, with_gt=True, workers=workers):
        ev.add(fr)
        if progress is not None:
            progress(1)
    res = ev.acc.result()
    elapsed = time.perf_counter() - t0
    res.update({"data": str(data), "min_visibility": int(min_visibility), "seconds": elapsed,
                "frames_per_second": len(source) / elapsed if elapsed > 0 else float("nan")})
    return res
