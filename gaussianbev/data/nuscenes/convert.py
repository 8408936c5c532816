"""nuScenes samples -> scene dirs (`gbev nuscenes-to-scene-dir`), so `gbev infer` / `train` / `eval` run on them.

One scene dir per nuScenes scene: calibration is constant within a scene and differs between
scenes, and a scene dir has one calib.json. Frame ids are the keyframe's position in its scene
(000000, 000001, ...); calib.json's meta maps them back to sample tokens. Images are copied byte for
byte at full size, re-encoded when the source scales them. Each scene is written to a hidden
temporary dir and renamed into place (runtime.staging), so an interrupted run never leaves a
half-written scene, and a killed one's leftovers go on the next run.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from gaussianbev.runtime.errors import ParameterError, UserError
from gaussianbev.runtime.scene.scene_format import (
    IMAGE_EXTS,
    EncodedImage,
    frame_id,
    write_calib,
    write_frame,
)
from gaussianbev.runtime.staging import staging_dir

from .adapter import NuScenesFrames


def _target(out: Path, scene: str, overwrite: bool) -> Path:
    target = out / scene
    if target.exists():
        if not overwrite:
            raise ParameterError("overwrite", f"{target}: scene dir exists (pass {{name}} to replace it)",
                                 python="overwrite=True")
        if not (target / "calib.json").is_file():
            raise UserError(f"{target}: not a scene dir (no calib.json); refusing to overwrite it")
    return target


def _source_images(frames: NuScenesFrames, i: int) -> list[EncodedImage]:
    """Sample `i`'s camera files as they are (a source that is not JPEG or PNG is named .jpg, as nuScenes' are)."""
    out = []
    for src in frames.image_paths(i):
        ext = src.suffix.lower() if src.suffix.lower() in IMAGE_EXTS else ".jpg"
        try:
            out.append(EncodedImage(src.read_bytes(), ext))
        except OSError as e:
            raise UserError(f"{src}: cannot read image ({e.strerror})") from None
    return out


def convert_to_scene_dirs(frames: NuScenesFrames, out: str | os.PathLike, overwrite: bool = False,
                          on_frame: Callable[[int], None] | None = None) -> dict:
    """Write every scene of `frames` as `out/<scene name>/`; returns {scenes, frames, seconds, out}."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    targets = {scene: _target(out, scene, overwrite) for scene in frames.scene_names}
    n = 0
    for scene, target in targets.items():
        idx = frames.scene_indices(scene)
        first = frames.samples[idx[0]]
        for i in idx:
            if frames.samples[i].cam_calib != first.cam_calib:
                raise UserError(f"{frames.root / frames.version}/sample_data.json: scene {scene} changes calibration "
                                f"at sample {frames.samples[i].token}; one scene dir needs one calibration")
        calib = frames.calib(idx[0])
        meta = dict(calib.meta, samples={frame_id(frames.samples[i].index): frames.samples[i].token for i in idx})
        with staging_dir(target) as tmp:  # removed on error or SIGTERM / SIGINT, renamed onto `target` at the end
            write_calib(tmp / "calib.json", replace(calib, meta=meta))
            for i in idx:
                # byte for byte at full size; re-encoded when the source scales the images
                images = _source_images(frames, i) if frames.image_scale == 1.0 else frames.load_images(i)
                write_frame(tmp, calib, frame_id(frames.samples[i].index), images, frames.load_gt(i))
                n += 1
                if on_frame:
                    on_frame(i)
    return {"scenes": len(targets), "frames": n, "seconds": time.perf_counter() - t0, "out": str(out)}
