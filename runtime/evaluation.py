"""IoU of an exported model over scene dirs through the torch-free runtime.

Same protocol as `gaussianbev.evaluate` (threshold on probabilities, intersection and union summed
over the split, low-visibility object pixels ignored), with the ground truth handled by the same
`gt_utils.crop_gt` / `metrics.visibility_ignore_mask`, so the torch and runtime figures are
comparable to the last pixel.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .bev_grid import CLASSES
from .errors import UserError
from .gt_utils import crop_gt
from .metrics import IoUAccumulator, visibility_ignore_mask
from .pipeline import Pipeline
from .scene_format import SceneDir, find_scene_dirs


@dataclass
class FrameRef:
    scene: SceneDir
    frame_id: str

    @property
    def name(self) -> str:
        return f"{self.scene.root.name}/{self.frame_id}"


def frames_with_gt(data: str | os.PathLike) -> list[FrameRef]:
    """Every frame that has ground truth, over one scene dir or a folder of them, in sorted order."""
    refs = [FrameRef(s, f) for s in map(SceneDir, find_scene_dirs(data)) for f in s.frame_ids if s.has_gt(f)]
    if not refs:
        raise UserError(f"{data}: no frames with ground truth (gt/<frame>.npz)")
    return refs


def valid_mask(gt_cropped: dict[str, np.ndarray], min_visibility: int, where: str) -> np.ndarray:
    """(4, H, W) bool: pixels that count (inside the ground truth, not a filtered low-visibility object)."""
    valid = np.broadcast_to(gt_cropped["inside"][None], (len(CLASSES),) + gt_cropped["inside"].shape).copy()
    if min_visibility > 1:
        if "visibility" not in gt_cropped:
            raise UserError(f"{where}: no 'visibility' map, needed for --min-visibility {min_visibility}")
        valid &= ~visibility_ignore_mask(gt_cropped["visibility"], min_visibility)
    return valid


def evaluate_pipeline(
    pipeline: Pipeline,
    data: str | os.PathLike,
    min_visibility: int = 0,
    threshold: float = 0.5,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """`IoUAccumulator.result()` of the pipeline over `data`, plus frames/s of the whole loop."""
    refs = frames_with_gt(data)
    acc = IoUAccumulator(threshold=threshold)
    t0 = time.perf_counter()
    for ref in refs:
        result = pipeline.run_frame(ref.scene, ref.frame_id)
        where = str(ref.scene.gt_path(ref.frame_id))
        gt = crop_gt(ref.scene.load_gt(ref.frame_id), pipeline.grid, where)
        valid = valid_mask(gt, min_visibility, where)
        acc.update(result.probs, gt["masks"], ~valid)
        if progress is not None:
            progress(1)
    res = acc.result()
    elapsed = time.perf_counter() - t0
    res.update({"data": str(data), "min_visibility": int(min_visibility), "seconds": elapsed,
                "frames_per_second": len(refs) / elapsed if elapsed > 0 else float("nan")})
    return res
