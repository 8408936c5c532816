"""A Rerun recording of a run: `gbev infer ... --rerun out.rrd` (the `rerun` extra; docs/robotics.md).

Entity paths (timelines `frame`, the position in the run, and `stamp`, the input's time):
- `ego`: the ego frame (x forward, y left, z up: `ViewCoordinates.FLU`, static);
- `ego/cameras/<CAM>`: the camera's pose in the ego frame (`Transform3D`), its pinhole (`Pinhole`, K
  and size, RDF axes) and the frame's image (`EncodedImage`, JPEG), so the 3D view shows each camera's
  frustum with its picture;
- `ego/gaussians`: the lifted gaussians (`Points3D`: centres in the ego frame, radius the geometric mean
  of the three scales (clipped to 3-30 cm), colour the class of the BeV cell each lands on in the PNGs'
  colours (grey where no class is predicted); those with opacity < 0.05 left out); not under
  `--splat graph`, whose one call hides them;
- `bev/map`: the predicted BeV map in the PNGs' colours (`Image`, row 0 forward);
- `timings/<stage>`: each stage's milliseconds (`Scalars`).

Written to a temp file beside the target and renamed when the run ends; an interrupted or failed run
leaves no recording. May import: `engine` (results, pictures), `geometry`, the base modules.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from ..engine.result import FrameResult
from ..engine.visualize import CLASS_COLORS, DRAW_ORDER, colorize_bev
from ..errors import UserError, WriteError, install_hint
from ..fileio import _create_temp
from ..geometry.bev_grid import CLASSES

ENTITIES = ("ego", "ego/cameras/<CAM>", "ego/gaussians", "bev/map", "timings/<stage>")
NO_CLASS_RGB = (150, 150, 150)
RADIUS_RANGE = (0.03, 0.3)  # metres: a far camera's footprints reach metres, which would hide the scene
MIN_OPACITY = 0.05  # gaussians fainter than this add nothing to the BeV map: not drawn


def blueprint(rr, cameras: list[str]):
    """The recording's default layout: the 3D ego view and the BeV map side by side, the cameras and the
    timings underneath."""
    rrb = rr.blueprint
    return rrb.Blueprint(rrb.Vertical(
        rrb.Horizontal(rrb.Spatial3DView(name="ego (gaussians, cameras)", origin="ego"),
                       rrb.Spatial2DView(name="BeV map", origin="bev/map"), column_shares=[3, 2]),
        rrb.Horizontal(rrb.Grid(*[rrb.Spatial2DView(name=c, origin=f"ego/cameras/{c}") for c in cameras]),
                       rrb.TimeSeriesView(name="stage timings (ms)", origin="timings"), column_shares=[3, 2]),
        row_shares=[3, 2]), collapse_panels=True)


def require_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise UserError("--rerun needs the rerun-sdk package: " + install_hint("rerun")) from None
    return rr


class GaussianTap:
    """Keeps the gaussians of the frame a Pipeline last ran (its `gaussians` stage), for the recording.

    The stream runs frames one at a time in the thread that drains it, so right after the stream yields a
    frame, `take()` returns that frame's gaussians (None under splat 'graph')."""

    def __init__(self, pipe):
        self.pipe, self.latest = pipe, None

    @contextmanager
    def attached(self):
        original = self.pipe.gaussians

        def gaussians(*args, **kwargs):
            self.latest = out = original(*args, **kwargs)
            return out

        self.pipe.gaussians = gaussians
        try:
            yield self
        finally:
            del self.pipe.gaussians  # the instance attribute: the method shows again

    def take(self):
        out, self.latest = self.latest, None
        return out


def gaussian_points(g: dict, probs: np.ndarray, grid, threshold: float, min_opacity: float = 0.0):
    """(positions (M, 3), radii (M,), colours (M, 4) RGBA uint8) of a frame's gaussians (see the module),
    those with an opacity below `min_opacity` left out."""
    opacity = np.asarray(g["opacities"], np.float32).reshape(-1)
    keep = opacity >= min_opacity
    pos = np.asarray(g["positions"], np.float32)[keep]
    scales = np.abs(np.asarray(g["scales"], np.float32))[keep]
    radii = np.clip(np.cbrt(np.prod(np.maximum(scales, 1e-6), axis=1)), RADIUS_RANGE[0], RADIUS_RANGE[1])
    colors = np.empty((len(pos), 4), np.uint8)
    colors[:, :3] = NO_CLASS_RGB
    rows = np.floor((grid.x_max - pos[:, 0]) / grid.resolution).astype(np.int64)
    cols = np.floor((grid.y_max - pos[:, 1]) / grid.resolution).astype(np.int64)
    inside = (rows >= 0) & (rows < grid.height) & (cols >= 0) & (cols < grid.width)
    idx = np.flatnonzero(inside)
    for name in DRAW_ORDER:  # later classes draw over earlier ones, as in the PNGs
        on = probs[CLASSES.index(name)][rows[idx], cols[idx]] >= threshold
        colors[idx[on], :3] = CLASS_COLORS[name][::-1]
    colors[:, 3] = np.clip(opacity[keep] * 255, 0, 255).astype(np.uint8)
    return pos, radii, colors


