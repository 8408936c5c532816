"""BeV results as a ROS 2 bag (MCAP) for Foxglove: `gbev infer ... --out results.mcap` (docs/robotics.md).

Per frame, at the input's timestamp (log time = publish time = header stamp; frames of a scene dir, which
has no clock, at 10 Hz from `scene.bag_write.DEFAULT_START_NS`):
- `/gbev/bev_grid` (foxglove_msgs/msg/Grid, frame `gbev_grid`): per cell the four class probabilities
  (float32 fields `vehicle`, `pedestrian`, `drivable_area`, `lane_boundary`) and the PNGs' class
  colours (uint8 `red`, `green`, `blue`, `alpha`: Foxglove's "RGBA (separate fields)" colour mode);
- `/gbev/bev_image/compressed` (sensor_msgs/msg/CompressedImage, png): the picture `gbev infer` writes as PNG;
and once, at the first frame, `/tf_static` (tf2_msgs/msg/TFMessage): the ego frame (`base_link`, or the
input bag's `--ego-frame`) -> `gbev_grid`, the grid's corner. The grid's rows run forward (x) and its
columns to the right (-y), so `gbev_grid` sits at (x_min, y_max) turned -90 deg about z; opened with
the input bag, Foxglove places the grid under the car through the bag's own TF tree. A metadata record
`gaussianbev-run` holds the run record (model sha256s, threshold, splat, precision, runtime).

Written whole (temp file beside the target, renamed when the run ends); an interrupted or failed run
leaves no results file. May import: `scene` (its `ros2` module), `engine` results, the base modules.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..engine.result import FrameResult
from ..engine.visualize import BACKGROUND, CLASS_COLORS, DRAW_ORDER
from ..errors import WriteError
from ..geometry.bev_grid import CLASSES, BevGrid
from ..scene import ros2

GRID_TOPIC = "/gbev/bev_grid"
IMAGE_TOPIC = "/gbev/bev_image/compressed"
GRID_FRAME = "gbev_grid"
FLOAT32, UINT8 = 7, 1  # foxglove_msgs/PackedElementField types
CELL_BYTES = 4 * len(CLASSES) + 4
# grid axes in the ego frame: grid x = ego -y (columns go right), grid y = ego +x (rows go forward)
GRID_ROTATION_XYZW = (0.0, 0.0, -np.sqrt(0.5), np.sqrt(0.5))  # -90 deg about z


def grid_fields() -> list[dict]:
    fields = [{"name": c, "offset": 4 * k, "type": FLOAT32} for k, c in enumerate(CLASSES)]
    return fields + [{"name": n, "offset": 4 * len(CLASSES) + k, "type": UINT8}
                     for k, n in enumerate(("red", "green", "blue", "alpha"))]


def class_rgba(probs: np.ndarray, threshold: float) -> np.ndarray:
    """(H, W, 4) uint8 RGBA of a probability stack in the PNGs' colours (thresholded, DRAW_ORDER on top of
    each other; background dark and transparent)."""
    h, w = probs.shape[1:]
    rgba = np.zeros((h, w, 4), np.uint8)
    rgba[..., :3] = BACKGROUND[::-1]
    for name in DRAW_ORDER:
        on = probs[CLASSES.index(name)] >= threshold
        rgba[on, :3] = CLASS_COLORS[name][::-1]  # BGR -> RGB
        rgba[on, 3] = 255
    return rgba


def grid_cells(probs: np.ndarray, threshold: float) -> bytes:
    """The Grid's data: rows from the back edge (x_min) forward, columns from the left edge (y_max)
    rightwards, each cell the four float32 probabilities then RGBA."""
    h, w = probs.shape[1:]
    cells = np.zeros((h, w, CELL_BYTES), np.uint8)
    cells[..., :16] = np.ascontiguousarray(probs.transpose(1, 2, 0).astype("<f4")).view(np.uint8)
    cells[..., 16:] = class_rgba(probs, threshold)
    return cells[::-1].tobytes()  # our row 0 is the forward edge: flip so grid row 0 is the back edge


def grid_transform(grid: BevGrid, ego_frame: str, stamp: int) -> dict:
    """ego_frame -> gbev_grid: the grid's corner at (x_min, y_max), axes turned -90 deg about z."""
    x, y, z, w = GRID_ROTATION_XYZW
    return {"header": _header(stamp, ego_frame), "child_frame_id": GRID_FRAME,
            "transform": {"translation": {"x": float(grid.x_min), "y": float(grid.y_max), "z": 0.0},
                          "rotation": {"x": x, "y": y, "z": z, "w": w}}}


