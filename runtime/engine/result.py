"""What the pipeline hands back: per-stage timings, one frame's BeV result, a streamed frame's outcome.

Results render and save themselves (as ultralytics' `engine/results.py` does), so `gbev infer`,
`gbev demo` and a user's own program draw and write them the same way: one renderer
(`visualize.render_frame`), one scale rule, atomic writes.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import WriteError
from ..fileio import atomic_write_bytes, encode_image, npz_bytes
from ..geometry.bev_grid import CLASSES, BevGrid
from .provenance import RunRecord, png_with_record, record_array

STAGES = ("decode", "preprocess", "generator", "splat", "head", "graph", "postprocess")
# the stages model.onnx runs in one ONNX Runtime call (splat "graph"): each 0 there, `graph` 0 elsewhere
THREE_PIECE = ("generator", "splat", "head")


class Timings(dict):
    """Seconds per stage (STAGES order); `with t.stage(name):` adds the block's wall time."""

    def __init__(self, **seconds: float):
        super().__init__({s: 0.0 for s in STAGES})
        self.update(seconds)

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[name] = self.get(name, 0.0) + time.perf_counter() - t0

    @property
    def total(self) -> float:
        return float(sum(self.values()))

    @property
    def compute(self) -> float:
        """Everything but decoding (what the model costs once the images are in memory)."""
        return self.total - self.get("decode", 0.0)


def _write(path: str | os.PathLike, blob: bytes) -> Path:
    path = Path(path)
    try:
        atomic_write_bytes(path, blob)
    except OSError as e:
        raise WriteError.of(path, e) from None
    return path


@dataclass
class BevResult:
    """One rig frame's BeV prediction on `grid` (row 0 = forward edge, column 0 = left edge)."""

    probs: np.ndarray  # (4, H_B, W_B) float32, sigmoid of the segmentation logits, CLASSES order
    masks: np.ndarray  # (4, H_B, W_B) bool, probs >= threshold
    center: np.ndarray  # (H_B, W_B) float32 centerness probability
    offset: np.ndarray  # (2, H_B, W_B) float32 (row, column) offset to the instance centre, in cells
    grid: BevGrid
    num_gaussians: int
    dropped: int  # gaussians the splatter refused (non-finite parameters or degenerate covariance)
    splat_stats: dict = field(default_factory=dict)  # SplatStats.to_dict(): culled, pairs composited, ...
    threshold: float = 0.5
    timings: Timings = field(default_factory=Timings)
    classes: tuple[str, ...] = CLASSES
    cameras: tuple[str, ...] = ()  # camera names of the rig, in image order (labels of the mosaic)
    model: str = ""  # which model made it and at what precision (Pipeline.model_label), for the picture

    def render(self, images: list[np.ndarray] | None = None, gt: dict | np.ndarray | None = None,
               title: str = "") -> np.ndarray:
        """BGR picture: the predicted BeV ("prediction"); + ground truth ("truth": a gt dict on this grid, or its
        (4, H, W) masks) when given; + the camera mosaic when the frame's images are given; a caption with
        `title` (e.g. the frame id) and the model and its precision."""
        from .visualize import render_frame

        gt_masks = gt.get("masks") if isinstance(gt, dict) else gt
        return render_frame(self.probs, self.grid, self.threshold, images, list(self.cameras) or None, gt_masks, title,
                            self.model)

    def npz_arrays(self, record: RunRecord | None = None) -> dict[str, np.ndarray]:
        arrays = {"probs": self.probs, "masks": self.masks.astype(np.uint8), "center": self.center,
                  "offset": self.offset, "grid": self.grid.as_array()}
        if record is not None:
            arrays["run"] = record_array(record)
        return arrays

    def png_bytes(self, images=None, gt=None, title: str = "", record: RunRecord | None = None) -> bytes:
        png = encode_image("frame.png", self.render(images, gt, title))
        return png if record is None else png_with_record(png, record)

    def save_png(self, path: str | os.PathLike, images=None, gt=None, title: str = "",
                 record: RunRecord | None = None) -> Path:
        """Write `render(...)` as a PNG atomically (never a half-written file); UserError naming the path.
        `record` (what made it, `provenance.RunRecord`) goes into a tEXt chunk."""
        return _write(path, self.png_bytes(images, gt, title, record))

    def save_npz(self, path: str | os.PathLike, record: RunRecord | None = None) -> Path:
        """probs, masks (uint8), center, offset and grid (and `run`, the record) as a deterministic .npz, atomically."""
        return _write(path, npz_bytes(self.npz_arrays(record)))


@dataclass
class FrameResult:
    """One frame of `Pipeline.stream`: its result, or the one-line reason it failed (never raised)."""

    index: int  # position in the frame source
    frame_id: str
    result: BevResult | None = None
    error: str | None = None
    timings: Timings = field(default_factory=Timings)
    images: list[np.ndarray] | None = None  # the decoded images (to render the cameras), when kept
    gt: dict | None = None  # raw ground truth of the frame, when the stream was asked for it
    source: dict | None = None  # what it was made from (`frames.frame_input`), when the frame source knows

    @property
    def ok(self) -> bool:
        return self.error is None