class RerunRecording:
    """The recording writer for one run: `open()`, `write(fr, png)` per frame (in order), `finish()`
    (renames the recording into place) or `abort()` (removes it)."""

    needs_picture = False

    def __init__(self, path: str | os.PathLike, stamp_of, calib_of, jpeg_quality: int = 85):
        self.rr = require_rerun()
        self.path = Path(path)
        if self.path.suffix.lower() != ".rrd":
            raise UserError(f"{self.path}: give a .rrd path for the Rerun recording")
        self.stamp_of, self.calib_of, self.jpeg_quality = stamp_of, calib_of, jpeg_quality
        self.gaussians: dict[int, dict] = {}  # frame index -> its gaussians, handed over by the stream's thread
        self._rec = self._tmp = None
        self._calib = None

    def open(self) -> None:
        rr = self.rr
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, self._tmp = _create_temp(self.path.parent, f".{self.path.name}.", ".tmp")
            os.close(fd)
        except OSError as e:
            raise WriteError.of(self.path, e) from None
        self._rec = rr.RecordingStream("gaussianbev", recording_id=self.path.name)
        self._rec.save(self._tmp, default_blueprint=blueprint(rr, [c.name for c in self.calib_of(0).cameras]))
        self._rec.log("ego", rr.ViewCoordinates.FLU, static=True)

    def write(self, fr: FrameResult, png: bytes | None) -> None:
        rr, rec, r = self.rr, self._rec, fr.result
        rec.set_time("frame", sequence=fr.index)
        rec.set_time("stamp", timestamp=int(self.stamp_of(fr.index)) * 1e-9)
        calib = self.calib_of(fr.index)
        if calib is not self._calib:  # poses and pinholes once per calibration
            self._calib = calib
            for cam in calib.cameras:
                q = np.asarray(cam.rotation, float)
                rec.log(f"ego/cameras/{cam.name}", rr.Transform3D(translation=np.asarray(cam.translation, float),
                                                                  quaternion=rr.Quaternion(xyzw=[*q[1:], q[0]])))
                rec.log(f"ego/cameras/{cam.name}", rr.Pinhole(image_from_camera=np.asarray(cam.K, float),
                                                              resolution=[cam.width, cam.height],
                                                              camera_xyz=rr.ViewCoordinates.RDF))
        for cam, img in zip(calib.cameras, fr.images or []):
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if ok:
                rec.log(f"ego/cameras/{cam.name}", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        g = self.gaussians.pop(fr.index, None)
        if g is not None:
            pos, radii, colors = gaussian_points(g, r.probs, r.grid, r.threshold, MIN_OPACITY)
            colors[:, 3] = 255  # drawn opaque (the viewer darkens translucent points); the fainter ones are left out
            rec.log("ego/gaussians", rr.Points3D(pos, radii=radii, colors=colors))
        bev = colorize_bev(r.probs, r.grid, threshold=r.threshold, scale=1, legend=False, grid_step=0)
        rec.log("bev/map", rr.Image(bev, color_model="BGR"))
        for stage, seconds in fr.timings.items():
            if seconds:  # `graph` is 0 outside splat 'graph', the three pieces 0 inside it
                rec.log(f"timings/{stage}", rr.Scalars(1e3 * seconds))

    def finish(self) -> None:
        rec, self._rec = self._rec, None
        if rec is None:
            return
        try:
            rec.flush()
            rec.disconnect()
            os.replace(self._tmp, self.path)
        except OSError as e:
            self._remove()
            raise WriteError.of(self.path, e) from None

    def abort(self) -> None:
        rec, self._rec = self._rec, None
        if rec is not None:
            try:
                rec.disconnect()
            except Exception:  # noqa: BLE001 - closing a sink that failed: nothing more to say
                pass
        self._remove()

    def _remove(self) -> None:
        if self._tmp is not None:
            try:
                os.unlink(self._tmp)
            except OSError:
                pass
            self._tmp = None