def _header(stamp: int, frame: str) -> dict:
    sec, nsec = ros2.stamp_parts(stamp)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame}


def frame_stamps(source, default_start: int, period: int = 100_000_000):
    """stamp(i) of a frame source: its own (`stamp_ns`, a bag's) or `default_start + i * period`."""
    fn = getattr(source, "stamp_ns", None)
    return fn if callable(fn) else (lambda i: default_start + i * period)


class McapResults:
    """The results writer for one run: `open()`, `write(fr, png)` per frame (in order, on the writer
    thread), `finish()` (renames the file into place) or `abort()` (removes it)."""

    needs_picture = True

    def __init__(self, path: str | os.PathLike, stamp_of, ego_frame: str = "base_link", run_json: str = ""):
        ros2.require_ros()
        self.path = Path(path)
        self.stamp_of, self.ego_frame, self.run_json = stamp_of, ego_frame, run_json
        self._ctx = self._file = self._writer = None
        self._tf_written = False

    def open(self) -> None:
        from mcap_ros2.writer import Writer

        self._ctx = ros2.atomic_file(self.path)
        self._file = self._ctx.__enter__()
        try:
            self._writer = Writer(self._file)
            self._schemas = {n: self._writer.register_msgdef(n, ros2.MSGDEFS[n])
                             for n in (ros2.GRID, ros2.COMPRESSED_IMAGE, ros2.TF_MESSAGE)}
            if self.run_json:
                self._writer.add_metadata("gaussianbev-run", {"record": self.run_json})
        except OSError as e:
            self.abort()
            raise WriteError.of(self.path, e) from None

    def write(self, fr: FrameResult, png: bytes | None) -> None:
        r = fr.result
        stamp = int(self.stamp_of(fr.index))
        g = r.grid
        try:
            if not self._tf_written:
                self._writer.write_message("/tf_static", self._schemas[ros2.TF_MESSAGE],
                                           {"transforms": [grid_transform(g, self.ego_frame, stamp)]},
                                           log_time=stamp, publish_time=stamp)
                self._tf_written = True
            sec, nsec = ros2.stamp_parts(stamp)
            grid_msg = {"timestamp": {"sec": sec, "nanosec": nsec}, "frame_id": GRID_FRAME,
                        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                        "column_count": g.width, "cell_size": {"x": float(g.resolution), "y": float(g.resolution)},
                        "row_stride": g.width * CELL_BYTES, "cell_stride": CELL_BYTES, "fields": grid_fields(),
                        "data": grid_cells(r.probs, r.threshold)}
            self._writer.write_message(GRID_TOPIC, self._schemas[ros2.GRID], grid_msg, log_time=stamp,
                                       publish_time=stamp, sequence=fr.index)
            if png is not None:
                self._writer.write_message(IMAGE_TOPIC, self._schemas[ros2.COMPRESSED_IMAGE],
                                           {"header": _header(stamp, GRID_FRAME), "format": "png", "data": png},
                                           log_time=stamp, publish_time=stamp, sequence=fr.index)
        except OSError as e:
            raise WriteError.of(self.path, e) from None

    def finish(self) -> None:
        if self._ctx is None:
            return
        ctx, self._ctx = self._ctx, None
        try:
            self._writer.finish()
        except OSError as e:
            ctx.__exit__(type(e), e, e.__traceback__)
            raise WriteError.of(self.path, e) from None
        ctx.__exit__(None, None, None)

    def abort(self) -> None:
        ctx, self._ctx = self._ctx, None
        if ctx is not None:
            err = RuntimeError("aborted")
            try:
                ctx.__exit__(RuntimeError, err, None)
            except RuntimeError:
                pass
